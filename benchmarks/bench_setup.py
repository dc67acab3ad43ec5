"""Where a run's time goes before its first chunk: each phase of `jaxsac.run.driver` timed on its own.

    python benchmarks/bench_setup.py --env CheetahRun --impl warp --out r.json
    python benchmarks/bench_setup.py --env CheetahRun --impl jax --preset fast --compile

Phases, in the order a run takes them: `import_jax`, `import_playground` (MuJoCo Playground and
the physics it imports), `env` (loading the env and tracing its reset once), `program` (the
population's functions), `abstract_state` (init traced for the state's shapes), `memory_check`;
with `--compile`, the programs compiled as a run compiles them (`compile`, and each program's own
seconds, side by side in threads on a GPU). `startup_s` is the process's age when the first phase
starts (the interpreter and this script's own imports).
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
    p.add_argument("--compile", action="store_true", help="also compile the programs")
    p.add_argument("--out", default=None)
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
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
    from benchmarks.bench_playground import process_age
    from benchmarks.common import environment, write_json
    from jaxsac import envs, presets
    from jaxsac.config import TrainConfig
    from jaxsac.envs import playground
    from jaxsac.run import checkpoint, driver

    phase("import_playground", playground.registry)
    values = presets.resolve(args.preset, args.env)
    values.update(impl=args.impl, num_seeds=args.num_seeds)
    cfg = TrainConfig(**values)
    env = phase("env", lambda: envs.make(cfg.env, impl=cfg.impl, episode_length=cfg.episode_length))
    program, _, hparams, _ = phase("program", lambda: driver.build(cfg, env=env))
    like = phase("abstract_state", lambda: program.abstract_state(hparams[0]))
    phase("memory_check", lambda: driver.check_memory(program, like, checkpoint.nbytes(like)))
    programs = None
    if args.compile:
        compiled = phase("compile", lambda: program.compile(like, hparams[0]))
        programs = {name: seconds for name, (_, seconds) in compiled.items()}
    setup = sum(v for k, v in phases.items() if k not in ("import_jax", "import_playground", "compile"))
    print(f"setup (env to memory check): {setup:.2f} s; imports {phases['import_jax'] + phases['import_playground']:.2f} s",
          flush=True)
    write_json(args.out, {"benchmark": "setup", "environment": environment(), "args": vars(args),
                          "impl": env.impl, "startup_s": startup_s, "process_age_s": process_age(), "phases_s": phases,
                          "setup_s": setup, "program_compile_s": programs})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
