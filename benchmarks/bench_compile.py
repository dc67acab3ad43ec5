"""Compile time of the training run's three programs, and how much of it is the env's reset.

    python benchmarks/bench_compile.py --out benchmarks/results/compile_reset_cpu.json

Builds the halfcheetah run of bench_train.py (same defaults) and compiles its init, chunk and
evaluation programs one after another: with the env's real reset ("real"); with a stub reset
that returns a state of the same shapes without computing it, so the programs differ only in
the reset's code ("stub"; compiled, never run); and with `pooled_resets` ("pooled"), where
the chunk restarts finished envs from states a fourth program (refresh) draws between chunks. Alternating variants
over --repeats rounds; with a persistent compilation cache set the numbers are cache reads
(the JSON's environment says so).
"""

from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, __file__.rsplit("/benchmarks/", 1)[0])

from benchmarks import bench_train  # noqa: E402
from benchmarks.common import environment, markdown_table, write_json  # noqa: E402
from jaxsac import envs  # noqa: E402
from jaxsac.config import ConfigError  # noqa: E402
from jaxsac.train import make_train  # noqa: E402


def stub_reset(raw):
    """A reset with the real one's output shapes and no physics: leaves filled from the key."""
    real = raw.reset

    def reset(key):
        shapes = jax.eval_shape(real, key)
        fill = jax.random.uniform(key, ())
        return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype) + fill.astype(s.dtype), shapes)

    return reset


def compile_programs(args, reset: str) -> dict:
    one = argparse.Namespace(**{**vars(args), "num_envs": args.num_envs[0]})
    cfg = bench_train.jaxsac_config(one, seeds=args.num_seeds[0])
    cfg = cfg.replace(pooled_resets=cfg.pooled_resets or reset == "pooled")
    env = envs.make(cfg.env, backend=cfg.backend, episode_length=cfg.episode_length)
    if reset == "stub":
        env.raw.reset = stub_reset(env.raw)  # this instance only
    trainer = make_train(cfg, env=env)
    seconds = {name: s for name, (_, s) in trainer.precompile(parallel=False).items()}
    return {"reset": reset, **{f"{name}_s": s for name, s in seconds.items()}, "sum_s": sum(seconds.values())}


def parser() -> argparse.ArgumentParser:
    # bench_train.py's options (the same run, the same defaults; its --impl and Brax options
    # are unused here), plus the variants to compile.
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], parents=[bench_train.parser(add_help=False)])
    p.add_argument("--reset", nargs="+", default=["real", "stub", "pooled"], choices=["real", "stub", "pooled"])
    p.add_argument("--repeats", type=int, default=2, help="rounds over the --reset variants")
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if args.backend == "none":
        args.backend = None
    if args.repeats < 1:
        print(f"error: --repeats must be >= 1, got {args.repeats}", file=sys.stderr)
        return 2
    env_info = environment()
    rows = []
    try:
        for repeat in range(args.repeats):
            for reset in args.reset:
                rows.append({"repeat": repeat, **compile_programs(args, reset)})
                print(rows[-1], flush=True)
    except (ConfigError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    table = markdown_table(rows, ["repeat", "reset", "init_s", "chunk_s", "eval_s", "refresh_s", "sum_s"])
    write_json(args.out, {"benchmark": "compile", "environment": env_info, "args": vars(args), "rows": rows,
                          "table": table})
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
