"""Cost of the sharded population path: `jaxsac.parallel.make_population` on a 1-device mesh
(what `jaxsac sweep` runs) against the plain `Trainer.run_chunk_seeds`, same agents, same device.

Both run the same vmapped training chunk; the sharded one is compiled with NamedSharding
in/out shardings over a ("pop",) mesh. Each timed call is one chunk of `--chunk-steps` env
steps per agent with gradient updates in every iteration (the warm-up chunk fills the buffer
past `batch_size` and compiles). The two paths alternate chunk by chunk, so drifting clocks
or a busy host hit both alike; the reported time is the median over all timed chunks.

    python benchmarks/bench_sharding.py --out benchmarks/results/sharding_h100.json
    python benchmarks/bench_sharding.py --num-seeds 4 --hidden-sizes 16 16 --chunk-steps 200 \\
        --repeats 3                                   # a quick check on the CPU
    python benchmarks/bench_sharding.py --mesh-devices 4   # the sharded path over 4 devices

Default: SAC v2 on Pendulum-v1, 32 agents, batch 256, 2x256 networks, 1 env per agent,
1000 env steps per chunk, 1 warm-up chunk, 10 timed chunks per path.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.common import environment  # noqa: E402
from jaxsac import parallel, sweep  # noqa: E402
from jaxsac.config import TrainConfig  # noqa: E402
from jaxsac.train import make_train  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="Pendulum-v1")
    p.add_argument("--backend", default=None, help="Brax physics backend (Brax envs only)")
    p.add_argument("--algo", default="v2", choices=("v1", "v2"))
    p.add_argument("--num-seeds", type=int, default=32, help="agents trained together")
    p.add_argument("--num-envs", type=int, default=1, help="envs per agent")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--hidden-sizes", type=int, nargs="+", default=[256, 256])
    p.add_argument("--updates-per-iteration", type=int, default=1)
    p.add_argument("--chunk-steps", type=int, default=1000, help="env steps per agent in one timed chunk")
    p.add_argument("--warmup-chunks", type=int, default=1)
    p.add_argument("--repeats", type=int, default=10, help="timed chunks per path")
    p.add_argument("--mesh-devices", type=int, default=1, help="devices of the sharded path's mesh")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    return p.parse_args(argv)


def _sync(out) -> None:
    state, metrics = out
    jax.block_until_ready((metrics, state.env_steps, state.agent.step))


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.warmup_chunks < 1 or args.repeats < 1:
        raise SystemExit("--warmup-chunks and --repeats must be >= 1 (the first chunk compiles)")
    # Updates begin once the buffer holds a batch; warm up at least that long so that every
    # timed chunk does the same work.
    warmup = max(args.warmup_chunks, -(-args.batch_size // (args.chunk_steps)))
    chunks = warmup + args.repeats
    cfg = TrainConfig(
        algo=args.algo, env=args.env, backend=args.backend, hidden_sizes=tuple(args.hidden_sizes),
        num_seeds=args.num_seeds, num_envs=args.num_envs, batch_size=args.batch_size,
        updates_per_iteration=args.updates_per_iteration, log_every=args.chunk_steps,
        total_steps=args.chunk_steps * chunks, learning_starts=min(args.batch_size, args.chunk_steps),
        eval_every=args.chunk_steps * chunks,
    )
    trainer = make_train(cfg)
    mesh = parallel.make_mesh(args.mesh_devices)
    pop = parallel.make_population(trainer, mesh)
    size = parallel.padded_size(cfg.num_seeds, mesh)
    if size != cfg.num_seeds:
        raise SystemExit(f"--num-seeds {cfg.num_seeds} must be a multiple of --mesh-devices {args.mesh_devices}")

    plain_state = trainer.init_seeds(trainer.seed_keys())
    seeds, hparams, log_alpha = sweep.population_inputs(cfg, [{}], trainer.env.action_size, size)
    g = lambda x: parallel.global_array(x, pop.sharding)  # noqa: E731
    sharded_state = pop.init(g(seeds), jax.tree.map(g, hparams), g(log_alpha))

    compile_s = {}
    t = time.perf_counter()
    out = trainer.run_chunk_seeds(plain_state)
    _sync(out)
    compile_s["plain"] = time.perf_counter() - t
    plain_state = out[0]
    t = time.perf_counter()
    out = pop.run_chunk(sharded_state)
    _sync(out)
    compile_s["sharded"] = time.perf_counter() - t
    sharded_state = out[0]
    for _ in range(warmup - 1):
        plain_state = trainer.run_chunk_seeds(plain_state)[0]
        sharded_state = pop.run_chunk(sharded_state)[0]
    _sync((plain_state, {})), _sync((sharded_state, {}))

    times = {"plain": [], "sharded": []}
    for r in range(args.repeats):
        # Alternate which path goes first, so neither always runs right after the other.
        order = ("plain", "sharded") if r % 2 == 0 else ("sharded", "plain")
        for path in order:
            t = time.perf_counter()
            if path == "plain":
                out = trainer.run_chunk_seeds(plain_state)
                _sync(out)
                plain_state = out[0]
            else:
                out = pop.run_chunk(sharded_state)
                _sync(out)
                sharded_state = out[0]
            times[path].append(time.perf_counter() - t)

    steps = cfg.num_seeds * trainer.steps_per_chunk
    grads = int(np.asarray(jax.device_get(plain_state.agent.step)).reshape(-1)[0])
    results = {}
    for path, ts in times.items():
        med = statistics.median(ts)
        results[path] = {
            "median_s": med,
            "min_s": min(ts),
            "max_s": max(ts),
            "times_s": ts,
            "compile_and_first_chunk_s": compile_s[path],
            "env_steps_per_s": steps / med,
        }
    ratio = results["sharded"]["median_s"] / results["plain"]["median_s"]
    payload = {
        "benchmark": "sharding",
        "environment": environment(),
        "config": {
            "env": cfg.env, "backend": cfg.backend, "algo": cfg.algo, "agents": cfg.num_seeds,
            "num_envs": cfg.num_envs, "batch_size": cfg.batch_size, "hidden_sizes": list(cfg.hidden_sizes),
            "updates_per_iteration": cfg.updates_per_iteration, "chunk_steps": trainer.steps_per_chunk,
            "warmup_chunks": warmup, "repeats": args.repeats, "mesh_devices": args.mesh_devices,
        },
        "results": results,
        "sharded_over_plain": ratio,
        "slowdown_percent": 100.0 * (ratio - 1.0),
        "within_5_percent": ratio <= 1.05,
        "grad_steps_per_agent_at_end": grads,
    }

    print(f"{payload['environment']['card']} ({payload['environment']['platform']}), jax {jax.__version__}: "
          f"{cfg.num_seeds} agents x {trainer.steps_per_chunk} env steps per chunk, "
          f"{args.repeats} timed chunks per path")
    print("| path | mesh devices | median s / chunk | min s | env steps / s | compile + 1st chunk s |")
    print("|---|---|---|---|---|---|")
    for path, devices in (("plain", "-"), ("sharded", args.mesh_devices)):
        r = results[path]
        print(f"| {path} | {devices} | {r['median_s']:.4f} | {r['min_s']:.4f} | {r['env_steps_per_s']:,.0f} "
              f"| {r['compile_and_first_chunk_s']:.1f} |")
    print(f"sharded / plain = {ratio:.4f} ({payload['slowdown_percent']:+.2f} %)")
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(payload, f, indent=2)
            f.write("\n")
        print(f"wrote {args.out}")
    return payload


if __name__ == "__main__":
    main()
