"""Subprocess side of tests/test_parallel.py: runs that need several (fake) CPU devices or
several processes, which must be configured before JAX initializes its backends.

    python tests/parallel_worker.py MODE RESULT_JSON [ARGS...]

The number of CPU devices comes from XLA_FLAGS (--xla_force_host_platform_device_count), set
by the caller. Results are written as JSON for the test to check.
"""

from __future__ import annotations

import builtins
import faulthandler
import hashlib
import json
import os
import sys

import jax
import numpy as np

TINY = dict(hidden_sizes=(16, 16), total_steps=400, log_every=100, eval_every=200, eval_episodes=2,
            learning_starts=100, batch_size=32, episode_length=50)
LRS = [1e-3, 3e-4, 1e-4, 3e-3]
PENDULUM_DP = dict(algo="v2", hidden_sizes=(64, 64), policy_lr=1e-3, q_lr=1e-3, alpha_lr=1e-3,
                   total_steps=20_000, num_envs=2, batch_size=256, updates_per_iteration=2)


def params(agent) -> list[np.ndarray]:
    """The parameters of an agent (or a stack of agents): networks, targets and temperature,
    as float64 host arrays."""
    from jaxsac import parallel

    tree = (agent.policy_params, agent.q_params, agent.v_params, agent.target_params, agent.log_alpha)
    return [np.asarray(x, np.float64) for x in jax.tree.leaves(parallel.to_host(tree))]


def tol_ratio(a, b) -> float:
    """The largest |a - b| relative to the tolerance 1e-6 + 1e-6 |b| (<= 1: allclose at 1e-6)."""
    return max(float(np.max(np.abs(x - y) / (1e-6 + 1e-6 * np.abs(y)))) if x.size else 0.0
               for x, y in zip(a, b, strict=True))


def digest(leaves) -> str:
    h = hashlib.sha256()
    for x in leaves:
        h.update(np.ascontiguousarray(x).tobytes())
    return h.hexdigest()


