"""Meshes, sharded populations, data-parallel replicas, multi-process runs and checkpoints of
any pytree state.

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
import tempfile
from typing import Any

import flax.struct
import jax
import numpy as np
import pytest

from jaxsac.buffer import ReplayBuffer
from jaxsac.config import ConfigError, TrainConfig
from jaxsac.run import checkpoint, population
from jaxsac.types import Transition

WORKER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "parallel_worker.py")
ROOT = os.path.dirname(os.path.dirname(WORKER))
DISTRIBUTED = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def _env(devices: int) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in DISTRIBUTED}
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    env["XLA_FLAGS"] = " ".join([*flags, f"--xla_force_host_platform_device_count={devices}"])
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = os.pathsep.join([ROOT, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    # The compilation cache of the in-process tests (tests/conftest.py), for the workers too.
    env.setdefault("JAX_COMPILATION_CACHE_DIR", os.environ.get("JAXSAC_TEST_JAX_CACHE") or os.path.join(
        tempfile.gettempdir(), f"jaxsac-test-jax-cache-{os.getuid()}"))
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.1")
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
    for name in DISTRIBUTED:
        monkeypatch.delenv(name, raising=False)
    assert population.initialize() is False  # nothing asks for a distributed run: no-op
    with pytest.raises(ConfigError, match="need a coordinator address"):
        population.initialize(num_processes=2, process_id=1)
    with pytest.raises(ConfigError, match="needs num_processes and process_id"):
        population.initialize("localhost:1234")
    with pytest.raises(ConfigError, match=r"process_id must be in \[0, 2\), got -1"):
        population.initialize("localhost:1234", 2, -1)
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "localhost:1234")
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    monkeypatch.setenv("JAX_PROCESS_ID", "2")
    with pytest.raises(ConfigError, match=r"process_id must be in \[0, 2\), got 2"):
        population.initialize()
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(ConfigError, match="JAX_NUM_PROCESSES and JAX_PROCESS_ID must be integers"):
        population.initialize()
    assert population.is_primary() and population.all_processes(True) and not population.all_processes(False)
    assert population.agree(lambda: 3) == 3
    with pytest.raises(ConfigError, match="^refused here$"):
        population.agree(lambda: (_ for _ in ()).throw(ConfigError("refused here")))


def test_meshes_and_population_sizes():
    mesh = population.make_mesh(1)
    assert mesh.axis_names == ("agents", "data") and dict(mesh.shape) == {"agents": 1, "data": 1}
    # Replicas take the data axis only where the devices divide them: here all share one.
    assert dict(population.make_mesh(replicas=2).shape) == {"agents": 1, "data": 1}
    for bad in (0, 2):
        with pytest.raises(ConfigError, match=rf"--devices must be in 1 \.\. 1, got {bad}"):
            population.make_mesh(bad)
    program = population.make_program(TrainConfig(hidden_sizes=(8,), total_steps=100, log_every=100,
                                                  learning_starts=10, batch_size=8), size=3, mesh=mesh)
    assert program.size == 3 and program.replicas == 1 and program.total_steps == 100
    like = program.abstract_state({"alpha": 0})
    assert like.buffer.data.obs.shape == (3, 1, 100, 3) and like.env_state.obs.shape == (3, 1, 1, 3)
    assert like.buffer.data.obs.sharding.spec == jax.sharding.PartitionSpec("agents", "data")


@pytest.mark.slow
def test_programs_compiled_side_by_side_equal_those_compiled_in_turn(monkeypatch):
    # Threads compile a run's programs side by side where there are cores to spare (a GPU host);
    # this 2-core CPU compiles them in turn. Both give the same programs, init included.
    cfg = TrainConfig(hidden_sizes=(8,), total_steps=100, log_every=100, learning_starts=10, batch_size=8)
    program = population.make_program(cfg, size=2)
    hp = program.loop.agent.hparams(cfg)
    like, inputs = program.abstract_state(hp), population.population_inputs(program, [hp, hp], [0, 1])
    in_turn = program.compile(like, hp)
    monkeypatch.setattr(population.os, "cpu_count", lambda: 8)
    side_by_side = program.compile(like, hp)
    assert set(in_turn) == set(side_by_side) == {"chunk", "eval", "init"}
    assert program.compile(like).keys() == {"chunk", "eval"}  # a resumed run needs no init
    states = [population.to_host(c["init"][0](*inputs)) for c in (in_turn, side_by_side)]
    for a, b, c in zip(*map(jax.tree.leaves, (*states, population.to_host(program.init(*inputs))))):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    runs = [population.to_host(c["chunk"][0](c["init"][0](*inputs))) for c in (in_turn, side_by_side)]
    for a, b in zip(*map(jax.tree.leaves, runs)):
        np.testing.assert_array_equal(a, b)


def test_programs_are_traced_in_turn_in_the_calling_thread_and_compiled_side_by_side(monkeypatch):
    # MuJoCo Warp names its FFI targets by a per-process count as programs trace: traced side by
    # side, the programs would take the names in a varying order, and their cache keys with them.
    import threading

    events = []

    class Lowered:
        def __init__(self, name):
            self.name = name

        def compile(self):
            events.append(("compile", self.name, threading.get_ident()))
            return f"compiled {self.name}"

    class Function:
        def __init__(self, name):
            self.name = name

        def lower(self, *args):
            events.append(("lower", self.name, threading.get_ident()))
            return Lowered(self.name)

    names = ("chunk", "eval", "init")
    monkeypatch.setattr(population.Program, "compiled_functions",
                        lambda self, like, hparams=None: {n: (Function(n), ()) for n in names})
    cfg = TrainConfig(hidden_sizes=(8,), total_steps=100, log_every=100, learning_starts=10, batch_size=8)
    program = population.make_program(cfg)
    main = threading.get_ident()
    for cores in (2, 8):  # in turn on this CPU; in threads where there are cores to spare
        events.clear()
        monkeypatch.setattr(population.os, "cpu_count", lambda: cores)
        compiled = program.compile(None, {})
        assert {n: c[0] for n, c in compiled.items()} == {n: f"compiled {n}" for n in names}
        assert all(seconds >= 0 for _, seconds in compiled.values())
        lowered = [(name, thread) for kind, name, thread in events if kind == "lower"]
        assert lowered == [(n, main) for n in names]
        threads = {thread for kind, _, thread in events if kind == "compile"}
        assert (threads == {main}) == (cores == 2)


def test_replica_config_splits_the_run_over_replicas():
    cfg = TrainConfig(num_envs=4, batch_size=256, buffer_size=100_001, learning_starts=1001, log_every=1000,
                      total_steps=20_000)
    local = population.replica_config(cfg, 2)
    assert (local.num_envs, local.batch_size, local.buffer_size, local.learning_starts) == (2, 128, 50_001, 501)
    # Both replicas together step as many envs per chunk and chunks as the global run.
    assert (local.log_every, local.total_steps) == (500, 10_000)
    assert population.replica_config(cfg, 1) == cfg
    with pytest.raises(ConfigError, match=r"num_envs \(4\) must be a multiple of the 3 replicas"):
        population.replica_config(cfg, 3)
    with pytest.raises(ConfigError, match=r"batch_size \(100\) must be a multiple of the 8 replicas"):
        population.replica_config(cfg.replace(num_envs=8, batch_size=100), 8)
    with pytest.raises(ConfigError, match="normalize_obs is not supported with data-parallel replicas"):
        population.replica_config(cfg.replace(normalize_obs=True), 2)


@flax.struct.dataclass
class _State:
    """The pytree kinds of a run's state: a buffer (a flax dataclass with a static field),
    typed PRNG keys, None leaves, int32 counters."""

    buffer: Any
    keys: Any
    none: Any
    step: Any
    empty: Any = None


def test_save_and_restore_a_state_with_typed_keys(tmp_path):
    buffer = ReplayBuffer.create(4, Transition(np.zeros(3, np.float32), np.zeros(1, np.float32),
                                               np.float32(0), np.zeros(3, np.float32), np.float32(0)))
    keys = jax.random.split(jax.random.key(3), 2)
    rows = Transition(np.ones((2, 3)), np.ones((2, 1)), np.arange(2.0), np.ones((2, 3)), np.zeros(2))
    # Zero-size leaves (an MJX state's contacts in a model without any) hold nothing to save.
    empty = (np.zeros((2, 0, 3), np.float32), jax.random.split(jax.random.key(1), (0, 2)))
    state = _State(buffer=buffer.add(rows), keys=keys, none=None, step=jax.numpy.int32(7), empty=empty)
    one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    like = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=one), state)
    ckpts = str(tmp_path / "checkpoints")
    path = checkpoint.save(ckpts, state, {"env_steps": 7}, keep=3)
    assert path == os.path.join(ckpts, "step_7") and checkpoint.list_steps(ckpts) == [(7, path)]
    checkpoint.verify(path)
    restored, meta = checkpoint.restore(path, lambda meta: like)
    assert meta == {"env_steps": 7, "format": checkpoint.FORMAT, "has_buffer": True, "buffer_capacity": 4}
    assert jax.tree.structure(restored) == jax.tree.structure(state) and restored.buffer.capacity == 4
    assert jax.dtypes.issubdtype(restored.keys.dtype, jax.dtypes.prng_key) and restored.none is None
    assert restored.empty[0].shape == (2, 0, 3) and restored.empty[0].dtype == np.float32
    assert restored.empty[1].shape == (0, 2) and jax.dtypes.issubdtype(restored.empty[1].dtype, jax.dtypes.prng_key)
    np.testing.assert_array_equal(jax.random.key_data(restored.keys), jax.random.key_data(keys))
    for a, b in zip(jax.tree.leaves(population.to_host(restored)), jax.tree.leaves(population.to_host(state))):
        np.testing.assert_array_equal(a, b)
    assert checkpoint.restore(path, lambda meta: like, with_buffer=False)[0].buffer is None
    other = like.replace(none=jax.ShapeDtypeStruct((2,), np.float32, sharding=one))
    with pytest.raises(checkpoint.CheckpointError, match="holds another state than this run's config builds"):
        checkpoint.restore(path, lambda meta: other)

    # A newer step name taken by a file is listed, read as damaged, and passed over.
    (tmp_path / "checkpoints" / "step_9").write_text("not a checkpoint")
    assert [s for s, _ in checkpoint.list_steps(ckpts)] == [7, 9]
    with pytest.raises(checkpoint.DamagedCheckpoint, match=r"^checkpoint \S*step_9 is not a directory$"):
        checkpoint.restore(os.path.join(ckpts, "step_9"), lambda meta: like)
    restored, meta, skipped = checkpoint.restore_newest(ckpts, lambda meta: like)
    assert meta["env_steps"] == 7 and skipped == [(os.path.join(ckpts, "step_9"),
                                                   f"checkpoint {ckpts}/step_9 is not a directory")]
    # The target may depend on each checkpoint's metadata; a ValueError from it marks that one damaged.
    checkpoint.save(ckpts, state, {"env_steps": 8}, keep=3)

    def like_at(meta):
        if meta["env_steps"] != 7:
            raise ValueError(f"is not step 7 (env_steps {meta['env_steps']})")
        return like

    restored, meta, skipped = checkpoint.restore_newest(ckpts, like_at)
    assert meta["env_steps"] == 7 and [error for _, error in skipped] == [
        f"checkpoint {ckpts}/step_9 is not a directory", f"checkpoint {ckpts}/step_8 is not step 7 (env_steps 8)"]
    # A file that no longer matches its checksum damages its checkpoint; keep drops the oldest.
    blob = max((p for p in (tmp_path / "checkpoints" / "step_8" / "state").rglob("*") if p.is_file()),
               key=lambda p: p.stat().st_size)
    blob.write_bytes(b"\0" * 7)
    with pytest.raises(checkpoint.DamagedCheckpoint, match=r"^checkpoint \S*step_8: file \S+ does not match its "
                                                         r"checksum$"):
        checkpoint.verify(os.path.join(ckpts, "step_8"))
    checkpoint.save(ckpts, state, {"env_steps": 10}, keep=2)
    assert [s for s, _ in checkpoint.list_steps(ckpts)] == [9, 10]


# ------------------------------------------------------------------------------------------
# Subprocesses: 4 and 2 CPU devices, two processes
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_sweep_sharded_over_four_devices_equals_one_device_and_resumes(tmp_path):
    out = _run("sharded", tmp_path, devices=4)
    assert out["devices"] == 4
    # 8 agents (4 lr x 2 seeds), 2 on each of the 4 devices, equal to the 1-device run.
    assert out["buffer_spec"] == "P('agents', 'data')" and out["rows_per_device"] == [2]
    assert out["devices_used"] == 4
    assert out["sharded_vs_one_device_tol_ratio"] <= 1.0  # allclose(rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(out["eval_sharded"], out["eval_one_device"], rtol=1e-5, atol=1e-3)
    assert out["ranking_sharded"] == out["ranking_one_device"]
    for name in ("config.json", "metrics.jsonl", "summary.md", "summary.csv", "ranking.png", "curves.png"):
        assert (tmp_path / "four" / name).is_file()
    assert json.loads((tmp_path / "four" / "config.json").read_text())["members"] == [{"lr": lr} for lr in
                                                                                      (1e-3, 3e-4, 1e-4, 3e-3)]
    # Stopped after the checkpoint at 200 steps, restored onto the 4-device mesh, continued:
    # the same agents, buffers and keys as the uninterrupted run, each chunk logged once.
    assert out["stopped"] and out["checkpoints_after_stop"] == [200]
    assert out["resumed_vs_uninterrupted_tol_ratio"] == 0.0
    assert out["resumed_buffer_equal"] and out["resumed_key_equal"]
    assert out["resumed_spec"] == "P('agents', 'data')"
    assert out["resumed_metric_steps"] == [100, 200, 300, 400] and out["resumed_metric_agents"] == [8] * 4
    assert out["checkpoints_at_end"] == [400]  # keep_checkpoints=1
    # 3 members x 2 seeds padded to 8 agents; the padding is invisible and changes nothing.
    assert out["padded_size"] == 8 and out["padded_history_shape"] == [6] and out["padded_final_eval_shape"] == [3, 2]
    assert out["padded_vs_full_tol_ratio"] == 0.0
    assert out["indivisible"] == "6 agents do not divide over 4 devices"


@pytest.mark.slow
def test_data_parallel_replicas_stay_identical(tmp_path):
    out = _run("data_parallel_tiny", tmp_path, devices=2)
    # 2 replicas on one device and on two devices: the same run.
    assert out["dp1_mesh"] == {"agents": 1, "data": 1} and out["dp2_mesh"] == {"agents": 1, "data": 2}
    assert out["dp1_vs_dp2_tol_ratio"] <= 1.0
    np.testing.assert_allclose(out["dp1_q_loss"], out["dp2_q_loss"], rtol=1e-5)
    np.testing.assert_allclose(out["dp1_episode_return"], out["dp2_episode_return"], rtol=1e-5)
    # On 2 devices: one env and half the buffer each, the same parameters on both.
    assert out["dp2_replicas_identical"]
    assert out["dp2_buffer_shape"] == [2, 2, 200, 3] and out["dp2_env_obs_shape"] == [2, 2, 1, 3]
    assert out["dp2_buffer_spec"] == "P('agents', 'data')" and out["dp2_shard_shapes"] == [[2, 1, 200, 3]] * 2
    assert out["dp2_buffers_differ"]
    # As many env and gradient steps as the run without replicas: 400 steps of 2 envs, an update
    # per iteration from step 100 on (the loop's counts, tests/test_train.py).
    assert out["dp2_env_steps"] == 400
    assert out["dp2_grad_steps"] == (400 - 100) // 2 + 1
    assert out["dp2_q_loss_finite"]


@pytest.mark.slow
def test_data_parallel_on_two_devices_solves_pendulum(tmp_path):
    # One device solves Pendulum within 20k steps (tests/test_train.py): two replicas on two
    # devices must reach the same threshold.
    out = _run("data_parallel_pendulum", tmp_path, devices=2)
    print("2-device data-parallel eval returns every 5k steps:", out["evals"], f"({out['wall_time']:.0f} s)")
    assert out["env_steps"] == 20_000 and out["eval_episodes"] == 10 and len(out["evals"]) == 4
    assert out["evals"][-1] >= -250.0
    # As many gradient steps as one device would take (2 per iteration from step 1000 on),
    # with identical parameters on both devices; each holds half of the 20k-transition buffer.
    assert out["grad_steps"] == (20_000 // 2 - 1_000 // 2 + 1) * 2
    assert out["replicas_identical"] and out["buffer_shape"] == [1, 2, 10_000, 3]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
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
    np.testing.assert_allclose(p0["final_eval"], reference["final_eval"], rtol=1e-5, atol=1e-3)
    # Process 0 wrote the run directory, process 1 nothing; metrics appear once.
    run = tmp_path / "run"
    assert p1["written"] == []
    assert {"config.json", "metrics.jsonl", "summary.md", "summary.csv"} <= set(p0["written"])
    for name in ("config.json", "metrics.jsonl", "summary.md", "summary.csv", "ranking.png", "curves.png"):
        assert (run / name).is_file()
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in rows] == [100, 200, 300]  # 3 chunks,
    assert all(len(r["q_loss"]) == 4 for r in rows)  # each over 2 members x 2 seeds
    # One checkpoint, holding the shards of both processes.
    assert [s for s, _ in checkpoint.list_steps(str(run / "checkpoints"))] == [300]
    for p in (p0, p1):
        assert p["agree_all"] is True and p["agree_mixed"] is False
        assert re.fullmatch(r"checkpoint \S*step_300: file \S+ does not match its checksum", p["damaged_resume"]), p
    assert sorted(os.listdir(run / "checkpoints")) == ["step_300"]  # nothing renamed
    # Process 1's memory check refused; process 0 refused with its message instead of waiting.
    assert re.fullmatch(r"the (replay buffer|networks, optimizer and env state) \(.*4 agents\) needs? .*, more than "
                        r"the 1\.0 KB of test memory; lower --.*", p1["one_refuses"]), p1["one_refuses"]
    assert p0["one_refuses"] == "process 1 refused: " + p1["one_refuses"]
    assert not (tmp_path / "refused").exists()
