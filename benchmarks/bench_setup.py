"""Where a run's time goes before its first chunk: each phase of `jaxsac.run.driver` timed on its own.

    python benchmarks/bench_setup.py --env CheetahRun --impl warp --out r.json
    python benchmarks/bench_setup.py --env CheetahRun --impl jax --preset fast --compile
    python benchmarks/bench_setup.py --env CheetahRun --impl warp --compile --stages

Phases, in the order a run takes them: `import_jax`, `import_playground` (MuJoCo Playground and
the physics it imports, while JAX's backend starts in a thread), `backend_wait` (what is left of
that start after the import), `env` (loading the env and tracing its reset once), `program` (the
population's functions), `abstract_state` (init traced for the state's shapes), `memory_check`;
with `--compile`, the programs compiled as a run compiles them (`compile`, and each program's own
seconds, side by side in threads on a GPU; with `--stages`, each program's trace, lowering and
compile in turn, and for a Playground env how often each traced Playground's reset and step
again: `program_env_traces`, beside `setup_env_traces` for the phases before). `startup_s` is the
process's age when the first phase starts (the interpreter and this script's own imports).
"""

from __future__ import annotations

import time

T0 = time.perf_counter()

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="CheetahRun")
    p.add_argument("--impl", default=None, help="Playground's physics: jax or warp (default: the machine's)")
    p.add_argument("--preset", default="playground-dmc")
    p.add_argument("--num-seeds", type=int, default=1)
    p.add_argument("--set", nargs="+", default=[], metavar="NAME=VALUE", help="config fields over the preset")
    p.add_argument("--compile", action="store_true", help="also compile the programs")
    p.add_argument("--stages", action="store_true",
                   help="compile (as --compile), each program traced, lowered and compiled in turn, each stage timed")
    p.add_argument("--out", default=None)
    return p


def _error(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def compile_stages(program, like, hparams) -> tuple[dict[str, dict[str, float]], dict[str, dict[str, int]]]:
    """Each of a run's programs traced, lowered and compiled in turn (not side by side, as a run
    compiles them): name -> {trace, lower, compile} seconds. With JAX's compilation cache holding
    a program, `compile` is the cache's read; `trace` and `lower` are paid again by every run.
    Also, for a Playground env, name -> how many times its trace traced Playground's reset and step
    again (0 where it reused an earlier program's trace)."""
    out, env_traces = {}, {}
    counts = getattr(program.loop.env.raw, "traces", None)  # a Playground env's
    for name, (fn, args) in program.compiled_functions(like, hparams).items():
        before = dict(counts or {})
        times, t = {}, time.perf_counter()
        traced = fn.trace(*args)
        times["trace"], t = time.perf_counter() - t, time.perf_counter()
        lowered = traced.lower()
        times["lower"], t = time.perf_counter() - t, time.perf_counter()
        lowered.compile()
        times["compile"] = time.perf_counter() - t
        out[name] = times
        again = ""
        if counts is not None:
            env_traces[name] = {k: counts[k] - before.get(k, 0) for k in counts}
            again = "; Playground traced again: " + ", ".join(f"{k} {n}" for k, n in env_traces[name].items())
        print(f"  {name}: " + ", ".join(f"{k} {v:.2f} s" for k, v in times.items()) + again, flush=True)
    return out, env_traces


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    args.compile = args.compile or args.stages
    phases = {}

    def phase(name, fn):
        t = time.perf_counter()
        value = fn()
        phases[name] = time.perf_counter() - t
        print(f"{name}: {phases[name]:.2f} s", flush=True)
        return value

    startup_s = time.perf_counter() - T0
    phase("import_jax", lambda: __import__("jax"))
    sys.path.insert(0, __file__.rsplit("/benchmarks/", 1)[0])
    from benchmarks.bench_playground import parse_sets, process_age
    from benchmarks.common import environment, write_json
    from jaxsac import envs, presets
    from jaxsac.config import ConfigError, TrainConfig
    from jaxsac.envs import playground
    from jaxsac.run import checkpoint, driver, population

    population.start_backend()  # as `driver.train` does: the backend starts while Playground imports
    phase("import_playground", playground.registry)
    phase("backend_wait", population.wait_backend)
    try:
        values = presets.resolve(args.preset, args.env)
        values.update(impl=args.impl, num_seeds=args.num_seeds)
        values.update(parse_sets(args.set))
        cfg = TrainConfig(**values)
    except TypeError as e:
        return _error(f"--set: {e}")
    except ConfigError as e:
        return _error(str(e))
    try:
        env = phase("env", lambda: envs.make(cfg.env, impl=cfg.impl, episode_length=cfg.episode_length))
    except ValueError as e:  # an unknown env, an impl that does not apply
        return _error(" ".join(str(e).split()))
    program, _, hparams, _ = phase("program", lambda: driver.build(cfg, env=env))
    like = phase("abstract_state", lambda: program.abstract_state(hparams[0]))
    phase("memory_check", lambda: driver.check_memory(program, like, checkpoint.nbytes(like)))
    counts = getattr(env.raw, "traces", None)  # a Playground env's traces, env to memory check
    setup_traces = None if counts is None else dict(counts)
    programs = None
    stages = env_traces = None
    from benchmarks.bench_train import CacheLog
    with CacheLog() as cache:
        if args.compile and args.stages:
            stages, env_traces = phase("compile", lambda: compile_stages(program, like, hparams[0]))
            programs = {name: sum(times.values()) for name, times in stages.items()}
        elif args.compile:
            compiled = phase("compile", lambda: program.compile(like, hparams[0]))
            programs = {name: seconds for name, (_, seconds) in compiled.items()}
    setup = sum(v for k, v in phases.items() if k not in ("import_jax", "import_playground", "compile"))
    print(f"setup (backend wait to memory check): {setup:.2f} s; imports {phases['import_jax'] + phases['import_playground']:.2f} s",
          flush=True)
    write_json(args.out, {"benchmark": "setup", "environment": environment(), "args": vars(args),
                          "impl": env.impl, "startup_s": startup_s, "process_age_s": process_age(), "phases_s": phases,
                          "setup_s": setup, "program_compile_s": programs, "program_stages_s": stages,
                          "program_env_traces": env_traces, "setup_env_traces": setup_traces,
                          "compile_cache": cache.programs})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
