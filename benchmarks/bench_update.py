"""Gradient updates per second: jaxsac SAC v1/v2 against the PyTorch reference, same device, same run.

jaxsac runs `--updates` updates inside one jitted `lax.scan` (as in training), cycling over
8 distinct batches held on the device, for 1, 8 and 32 agents vmapped. The PyTorch reference
runs the same networks (2x256 ReLU, halfcheetah sizes: 17 obs, 6 actions) eagerly, and with
its modules under `torch.compile` plus fused Adam where that works.

    python benchmarks/bench_update.py --out benchmarks/results/update_h100.json
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, __file__.rsplit("/benchmarks/", 1)[0])

from benchmarks.common import environment, markdown_table, timed, write_json  # noqa: E402
from benchmarks.profile_summary import profile_of  # noqa: E402
from jaxsac import agents  # noqa: E402
from jaxsac.config import SACConfig  # noqa: E402
from jaxsac.types import Transition  # noqa: E402

OBS, ACT, NUM_BATCHES = 17, 6, 8


def random_batches(key, seeds: int, batch: int) -> Transition:
    k = jax.random.split(key, 5)
    shape = (NUM_BATCHES, seeds, batch)
    return Transition(
        obs=jax.random.normal(k[0], (*shape, OBS)),
        action=jax.random.uniform(k[1], (*shape, ACT), minval=-1, maxval=1),
        reward=jax.random.normal(k[2], shape),
        next_obs=jax.random.normal(k[3], (*shape, OBS)),
        terminated=(jax.random.uniform(k[4], shape) < 0.01).astype(jnp.float32),
    )


def bench_jax(algo_name: str, batch: int, seeds: int, updates: int, repeats: int, hidden, unroll: int = 1,
              profile: str | None = None, hlo: str | None = None, matmul_dtype: str = "float32") -> dict:
    """One configuration's updates/s. `profile`: also trace one timed scan there and summarize it
    per update; `hlo`: write the program's text there as traced (`.lowered.txt`) and as compiled
    (`.hlo.txt`, the kernels XLA made of it)."""
    cfg = SACConfig(algo=algo_name, hidden_sizes=hidden, matmul_dtype=matmul_dtype)
    agent = agents.make(cfg, OBS, ACT)
    states = jax.vmap(lambda k: agent.init_from(k, cfg))(jax.random.split(jax.random.key(0), seeds))
    data = random_batches(jax.random.key(1), seeds, batch)
    update = jax.vmap(agent.update)

    def run(states, data, key):
        def body(states, i):
            b = jax.tree.map(lambda x: jax.lax.dynamic_index_in_dim(x, i % NUM_BATCHES, keepdims=False), data)
            keys = jax.random.split(jax.random.fold_in(key, i), seeds)
            states, metrics = update(states, b, keys)
            return states, metrics["q_loss"]
        return jax.lax.scan(body, states, jnp.arange(updates), unroll=unroll)

    run = jax.jit(run, donate_argnums=0)
    t = time.perf_counter()
    lowered = run.lower(states, data, jax.random.key(2))
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t
    name = f"update_{algo_name}_b{batch}_s{seeds}_u{unroll}" + ("" if matmul_dtype == "float32" else f"_{matmul_dtype}")
    if hlo:
        os.makedirs(hlo, exist_ok=True)
        for suffix, program in ((".lowered.txt", lowered), (".hlo.txt", compiled)):
            with open(os.path.join(hlo, name + suffix), "w") as f:
                f.write(program.as_text())
    holder = {"s": states}

    def once():
        holder["s"], losses = compiled(holder["s"], data, jax.random.key(3))
        return losses

    once()[-1].block_until_ready()  # warm-up
    times = timed(once, repeats, lambda x: x.block_until_ready())
    t_med = statistics.median(times)
    summary = None
    if profile:
        trace_dir = os.path.join(profile, name)
        with jax.profiler.trace(trace_dir):
            once().block_until_ready()
        summary = profile_of(trace_dir, updates)
    final_loss = float(np.asarray(once())[-1].mean())
    assert np.isfinite(final_loss), "non-finite loss in benchmark"
    return {
        "impl": "jaxsac", "algo": algo_name, "batch": batch, "seeds": seeds, "unroll": unroll, "matmul_dtype": matmul_dtype,
        "updates_per_s": updates / t_med, "agent_updates_per_s": updates * seeds / t_med,
        "samples_per_s": batch * updates * seeds / t_med, "us_per_update": 1e6 * t_med / updates, "compile_s": compile_s,
        "times_s": times, "profile": summary,
    }


def bench_torch(algo_name: str, batch: int, updates: int, repeats: int, hidden, compiled: bool) -> dict:
    import torch

    from benchmarks.torch_reference import SACv1, SACv2

    device = "cuda" if torch.cuda.is_available() else "cpu"
    cls = SACv1 if algo_name == "v1" else SACv2
    agent = cls(OBS, ACT, hidden_sizes=hidden, device=device)
    if compiled:
        for name in ("policy", "q1", "q2", "v", "v_target", "q1_target", "q2_target"):
            if hasattr(agent, name):
                setattr(agent, name, torch.compile(getattr(agent, name)))
        for opt in [o for n, o in vars(agent).items() if n.endswith("_opt")]:
            for group in opt.param_groups:
                group["fused"] = device == "cuda"
    g = torch.Generator(device=device).manual_seed(0)
    batches = [
        (
            torch.randn(batch, OBS, device=device, generator=g),
            torch.rand(batch, ACT, device=device, generator=g) * 2 - 1,
            torch.randn(batch, device=device, generator=g),
            torch.randn(batch, OBS, device=device, generator=g),
            (torch.rand(batch, device=device, generator=g) < 0.01).float(),
        )
        for _ in range(NUM_BATCHES)
    ]

    def sync(_):
        if device == "cuda":
            torch.cuda.synchronize()

    def run():
        for i in range(updates):
            agent.update(batches[i % NUM_BATCHES], metrics=False)

    t = time.perf_counter()
    run()  # warm-up (and compile)
    sync(None)
    warmup_s = time.perf_counter() - t
    times = timed(run, repeats, sync)
    t_med = statistics.median(times)
    return {
        "impl": "torch-compile" if compiled else "torch-eager", "algo": algo_name, "batch": batch, "seeds": 1,
        "updates_per_s": updates / t_med, "agent_updates_per_s": updates / t_med,
        "samples_per_s": batch * updates / t_med, "us_per_update": 1e6 * t_med / updates, "compile_s": warmup_s, "times_s": times,
    }


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algos", nargs="+", default=["v1", "v2"])
    p.add_argument("--batches", nargs="+", type=int, default=[256, 512])
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 8, 32])
    p.add_argument("--hidden", nargs="+", type=int, default=[256, 256])
    p.add_argument("--updates", type=int, default=2000, help="updates per timed scan")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--unroll", nargs="+", type=int, default=[1], help="unroll factors of the update scan")
    p.add_argument("--matmul-dtypes", nargs="+", choices=["float32", "bfloat16"], default=["float32"],
                   help="jaxsac: input types of the hidden layers' matrix products")
    p.add_argument("--torch-updates", type=int, default=300)
    p.add_argument("--torch", choices=["none", "eager", "both"], default="both")
    p.add_argument("--profile", default=None, help="write a jax.profiler trace of each jaxsac configuration "
                   "under this directory and summarize it per update (kernels per update, the longest kernels)")
    p.add_argument("--hlo", default=None, help="write each jaxsac configuration's program text here, as traced and as compiled")
    p.add_argument("--out", default=None, help="JSON results file")
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    for name in ("batches", "seeds", "hidden", "unroll"):
        if min(getattr(args, name)) < 1:
            print(f"error: --{name} must be >= 1, got {getattr(args, name)}", file=sys.stderr)
            return 2
    for name in ("updates", "repeats", "torch_updates"):
        if getattr(args, name) < 1:
            print(f"error: --{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}", file=sys.stderr)
            return 2
    hidden = tuple(args.hidden)
    rows = []
    for algo in args.algos:
        for batch in args.batches:
            for seeds in args.seeds:
                for unroll in args.unroll:
                    for dtype in args.matmul_dtypes:
                        rows.append(bench_jax(algo, batch, seeds, args.updates, args.repeats, hidden, unroll,
                                              args.profile, args.hlo, dtype))
                        print({k: v for k, v in rows[-1].items() if k not in ("times_s", "profile")}, flush=True)
            for compiled in {"none": [], "eager": [False], "both": [False, True]}[args.torch]:
                try:
                    rows.append(bench_torch(algo, batch, args.torch_updates, args.repeats, hidden, compiled))
                except Exception as e:  # torch.compile is not available everywhere
                    rows.append({"impl": "torch-compile" if compiled else "torch-eager", "algo": algo,
                                 "batch": batch, "error": f"{type(e).__name__}: {e}"[:300]})
                print({k: v for k, v in rows[-1].items() if k != "times_s"}, flush=True)
    for row in rows:
        ref = next((r for r in rows if r.get("impl") == "torch-eager" and r["algo"] == row["algo"]
                    and r["batch"] == row["batch"] and "updates_per_s" in r), None)
        if ref and "updates_per_s" in row:
            row["vs_torch_eager"] = row["agent_updates_per_s"] / ref["updates_per_s"]
    cols = ["impl", "algo", "batch", "seeds", "unroll", "matmul_dtype", "updates_per_s", "agent_updates_per_s", "samples_per_s",
            "us_per_update", "vs_torch_eager", "compile_s"]
    table = markdown_table(rows, cols)
    print(table)
    write_json(args.out, {"benchmark": "update", "environment": environment(), "rows": rows, "table": table})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