def sharded(result_path: str, tmp: str) -> dict:
    """4 devices: a 4 lr x 2 seed sweep sharded over 4 devices vs 1 device; checkpoint mid-run,
    restore onto the 4-device mesh and continue; a population that needs padding."""
    from jaxsac import parallel, sweep
    from jaxsac.config import TrainConfig

    base = TrainConfig(algo="v2", num_seeds=2, **TINY)
    grid = {"lr": LRS}
    mesh4, mesh1 = parallel.make_mesh(4), parallel.make_mesh(1)
    out = {"devices": len(jax.devices())}

    r4 = sweep.sweep(base, grid, out=os.path.join(tmp, "four"), mesh=mesh4, checkpoint_every=0)
    r1 = sweep.sweep(base, grid, mesh=mesh1)
    p4, p1 = params(r4.state.agent), params(r1.state.agent)
    out["sharded_vs_one_device_tol_ratio"] = tol_ratio(p4, p1)
    out["eval_sharded"] = r4.final_eval.tolist()
    out["eval_one_device"] = r1.final_eval.tolist()
    out["ranking_sharded"] = [row["member"] for row in r4.summary]
    out["ranking_one_device"] = [row["member"] for row in r1.summary]
    buf = r4.state.buffer.data.obs
    out["buffer_spec"] = str(buf.sharding.spec)
    out["rows_per_device"] = sorted({s.data.shape[0] for s in buf.addressable_shards})
    out["devices_used"] = len({s.device for s in buf.addressable_shards})

    # Interrupted after chunk 1 (200 env steps, just checkpointed), then resumed from disk.
    class Stop(Exception):
        pass

    def stop(chunk, row):
        if chunk == 1:
            raise Stop

    run = os.path.join(tmp, "resumed")
    try:
        sweep.sweep(base, grid, out=run, mesh=mesh4, checkpoint_every=200, keep_checkpoints=1, callback=stop)
    except Stop:
        pass
    out["checkpoints_after_stop"] = [s for s, _ in parallel.list_checkpoints(os.path.join(run, "checkpoints"))]
    resumed = sweep.sweep(base, grid, out=run, mesh=mesh4, checkpoint_every=200, keep_checkpoints=1, resume=True)
    out["resumed_vs_uninterrupted_tol_ratio"] = tol_ratio(params(resumed.state.agent), p4)
    out["resumed_buffer_equal"] = bool(np.array_equal(parallel.to_host(resumed.state.buffer.data.obs),
                                                      parallel.to_host(r4.state.buffer.data.obs)))
    out["resumed_key_equal"] = bool(np.array_equal(parallel.to_host(resumed.state.key), parallel.to_host(r4.state.key)))
    out["resumed_spec"] = str(jax.tree.leaves(resumed.state.agent.q_params)[0].sharding.spec)
    with open(os.path.join(run, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    out["resumed_metric_chunks"] = sorted({r["chunk"] for r in rows})
    out["resumed_metric_rows"] = len(rows)
    out["checkpoints_at_end"] = [s for s, _ in parallel.list_checkpoints(os.path.join(run, "checkpoints"))]

    # 3 members x 2 seeds = 6 agents on 4 devices: padded to 8, the padding is dropped.
    padded = sweep.sweep(base, {"lr": LRS[:3]}, mesh=mesh4)
    out["padding"] = padded.padding
    out["padded_history_shape"] = list(np.shape(padded.history[-1]["q_loss"]))
    out["padded_vs_full_tol_ratio"] = max(
        tol_ratio(params(padded.agent(m, k)), params(r4.agent(m, k))) for m in range(3) for k in range(2)
    )
    return out


def data_parallel_tiny(result_path: str, tmp: str) -> dict:
    """2 devices: data parallelism on a 1-device mesh is the plain run; on 2 devices the
    replicas keep identical parameters while envs and buffers are split."""
    from jaxsac import parallel
    from jaxsac.config import TrainConfig
    from jaxsac.train import train

    cfg = TrainConfig(algo="v1", num_seeds=2, num_envs=2, **TINY)
    out = {"devices": len(jax.devices())}
    plain = train(cfg)
    dp1 = parallel.train_data_parallel(cfg, parallel.make_mesh(1, axis="data"))
    out["dp1_vs_plain_tol_ratio"] = tol_ratio(params(dp1.agent), params(plain.state.agent))
    out["dp1_q_loss"] = dp1.history[-1]["q_loss"]
    out["plain_q_loss"] = plain.history[-1]["q_loss"]
    out["dp1_episode_return"] = dp1.history[-1]["episode_return"]
    out["plain_episode_return"] = plain.history[-1]["episode_return"]

    dp2 = parallel.train_data_parallel(cfg, parallel.make_mesh(2, axis="data"))
    agent = parallel.to_host(dp2.state.agent)
    leaves = [np.asarray(x) for x in jax.tree.leaves((agent.policy_params, agent.q_params, agent.v_params,
                                                       agent.target_params, agent.q_opt_state))]
    out["dp2_replicas_identical"] = all(np.array_equal(x[0], x[1]) for x in leaves)
    obs = dp2.state.buffer.data.obs
    out["dp2_buffer_shape"] = list(obs.shape)  # [replicas, seeds, capacity / 2, obs]
    out["dp2_env_obs_shape"] = list(dp2.state.env_state.obs.shape)  # [replicas, seeds, envs / 2, obs]
    out["dp2_buffer_spec"] = str(obs.sharding.spec)
    out["dp2_buffers_differ"] = not np.array_equal(np.asarray(obs[0]), np.asarray(obs[1]))
    out["dp2_env_steps"] = dp2.history[-1]["env_steps"]
    out["dp2_grad_steps"] = dp2.history[-1]["grad_steps"]
    out["plain_grad_steps"] = plain.history[-1]["grad_steps"]
    out["dp2_q_loss_finite"] = bool(np.all(np.isfinite(dp2.history[-1]["q_loss"])))
    return out


def data_parallel_pendulum(result_path: str, tmp: str) -> dict:
    """2 devices: Pendulum data-parallel over both (one env and half the buffer each)."""
    from jaxsac import parallel
    from jaxsac.config import TrainConfig

    cfg = TrainConfig(**PENDULUM_DP)
    out = {"devices": len(jax.devices())}
    result = parallel.train_data_parallel(cfg, parallel.make_mesh(2, axis="data"))
    out["evals"] = [row["eval_return_mean"][0] for row in result.history if "eval_return_mean" in row]
    out["eval_episodes"] = len(result.final_eval["eval_returns"][0])
    out["env_steps"] = result.history[-1]["env_steps"][0]
    out["grad_steps"] = result.history[-1]["grad_steps"][0]
    out["wall_time"] = result.history[-1]["wall_time"]
    agent = parallel.to_host(result.state.agent)
    leaves = [np.asarray(x) for x in jax.tree.leaves((agent.policy_params, agent.q_params, agent.target_params,
                                                       agent.log_alpha, agent.q_opt_state))]
    out["replicas_identical"] = all(np.array_equal(x[0], x[1]) for x in leaves)
    out["buffer_shape"] = list(result.state.buffer.data.obs.shape)
    return out


class _WriteLog:
    """Records the files this process opens for writing under `root` (checkpoint data excluded:
    every process writes its own shards there by design)."""

    def __init__(self, root: str):
        self.root = os.path.abspath(root)
        self.paths: list[str] = []
        self._open = builtins.open

    def __enter__(self):
        log = self

        def logging_open(file, mode="r", *args, **kwargs):
            if isinstance(file, (str, os.PathLike)) and any(c in mode for c in "wax+"):
                path = os.path.abspath(os.fspath(file))
                rel = os.path.relpath(path, log.root)
                if not rel.startswith("..") and not rel.startswith("checkpoints"):
                    log.paths.append(rel)
            return log._open(file, mode, *args, **kwargs)

        builtins.open = logging_open
        return self

    def __exit__(self, *exc):
        builtins.open = self._open


def multihost_base():
    from jaxsac.config import TrainConfig

    return TrainConfig(algo="v2", num_seeds=2, **{**TINY, "total_steps": 300})


def multihost(result_path: str, tmp: str, process_id: str, port: str) -> dict:
    """One of two processes (2 CPU devices each) of a jax.distributed run on localhost."""
    from jaxsac import parallel, sweep

    joined = parallel.initialize(f"localhost:{port}", 2, int(process_id))
    out = {"joined": joined, "process_index": jax.process_index(), "process_count": jax.process_count(),
           "devices": len(jax.devices()), "local_devices": len(jax.local_devices())}
    run = os.path.join(tmp, "run")
    with _WriteLog(run) as log:
        result = sweep.sweep(multihost_base(), {"lr": LRS[:2]}, out=run, checkpoint_every=300)
    leaves = params(result.state.agent)
    out["digest"] = digest(leaves)
    out["final_eval"] = result.final_eval.tolist()
    out["written"] = sorted(set(log.paths))
    out["agent_1_1_digest"] = digest(params(result.agent(1, 1)))
    out["agent_1_1_is_row_3"] = all(np.array_equal(a, b[3]) for a, b in zip(params(result.agent(1, 1)), leaves))
    np.savez(os.path.join(tmp, f"params_{process_id}.npz"), *leaves)
    # Agreement across processes, then a resume whose only checkpoint is damaged: both
    # processes must refuse it alike (no hang, nothing renamed).
    out["agree_all"] = parallel.all_processes(True)
    out["agree_mixed"] = parallel.all_processes(jax.process_index() == 0)
    parallel.barrier("test-damage-before")
    if jax.process_index() == 0:
        for root, _, files in os.walk(os.path.join(run, "checkpoints", "step_300", "state")):
            if os.path.basename(root) == "d":
                for name in files:
                    with open(os.path.join(root, name), "wb") as f:
                        f.write(b"\0" * 7)
    parallel.barrier("test-damage-after")
    from jaxsac.config import ConfigError

    try:
        sweep.sweep(multihost_base(), {"lr": LRS[:2]}, out=run, checkpoint_every=300, resume=True)
        out["damaged_resume"] = "resumed"
    except ConfigError as error:
        out["damaged_resume"] = str(error)
    # A memory check that refuses in one process only (each measures its own devices): both
    # processes refuse, and neither waits for the other in a collective.
    from jaxsac import memory

    if jax.process_index() == 1:
        memory.available = lambda held=0, devices=None: (1000, "test memory")
    try:
        sweep.sweep(multihost_base(), {"lr": LRS[:2]}, out=os.path.join(tmp, "refused"))
        out["one_refuses"] = "ran"
    except ConfigError as error:
        out["one_refuses"] = str(error)
    return out


def multihost_reference(result_path: str, tmp: str) -> dict:
    """The same sweep as `multihost`, in one process with 4 devices."""
    from jaxsac import sweep

    result = sweep.sweep(multihost_base(), {"lr": LRS[:2]})
    leaves = params(result.state.agent)
    np.savez(os.path.join(tmp, "params_reference.npz"), *leaves)
    return {"digest": digest(leaves), "final_eval": result.final_eval.tolist(), "devices": len(jax.devices())}


MODES = {
    "sharded": sharded,
    "data_parallel_tiny": data_parallel_tiny,
    "data_parallel_pendulum": data_parallel_pendulum,
    "multihost": multihost,
    "multihost_reference": multihost_reference,
}


def main(argv: list[str]) -> int:
    mode, result_path, tmp, *rest = argv
    # A hung worker prints every thread's stack to its log before the test's timeout kills it.
    faulthandler.dump_traceback_later(float(os.environ.get("JAXSAC_WORKER_DUMP_S", "300")), exit=False)
    result = MODES[mode](result_path, tmp, *rest)
    with open(result_path, "w") as f:
        json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    sys.exit(main(sys.argv[1:]))
