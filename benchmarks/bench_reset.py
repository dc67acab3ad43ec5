"""A population's env step with the reset decision shared by its agents (jaxsac's loop) against
one decided per agent (a select under the agents' vmap, which resets every env on every step).

Times chunks of a population program that never updates (warm-up throughout), so the chunk is
the env step, the buffer and acting: the per-agent arm pays a reset on every step, the shared
arm only where an episode ends (with the default 1,000-step limit, in none of these chunks).

    python benchmarks/bench_reset.py --env CheetahRun --impl jax --agents 2 --num-envs 2
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import jax

sys.path.insert(0, __file__.rsplit("/benchmarks/", 1)[0])

from benchmarks.common import environment, markdown_table, write_json  # noqa: E402
from jaxsac.config import ConfigError, TrainConfig  # noqa: E402


def time_arm(cfg, agents: int, shared: bool, repeats: int) -> dict:
    from jaxsac.run import population
    real = population.make_loop
    if not shared:  # the loop without the agents' shared decision
        population.make_loop = lambda cfg, env, agent, axis=None, mapped=(): real(cfg, env, agent, axis, ())
    try:
        program = population.make_program(cfg, size=agents)
    finally:
        population.make_loop = real
    hp = program.loop.agent.hparams(cfg)
    t = time.perf_counter()
    chunk = program.run_chunk.lower(program.abstract_state(hp)).compile()
    compile_s = time.perf_counter() - t
    state = program.init(*population.population_inputs(program, [hp] * agents, list(range(agents))))
    times = []
    for _ in range(repeats + 1):  # the first chunk is a warm-up
        t = time.perf_counter()
        state, metrics = chunk(state)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t)
    per_iteration = statistics.median(times[1:]) / program.loop.iterations_per_chunk
    return {"reset_decision": "shared" if shared else "per agent", "agents": agents, "num_envs": cfg.num_envs,
            "conditionals": chunk.as_text().count("conditional("), "compile_s": compile_s,
            "ms_per_iteration": 1e3 * per_iteration, "chunk_times_s": times}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="CheetahRun")
    p.add_argument("--impl", default=None, help="Playground's physics: jax or warp")
    p.add_argument("--agents", type=int, default=2)
    p.add_argument("--num-envs", type=int, default=2, help="envs per agent")
    p.add_argument("--iterations", type=int, default=4, help="env steps per timed chunk")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--out", default=None)
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if min(args.agents, args.num_envs, args.iterations, args.repeats) < 1 or args.agents < 2:
        print("error: --agents must be >= 2, and --num-envs, --iterations, --repeats >= 1", file=sys.stderr)
        return 2
    steps = args.iterations * args.num_envs
    try:
        cfg = TrainConfig(env=args.env, impl=args.impl, num_envs=args.num_envs, num_seeds=args.agents,
                          hidden_sizes=(8, 8), batch_size=8, learning_starts=10 * steps, total_steps=steps,
                          log_every=steps, eval_every=steps, eval_episodes=1)
        rows = [time_arm(cfg, args.agents, shared, args.repeats) for shared in (True, False)]
    except (ConfigError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    rows[1]["vs_shared"] = rows[1]["ms_per_iteration"] / rows[0]["ms_per_iteration"]
    table = markdown_table(rows, ["reset_decision", "agents", "num_envs", "conditionals", "compile_s",
                                  "ms_per_iteration", "vs_shared"])
    print(table)
    write_json(args.out, {"benchmark": "reset", "environment": environment(), "args": vars(args), "rows": rows,
                          "table": table})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
