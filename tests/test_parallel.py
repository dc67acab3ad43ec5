"""Meshes, sharded populations, data parallelism, multi-process runs and sharded checkpoints.

Runs that need several CPU devices or processes go through tests/parallel_worker.py in a
subprocess: the device count (XLA_FLAGS=--xla_force_host_platform_device_count=N) must be set
before JAX starts its backends.
"""

import json
import os
import re
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

from jaxsac import parallel
from jaxsac.buffer import ReplayBuffer
from jaxsac.checkpoint import DamagedCheckpoint
from jaxsac.config import ConfigError, TrainConfig
from jaxsac.types import Transition

WORKER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "parallel_worker.py")
ROOT = os.path.dirname(os.path.dirname(WORKER))
def _env(devices: int) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in (parallel.ENV_COORDINATOR, parallel.ENV_NUM_PROCESSES, parallel.ENV_PROCESS_ID)}
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    env["XLA_FLAGS"] = " ".join([*flags, f"--xla_force_host_platform_device_count={devices}"])
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = os.pathsep.join([ROOT, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def _start(mode: str, tmp_path, devices: int, *args, name: str = "result"):
    result = tmp_path / f"{name}.json"
    log = open(tmp_path / f"{name}.log", "w")
    proc = subprocess.Popen([sys.executable, WORKER, mode, str(result), str(tmp_path), *map(str, args)],
                            env=_env(devices), stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    return proc, result, log


def _finish(started, timeout: float) -> list[dict]:
    outs, timed_out = [], False
    try:
        for proc, _, _ in started:
            proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        timed_out = True
    finally:
        for proc, _, log in started:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            log.close()
    if timed_out:  # the workers dump their stacks to their logs before this timeout
        logs = "\n".join(f"--- {log.name}:\n{open(log.name).read()[-6000:]}" for _, _, log in started)
        pytest.fail(f"workers still running after {timeout} s:\n{logs}")
    for proc, result, log in started:
        text = open(log.name).read()
        assert proc.returncode == 0, f"worker failed ({proc.returncode}):\n{text[-4000:]}"
        outs.append(json.loads(result.read_text()))
    return outs


def _run(mode: str, tmp_path, devices: int, timeout: float = 420) -> dict:
    return _finish([_start(mode, tmp_path, devices)], timeout)[0]


# ------------------------------------------------------------------------------------------
# In-process: small pieces that need no extra devices
# ------------------------------------------------------------------------------------------


def test_initialize_reads_flags_and_environment(monkeypatch):
    for name in (parallel.ENV_COORDINATOR, parallel.ENV_NUM_PROCESSES, parallel.ENV_PROCESS_ID):
        monkeypatch.delenv(name, raising=False)
    assert parallel.initialize() is False  # nothing asks for a distributed run: no-op
    with pytest.raises(ConfigError, match="need a coordinator address"):
        parallel.initialize(num_processes=2, process_id=1)
    with pytest.raises(ConfigError, match="needs num_processes and process_id"):
        parallel.initialize("localhost:1234")
    monkeypatch.setenv(parallel.ENV_COORDINATOR, "localhost:1234")
    monkeypatch.setenv(parallel.ENV_NUM_PROCESSES, "2")
    monkeypatch.setenv(parallel.ENV_PROCESS_ID, "2")
    with pytest.raises(ConfigError, match=r"process_id must be in \[0, 2\), got 2"):
        parallel.initialize()
    monkeypatch.setenv(parallel.ENV_NUM_PROCESSES, "two")
    with pytest.raises(ConfigError, match="JAX_NUM_PROCESSES must be an integer"):
        parallel.initialize()


def test_meshes_and_population_sizes():
    mesh = parallel.make_mesh(1)
    assert mesh.axis_names == ("pop",) and mesh.size == 1
    assert parallel.padded_size(6, mesh) == 6
    with pytest.raises(ConfigError, match=r"num_devices must be in \[1, 1\], got 2"):
        parallel.make_mesh(2)
    four = jax.sharding.AbstractMesh((4,), ("pop",))
    assert parallel.padded_size(6, four) == 8 and parallel.padded_size(8, four) == 8
    with pytest.raises(ConfigError, match="population size 6 is not a multiple of the 4 devices of mesh axis 'pop'; "
                                          "pad it to 8"):
        parallel.check_population_size(6, four)


def test_replica_config_splits_the_run_over_devices():
    cfg = TrainConfig(num_envs=4, batch_size=256, buffer_size=100_001, learning_starts=1001, log_every=1000,
                      total_steps=20_000)
    local = parallel.replica_config(cfg, 2)
    assert (local.num_envs, local.batch_size, local.buffer_size, local.learning_starts) == (2, 128, 50_001, 501)
    # Both replicas together step as many envs per chunk and chunks as the global run.
    assert (local.log_every, local.total_steps) == (500, 10_000)
    assert parallel.replica_config(cfg, 1) == cfg
    with pytest.raises(ConfigError, match="num_envs \\(4\\) must be a multiple of the 3 data-parallel devices"):
        parallel.replica_config(cfg, 3)
    with pytest.raises(ConfigError, match="batch_size \\(100\\) must be a multiple of the 8"):
        parallel.replica_config(cfg.replace(num_envs=8, batch_size=100), 8)
    with pytest.raises(ConfigError, match="normalize_obs is not supported with data parallelism"):
        parallel.replica_config(cfg.replace(normalize_obs=True), 2)


def test_save_and_restore_a_state_with_typed_keys(tmp_path):
    # The pytree kinds of a TrainState: flax dataclasses with static fields, NamedTuples, None
    # leaves, typed PRNG keys, int32 counters (the full sharded TrainState: test below).
    buffer = ReplayBuffer.create(4, Transition(np.zeros(3, np.float32), np.zeros(1, np.float32),
                                               np.float32(0), np.zeros(3, np.float32), np.float32(0)))
    keys = jax.random.split(jax.random.key(3), 2)
    rows = Transition(np.ones((2, 3)), np.ones((2, 1)), np.arange(2.0), np.ones((2, 3)), np.zeros(2))
    state = {"buffer": buffer.add(rows), "keys": keys, "none": None, "step": jax.numpy.int32(7)}
    parallel.save_state(str(tmp_path / "step_7"), state, metadata={"env_steps": 7})
    assert parallel.latest_checkpoint(str(tmp_path)) == str(tmp_path / "step_7")
    one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    restored, meta = parallel.restore_state(str(tmp_path / "step_7"), jax.eval_shape(lambda: state), one)
    assert meta == {"env_steps": 7}
    assert jax.tree.structure(restored) == jax.tree.structure(state) and restored["buffer"].capacity == 4
    assert jax.dtypes.issubdtype(restored["keys"].dtype, jax.dtypes.prng_key)
    np.testing.assert_array_equal(jax.random.key_data(restored["keys"]), jax.random.key_data(keys))
    for a, b in zip(jax.tree.leaves(parallel.to_host(restored)), jax.tree.leaves(parallel.to_host(state))):
        np.testing.assert_array_equal(a, b)
    other = {**state, "extra": np.zeros(2)}
    with pytest.raises(ValueError, match="holds a different state structure"):
        parallel.restore_state(str(tmp_path / "step_7"), jax.eval_shape(lambda: other), one)
    with pytest.raises(ValueError, match="needs a sharding for every leaf"):
        parallel.restore_state(str(tmp_path / "step_7"), jax.eval_shape(lambda: state))

    # A newer step name taken by a file is listed, read as damaged, and passed over.
    (tmp_path / "step_9").write_text("not a checkpoint")
    assert [s for s, _ in parallel.list_checkpoints(str(tmp_path))] == [7, 9]
    with pytest.raises(DamagedCheckpoint, match=r"^checkpoint \S*step_9 is not a directory$"):
        parallel.restore_state(str(tmp_path / "step_9"), jax.eval_shape(lambda: state), one)
    restored, meta, skipped = parallel.restore_latest_good(str(tmp_path), jax.eval_shape(lambda: state), one)
    assert meta == {"env_steps": 7} and skipped == [(str(tmp_path / "step_9"), f"checkpoint {tmp_path}/step_9 is "
                                                     "not a directory")]
    # The target may depend on each checkpoint's metadata; a ValueError from it marks that one damaged.
    parallel.save_state(str(tmp_path / "step_8"), state, metadata={"env_steps": 8})

    def like_at(meta):
        if meta["env_steps"] != 7:
            raise ValueError(f"is not step 7 (metadata {meta})")
        return jax.eval_shape(lambda: state)

    restored, meta, skipped = parallel.restore_latest_good(str(tmp_path), like_at, one)
    assert meta == {"env_steps": 7} and [error for _, error in skipped] == [
        f"checkpoint {tmp_path}/step_9 is not a directory",
        f"checkpoint {tmp_path}/step_8 is not step 7 (metadata {{'env_steps': 8}})"]
    assert parallel.restore_state(str(tmp_path / "step_8"), like_at(meta), one)[1] == {"env_steps": 8}


# ------------------------------------------------------------------------------------------
# Subprocesses: 4 and 2 CPU devices, two processes
# ------------------------------------------------------------------------------------------


def test_sweep_sharded_over_four_devices_equals_one_device_and_resumes(tmp_path):
    out = _run("sharded", tmp_path, devices=4)
    assert out["devices"] == 4
    # 8 agents (4 lr x 2 seeds), 2 rows on each of the 4 devices, equal to the 1-device run.
    assert out["buffer_spec"] == "P('pop',)" and out["rows_per_device"] == [2] and out["devices_used"] == 4
    assert out["sharded_vs_one_device_tol_ratio"] <= 1.0  # allclose(rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(out["eval_sharded"], out["eval_one_device"], rtol=1e-5, atol=1e-3)
    assert out["ranking_sharded"] == out["ranking_one_device"]
    for name in ("config.json", "members.json", "metrics.jsonl", "summary.md", "summary.csv", "ranking.png"):
        assert (tmp_path / "four" / name).is_file()
    # Stopped after the checkpoint at 200 steps, restored onto the 4-device mesh, continued:
    # the same agents, buffers and keys as the uninterrupted run, each chunk logged once.
    assert out["checkpoints_after_stop"] == [200]
    assert out["resumed_vs_uninterrupted_tol_ratio"] == 0.0
    assert out["resumed_buffer_equal"] and out["resumed_key_equal"] and out["resumed_spec"] == "P('pop',)"
    assert out["resumed_metric_chunks"] == [0, 1, 2, 3] and out["resumed_metric_rows"] == 32
    assert out["checkpoints_at_end"] == [400]  # keep_checkpoints=1
    # 3 members x 2 seeds padded to 8 agents; the padding is invisible and changes nothing.
    assert out["padding"] == 2 and out["padded_history_shape"] == [3, 2]
    assert out["padded_vs_full_tol_ratio"] == 0.0


def test_data_parallel_replicas_stay_identical(tmp_path):
    out = _run("data_parallel_tiny", tmp_path, devices=2)
    # On a 1-device mesh the data-parallel program is the plain run.
    assert out["dp1_vs_plain_tol_ratio"] <= 1.0
    np.testing.assert_allclose(out["dp1_q_loss"], out["plain_q_loss"], rtol=1e-5)
    np.testing.assert_allclose(out["dp1_episode_return"], out["plain_episode_return"], rtol=1e-5)
    # On 2 devices: one env and half the buffer each, the same parameters on both.
    assert out["dp2_replicas_identical"]
    assert out["dp2_buffer_shape"] == [2, 2, 200, 3] and out["dp2_env_obs_shape"] == [2, 2, 1, 3]
    assert out["dp2_buffer_spec"] == "P('data',)" and out["dp2_buffers_differ"]
    assert out["dp2_env_steps"] == [400, 400] and out["dp2_grad_steps"] == out["plain_grad_steps"]
    assert out["dp2_q_loss_finite"]


def test_data_parallel_on_two_devices_solves_pendulum(tmp_path):
    # One device solves Pendulum within 20k steps (tests/test_train.py; and data parallelism on
    # one device is the plain run, above): two devices must reach the same threshold.
    out = _run("data_parallel_pendulum", tmp_path, devices=2)
    print("2-device data-parallel eval returns every 5k steps:", out["evals"], f"({out['wall_time']:.0f} s)")
    assert out["env_steps"] == 20_000 and out["eval_episodes"] == 10
    assert out["evals"][-1] >= -250.0
    # As many gradient steps as one device would take (2 per iteration from step 1000 on),
    # with identical parameters on both devices; each holds half of the 20k-transition buffer.
    assert out["grad_steps"] == (20_000 // 2 - 1_000 // 2 + 1) * 2
    assert out["replicas_identical"] and out["buffer_shape"] == [2, 1, 10_000, 3]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_processes_run_a_sharded_population(tmp_path):
    port = _free_port()
    (tmp_path / "reference").mkdir()
    started = [_start("multihost", tmp_path, 2, pid, port, name=f"process_{pid}") for pid in (0, 1)]
    started.append(_start("multihost_reference", tmp_path / "reference", 4))
    p0, p1, reference = _finish(started, timeout=420)
    for pid, out in enumerate((p0, p1)):
        assert out["joined"] and out["process_index"] == pid and out["process_count"] == 2
        assert out["devices"] == 4 and out["local_devices"] == 2
    # Both processes hold the same final population, equal to one process with 4 devices.
    assert p0["digest"] == p1["digest"] and p0["final_eval"] == p1["final_eval"]
    assert p0["agent_1_1_digest"] == p1["agent_1_1_digest"] and p0["agent_1_1_is_row_3"]
    ref = np.load(tmp_path / "reference" / "params_reference.npz")
    mine = np.load(tmp_path / "params_0.npz")
    for name in ref.files:
        np.testing.assert_allclose(mine[name], ref[name], rtol=1e-6, atol=1e-6)
    # Process 0 wrote the run directory, process 1 nothing; metrics appear once.
    run = tmp_path / "run"
    assert p1["written"] == []
    assert {"metrics.jsonl", "summary.md", "summary.csv", "ranking.png"} <= set(p0["written"])
    for name in ("config.json", "members.json", "metrics.jsonl", "summary.md", "summary.csv", "ranking.png"):
        assert (run / name).is_file()
    rows = (run / "metrics.jsonl").read_text().splitlines()
    assert len(rows) == 3 * 4  # 3 chunks x 2 members x 2 seeds
    # One checkpoint, holding the shards of both processes.
    assert [s for s, _ in parallel.list_checkpoints(str(run / "checkpoints"))] == [300]
    for p in (p0, p1):
        assert p["agree_all"] is True and p["agree_mixed"] is False
        assert re.match(r"cannot resume: checkpoint \S*step_300 cannot be (read|restored) \(", p["damaged_resume"]), p
    assert sorted(os.listdir(run / "checkpoints")) == ["step_300"]
    # Process 1's memory check refused; process 0 refused with its message instead of waiting.
    assert re.fullmatch(r"the population's state \(4 agents over 4 devices\) needs .* per device, more than the "
                        r"1\.0 KB of test memory; lower --buffer-size, .*", p1["one_refuses"]), p1["one_refuses"]
    assert p0["one_refuses"] == "process 1 refused: " + p1["one_refuses"]
    assert not (tmp_path / "refused").exists()
