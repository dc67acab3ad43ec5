"""Subprocess side of tests/test_parallel.py: runs that need several (fake) CPU devices or
several processes, which must be configured before JAX initializes its backends.

    python tests/parallel_worker.py MODE RESULT_JSON TMP_DIR [ARGS...]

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
MEMBERS = [{"lr": lr} for lr in LRS]
PENDULUM_DP = dict(algo="v2", hidden_sizes=(64, 64), policy_lr=1e-3, q_lr=1e-3, alpha_lr=1e-3,
                   total_steps=20_000, num_envs=2, batch_size=256, updates_per_iteration=2)


def train(cfg, members=None, **kwargs):
    from jaxsac.run import driver

    return driver.train(cfg, members, show=False, **kwargs)


def params(agent) -> list[np.ndarray]:
    """The parameters of an agent (or a population of them): networks, targets and
    temperature, as float64 host arrays."""
    from jaxsac.run import population

    tree = {k: v for k, v in vars(agent).items() if k.endswith("params") or k == "log_alpha"}
    return [np.asarray(x, np.float64) for x in jax.tree.leaves(population.to_host(tree))]


def tol_ratio(a, b) -> float:
    """The largest |a - b| relative to the tolerance 1e-6 + 1e-6 |b| (<= 1: allclose at 1e-6)."""
    return max(float(np.max(np.abs(x - y) / (1e-6 + 1e-6 * np.abs(y)))) if x.size else 0.0
               for x, y in zip(a, b, strict=True))


def digest(leaves) -> str:
    h = hashlib.sha256()
    for x in leaves:
        h.update(np.ascontiguousarray(x).tobytes())
    return h.hexdigest()


def _mesh_shape(mesh) -> dict:
    return {name: int(size) for name, size in mesh.shape.items()}


def sharded(result_path: str, tmp: str) -> dict:
    """4 devices: a 4 lr x 2 seed sweep sharded over 4 devices vs 1 device; stopped after a
    checkpoint, restored onto the 4-device mesh and continued; a population that needs padding."""
    from jaxsac import sweep
    from jaxsac.config import ConfigError, TrainConfig
    from jaxsac.run import checkpoint, population

    base = TrainConfig(algo="v2", num_seeds=2, **TINY)
    mesh4, mesh1 = population.make_mesh(4), population.make_mesh(1)
    out = {"devices": len(jax.devices())}

    r4 = train(base, MEMBERS, out=os.path.join(tmp, "four"), mesh=mesh4)
    r1 = train(base, MEMBERS, mesh=mesh1)
    p4, p1 = params(r4.state.agent), params(r1.state.agent)
    out["sharded_vs_one_device_tol_ratio"] = tol_ratio(p4, p1)
    out["eval_sharded"] = r4.final_eval.tolist()
    out["eval_one_device"] = r1.final_eval.tolist()
    out["ranking_sharded"] = [row["member"] for row in sweep.rank(r4.members, r4.final_eval)]
    out["ranking_one_device"] = [row["member"] for row in sweep.rank(r1.members, r1.final_eval)]
    buf = r4.state.buffer.data.obs
    out["buffer_spec"] = str(buf.sharding.spec)
    out["rows_per_device"] = sorted({s.data.shape[0] for s in buf.addressable_shards})
    out["devices_used"] = len({s.device for s in buf.addressable_shards})

    # Stopped after chunk 2 (200 env steps, checkpointed as it stops), then resumed from disk.
    run, stop = os.path.join(tmp, "resumed"), []
    cfg = base.replace(checkpoint_every=200, keep_checkpoints=1)
    stopped = train(cfg, MEMBERS, out=run, mesh=mesh4, callback=lambda row: stop.append(row["env_steps"] >= 200),
                    should_stop=lambda: stop[-1])
    out["stopped"] = stopped.stopped and stopped.history[-1]["env_steps"] == 200
    out["checkpoints_after_stop"] = [s for s, _ in checkpoint.list_steps(os.path.join(run, "checkpoints"))]
    resumed = train(cfg, MEMBERS, out=run, mesh=mesh4, resume=True)
    out["resumed_vs_uninterrupted_tol_ratio"] = tol_ratio(params(resumed.state.agent), p4)
    out["resumed_buffer_equal"] = bool(np.array_equal(population.to_host(resumed.state.buffer.data.obs),
                                                      population.to_host(r4.state.buffer.data.obs)))
    out["resumed_key_equal"] = bool(np.array_equal(population.to_host(resumed.state.key),
                                                   population.to_host(r4.state.key)))
    out["resumed_spec"] = str(jax.tree.leaves(resumed.state.agent.q_params)[0].sharding.spec)
    with open(os.path.join(run, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    out["resumed_metric_steps"] = [r["env_steps"] for r in rows]
    out["resumed_metric_agents"] = [len(r["q_loss"]) for r in rows]
    out["checkpoints_at_end"] = [s for s, _ in checkpoint.list_steps(os.path.join(run, "checkpoints"))]

    # 3 members x 2 seeds = 6 agents on 4 devices: padded to 8, the padding is dropped.
    padded = train(base, MEMBERS[:3], mesh=mesh4)
    out["padded_size"] = padded.program.size
    out["padded_history_shape"] = list(np.shape(padded.history[-1]["q_loss"]))
    out["padded_final_eval_shape"] = list(np.shape(padded.final_eval))
    out["padded_vs_full_tol_ratio"] = max(
        tol_ratio(params(padded.agent(m, k)), params(r4.agent(m, k))) for m in range(3) for k in range(2))
    try:
        population.make_program(base, size=6, mesh=mesh4)
        out["indivisible"] = "built"
    except ConfigError as error:
        out["indivisible"] = str(error)
    return out


def data_parallel_tiny(result_path: str, tmp: str) -> dict:
    """2 devices: 2 replicas on one device and on two devices are the same run; on 2 devices
    the replicas keep identical parameters while envs and buffers are split."""
    from jaxsac.config import TrainConfig
    from jaxsac.run import population

    cfg = TrainConfig(algo="v1", num_seeds=2, num_envs=2, **TINY)
    out = {"devices": len(jax.devices())}
    mesh1, mesh2 = population.make_mesh(1, replicas=2), population.make_mesh(2, replicas=2)
    out["dp1_mesh"], out["dp2_mesh"] = _mesh_shape(mesh1), _mesh_shape(mesh2)
    dp1 = train(cfg, mesh=mesh1, replicas=2)
    dp2 = train(cfg, mesh=mesh2, replicas=2)
    out["dp1_vs_dp2_tol_ratio"] = tol_ratio(params(dp1.state.agent), params(dp2.state.agent))
    for name, result in (("dp1", dp1), ("dp2", dp2)):
        out[f"{name}_q_loss"] = result.history[-1]["q_loss"].tolist()
        out[f"{name}_episode_return"] = result.history[-1]["episode_return"].tolist()

    agent = population.to_host(dp2.state.agent)
    leaves = [np.asarray(x) for x in jax.tree.leaves(agent)]
    out["dp2_replicas_identical"] = all(np.array_equal(x[:, 0], x[:, 1]) for x in leaves)
    obs = dp2.state.buffer.data.obs
    out["dp2_buffer_shape"] = list(obs.shape)  # [agents, replicas, capacity / 2, obs]
    out["dp2_env_obs_shape"] = list(dp2.state.env_state.obs.shape)  # [agents, replicas, envs / 2, obs]
    out["dp2_buffer_spec"] = str(obs.sharding.spec)
    out["dp2_shard_shapes"] = [list(s.data.shape) for s in obs.addressable_shards]
    host = population.to_host(obs)
    out["dp2_buffers_differ"] = not np.array_equal(host[:, 0], host[:, 1])
    out["dp2_env_steps"] = dp2.history[-1]["env_steps"]
    out["dp2_grad_steps"] = dp2.history[-1]["grad_steps"]
    out["dp2_q_loss_finite"] = bool(np.all(np.isfinite(dp2.history[-1]["q_loss"])))
    return out


def data_parallel_pendulum(result_path: str, tmp: str) -> dict:
    """2 devices: Pendulum with 2 replicas over both (one env and half the buffer each)."""
    from jaxsac.config import TrainConfig
    from jaxsac.run import population

    cfg = TrainConfig(**PENDULUM_DP)
    out = {"devices": len(jax.devices())}
    result = train(cfg, mesh=population.make_mesh(2, replicas=2), replicas=2)
    out["evals"] = [float(row["eval_return_mean"][0]) for row in result.history if "eval_return_mean" in row]
    out["eval_episodes"] = int(result.history[-1]["eval_returns"].shape[1])
    out["env_steps"] = result.history[-1]["env_steps"]
    out["grad_steps"] = result.history[-1]["grad_steps"]
    out["wall_time"] = result.history[-1]["wall_time"]
    leaves = [np.asarray(x) for x in jax.tree.leaves(population.to_host(result.state.agent))]
    out["replicas_identical"] = all(np.array_equal(x[:, 0], x[:, 1]) for x in leaves)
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
                    root, ext = os.path.splitext(rel)  # atomic writes go through NAME.tmp.EXT
                    log.paths.append(root.removesuffix(".tmp") + ext)
            return log._open(file, mode, *args, **kwargs)

        builtins.open = logging_open
        return self

    def __exit__(self, *exc):
        builtins.open = self._open


def multihost_base():
    from jaxsac.config import TrainConfig

    return TrainConfig(algo="v2", num_seeds=2, **{**TINY, "total_steps": 300}, checkpoint_every=300)


def multihost(result_path: str, tmp: str, process_id: str, port: str) -> dict:
    """One of two processes (2 CPU devices each) of a jax.distributed run on localhost."""
    from jaxsac.run import population

    joined = population.initialize(f"localhost:{port}", 2, int(process_id))
    from jaxsac.config import ConfigError
    from jaxsac.run import checkpoint, memory

    out = {"joined": joined, "process_index": jax.process_index(), "process_count": jax.process_count(),
           "devices": len(jax.devices()), "local_devices": len(jax.local_devices())}
    run = os.path.join(tmp, "run")
    with _WriteLog(run) as log:
        result = train(multihost_base(), MEMBERS[:2], out=run)
    leaves = params(result.state.agent)
    out["digest"] = digest(leaves)
    out["final_eval"] = result.final_eval.tolist()
    out["written"] = sorted(set(log.paths))
    mine = params(result.agent(1, 1))
    out["agent_1_1_digest"] = digest(mine)
    out["agent_1_1_is_row_3"] = all(np.array_equal(a, b[3, 0]) for a, b in zip(mine, leaves))
    np.savez(os.path.join(tmp, f"params_{process_id}.npz"), *leaves)
    # Agreement across processes, then a resume whose only checkpoint is damaged: both
    # processes must refuse it alike (no hang, nothing renamed).
    out["agree_all"] = population.all_processes(True)
    out["agree_mixed"] = population.all_processes(jax.process_index() == 0)
    population.barrier("test-damage-before")
    if jax.process_index() == 0:
        for root, _, files in os.walk(os.path.join(run, "checkpoints", "step_300", "state")):
            for name in files:
                with open(os.path.join(root, name), "wb") as f:
                    f.write(b"\0" * 7)
    population.barrier("test-damage-after")
    try:
        train(multihost_base(), MEMBERS[:2], out=run, resume=True)
        out["damaged_resume"] = "resumed"
    except checkpoint.CheckpointError as error:
        out["damaged_resume"] = str(error)
    # A memory check that refuses in one process only (each measures its own devices): both
    # processes refuse, and neither waits for the other in a collective.
    if jax.process_index() == 1:
        memory.available = lambda held=0, devices=None: (1000, "test memory")
    try:
        train(multihost_base(), MEMBERS[:2], out=os.path.join(tmp, "refused"))
        out["one_refuses"] = "ran"
    except ConfigError as error:
        out["one_refuses"] = str(error)
    return out


def multihost_reference(result_path: str, tmp: str) -> dict:
    """The same sweep as `multihost`, in one process with 4 devices."""
    result = train(multihost_base(), MEMBERS[:2])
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
