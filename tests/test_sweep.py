"""Hyperparameter sweeps in one program: members equal their single runs, the run directory,
validation of the grid, the `jaxsac sweep` command, resuming, and the other commands on a
sweep's directory."""

import contextlib
import csv
import fcntl
import json
import os
import re
import shutil
import signal
import struct

import jax
import numpy as np
import pytest

from jaxsac import agents, sweep
from jaxsac.cli import main
from jaxsac.config import ConfigError, TrainConfig
from jaxsac.run import checkpoint, driver, population

# Every sweep here has 8 agents and these static settings, so they share one compilation.
TINY = dict(algo="v2", hidden_sizes=(16, 16), total_steps=400, log_every=100, eval_every=200,
            eval_episodes=2, learning_starts=100, batch_size=32, episode_length=50)
LRS = [1e-3, 3e-4, 1e-4, 3e-3]
BASE = TrainConfig(num_seeds=2, seed=3, **TINY)
MEMBERS = [{"lr": lr} for lr in LRS]
# The same run on the command line (its preset's other values are traced or unused by v2).
FLAGS = ["--algo", "v2", "--hidden-sizes", "16", "16", "--total-steps", "400", "--log-every", "100",
         "--eval-every", "200", "--eval-episodes", "2", "--learning-starts", "100", "--batch-size", "32",
         "--episode-length", "50", "--num-seeds", "2"]


def train(cfg, members=None, **kwargs):
    return driver.train(cfg, members, show=False, **kwargs)


def _networks(agent_state):
    return {k: v for k, v in vars(agent_state).items() if k.endswith("params") or k in ("log_alpha", "hparams")}


def _assert_same_agents(result, member, single, num_seeds):
    for k in range(num_seeds):
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6),
                     _networks(result.agent(member, k)), _networks(single.agent(0, k)))
        np.testing.assert_allclose(result.final_eval[member, k], single.final_eval[0, k], rtol=1e-5, atol=1e-3)


def _rows(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def _final(run):
    """The final eval return of a sweep directory, [members, seeds]."""
    return np.asarray(_rows(run)[-1]["eval_return_mean"], np.float64).reshape(len(LRS), -1)


def _restored(run, step=None):
    """The whole population state of a checkpoint (buffers included), as numpy."""
    return population.to_host(driver.restore_run(str(run), step, with_buffer=True)[1])


def _assert_bitwise_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for (path, x), y in zip(jax.tree_util.tree_flatten_with_path(a)[0], jax.tree.leaves(b)):
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), jax.tree_util.keystr(path)


def _abstract(tree):
    return jax.tree.map(lambda x: (x.shape, x.dtype, x.sharding), tree)


def _snapshot(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _damage_arrays(step_dir):
    blobs = [p for p in (step_dir / "state").rglob("*") if p.is_file() and p.stat().st_size > 0]
    assert blobs, sorted(str(p) for p in step_dir.rglob("*"))
    for blob in blobs:
        blob.write_bytes(b"\0" * 7)


@pytest.fixture(scope="session")
def whole_sweep(tmp_path_factory):
    """A finished 400-step sweep of 4 learning rates x 2 seeds (seeds 3 and 4), checkpointed
    every 100 steps keeping 2: its directory, built once for all workers of the session. Tests
    copy it before they change anything in it."""
    base = tmp_path_factory.getbasetemp()
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "whole-sweep"
    root.mkdir(exist_ok=True)
    run = root / "run"
    with open(root / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (run / "summary.csv").exists():
            shutil.rmtree(run, ignore_errors=True)
            train(BASE.replace(checkpoint_every=100, keep_checkpoints=2), MEMBERS, out=str(run))
    return run


# ------------------------------------------------------------------------------ members and runs


@pytest.mark.slow
def test_a_sweep_of_four_learning_rates_equals_each_member_run_alone(whole_sweep):
    run = whole_sweep
    program, state, meta, record, cfg = driver.restore_run(str(run))
    assert record["members"] == MEMBERS and record["replicas"] == 1 and record["format"] == 2
    assert cfg == BASE.replace(checkpoint_every=100, keep_checkpoints=2) and program.size == 8  # no padding
    assert meta["env_steps"] == 400
    final = _final(run)
    for m, lr in enumerate(LRS):
        alone = TrainConfig(num_seeds=2, seed=3, **{**TINY, "policy_lr": lr, "q_lr": lr, "v_lr": lr, "alpha_lr": lr})
        assert driver.member_config(BASE, {"lr": lr}, 1) == alone.replace(seed=4, num_seeds=1)
        single = train(alone)  # seeds 3 and 4, as the member's seeds 0 and 1
        for k in range(2):
            mine = jax.tree.map(lambda x: np.asarray(x[m * 2 + k, 0]), state.agent)
            jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6),
                         _networks(population.to_host(mine)), _networks(single.agent(0, k)))
            np.testing.assert_allclose(final[m, k], single.final_eval[0, k], rtol=1e-5, atol=1e-3)
    # Different learning rates really trained differently.
    kernels = np.asarray(state.agent.policy_params["params"]["mean"]["kernel"])[::2, 0]
    assert all(not np.allclose(kernels[0], kernels[m]) for m in range(1, 4))

    # The run directory: one row a chunk, every metric a list over the 8 agents.
    rows = _rows(run)
    assert [r["env_steps"] for r in rows] == [100, 200, 300, 400]
    assert all(len(r["q_loss"]) == 8 and len(r["episode_return"]) == 8 for r in rows)
    assert ["eval_return_mean" in r for r in rows] == [False, True, False, True]
    assert len(rows[-1]["eval_return_std"]) == 8
    with open(run / "summary.csv") as f:
        table = list(csv.DictReader(f))
    assert list(table[0]) == ["rank", "member", "lr", "eval_return_mean", "eval_return_std", "seed_3", "seed_4"]
    means = [float(row["eval_return_mean"]) for row in table]
    assert [int(row["rank"]) for row in table] == [1, 2, 3, 4] and means == sorted(means, reverse=True)
    best = int(table[0]["member"])
    assert best == int(np.argmax(final.mean(axis=1)))
    assert float(table[0]["eval_return_std"]) == pytest.approx(np.std(final[best]), abs=0.01)
    assert [float(table[0][f"seed_{s}"]) for s in (3, 4)] == pytest.approx(final[best], abs=0.01)
    assert [r["member"] for r in sweep.rank(MEMBERS, final)] == [int(row["member"]) for row in table]
    summary_md = (run / "summary.md").read_text()
    assert summary_md.count("\n| ") == 5 and "±" in summary_md  # header + 4 members
    for name in ("ranking.png", "curves.png"):
        png = (run / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step_300", "step_400"]


@pytest.mark.slow
def test_every_traced_hyperparameter_is_applied_per_member():
    base = TrainConfig(num_seeds=4, **TINY)  # 2 members x 4 seeds: the same 8-agent program
    every = {"alpha": 0.5, "tau": 0.02, "gamma": 0.9, "reward_scale": 5.0, "target_entropy": -2.0,
             "lr": 5e-4, "q_lr": 2e-3}
    other = {"alpha": 2.0, "policy_lr": 1e-4}
    result = train(base, [every, other])
    assert result.members == [every, other]
    # Member 0's first two seeds against a run of them alone (two seeds: a program other tests share).
    _assert_same_agents(result, 0, train(driver.member_config(base, every).replace(num_seeds=2)), 2)
    f32 = lambda *xs: tuple(float(np.float32(x)) for x in xs)  # noqa: E731
    for k in range(4):
        hp, hp_other = result.agent(0, k).hparams, result.agent(1, k).hparams
        assert tuple(float(hp[n]) for n in ("q_lr", "policy_lr", "alpha_lr")) == f32(2e-3, 5e-4, 5e-4)
        assert tuple(float(hp[n]) for n in ("gamma", "tau", "reward_scale", "target_entropy")) == f32(0.9, 0.02, 5, -2)
        assert float(hp_other["policy_lr"]) == f32(1e-4)[0] and float(hp_other["target_entropy"]) == -1.0
        assert (float(hp_other["q_lr"]), float(hp_other["tau"])) == f32(base.q_lr, base.tau)
    # The initial temperature: log alpha before any update (the updates then move it).
    program, _, hparams, seeds = driver.build(base, [every, other])
    fresh = population.to_host(program.init(*population.population_inputs(program, hparams, seeds)).agent)
    np.testing.assert_allclose(np.exp(fresh.log_alpha[:, 0]), [0.5] * 4 + [2.0] * 4, rtol=1e-6)
    # Members differ only in traced values: sweeps of one static config are one program, and so
    # is a base whose per-dimension target entropy differs (it is traced too).
    half = base.replace(target_entropy_per_action=-0.5)
    half_program, _, half_hparams, _ = driver.build(half, [{}, {"tau": 0.01}])
    assert [h["target_entropy"] for h in half_hparams] == [-0.5] * 8
    texts = {p.run_chunk.lower(p.abstract_state(h[0])).as_text() for p, h in
             ((program, hparams), (half_program, half_hparams), (result.program, hparams))}
    assert len(texts) == 1


def _sweepable(cfg):
    return agents.make(cfg, 1, 1).sweepable


def test_members_expand_from_a_grid_or_a_list():
    base = TrainConfig(**TINY)
    assert sweep.expand(base, _sweepable(base), grid={"lr": [1e-3, 1e-4], "tau": [0.01, 0.02]}) == [
        {"lr": 1e-3, "tau": 0.01}, {"lr": 1e-3, "tau": 0.02}, {"lr": 1e-4, "tau": 0.01}, {"lr": 1e-4, "tau": 0.02}]
    assert sweep.expand(base, _sweepable(base), members=[{"gamma": 0.9}, {"alpha": 2}]) == [
        {"gamma": 0.9}, {"alpha": 2.0}]
    assert sweep.expand(base, _sweepable(base)) == [{}]
    cfg = driver.member_config(base, {"lr": 1e-3, "q_lr": 5e-3}, seed_index=2)
    assert (cfg.policy_lr, cfg.q_lr, cfg.v_lr, cfg.alpha_lr, cfg.seed, cfg.num_seeds) == (1e-3, 5e-3, 1e-3, 1e-3, 2, 1)
    assert sweep.parse_grid(["lr=1e-3,3e-4", "target-entropy=-1"]) == {"lr": [1e-3, 3e-4], "target_entropy": [-1.0]}
    assert sweep.parse_grid([]) is None
    assert sweep.describe({"lr": 3e-4, "tau": 0.01}) == "lr=0.0003, tau=0.01" and sweep.describe({}) == "base"


@pytest.mark.parametrize(
    "base, kwargs, message",
    [
        ({}, {"grid": {"foo": [1.0]}},
         r"cannot sweep foo: it is not a hyperparameter; algo v2 can sweep policy_lr, q_lr, gamma, tau, reward_scale, "
         r"alpha, alpha_lr, target_entropy, target_entropy_per_action, lr$"),
        ({}, {"grid": {"hidden_sizes": [(8, 8)]}}, r"cannot sweep hidden_sizes: it is static"),
        ({}, {"grid": {"num_envs": [1, 2]}}, r"cannot sweep num_envs: it is static"),
        ({}, {"members": [{"algo": "v1"}]}, r"cannot sweep algo: it is static"),
        ({}, {"members": [{"env": "ant"}]}, r"cannot sweep env: it is static"),
        ({}, {"grid": {"lr": [1e-3, 0.0]}}, r"member 1 \(lr=0\): \w*lr must be > 0, got 0"),
        ({}, {"grid": {"q_lr": [-1e-3]}}, r"member 0 \(q_lr=-0.001\): q_lr must be > 0, got -0.001"),
        ({}, {"grid": {"gamma": [0.99, 1.5]}}, r"member 1 \(gamma=1.5\): gamma must be in \[0, 1\], got 1.5"),
        ({}, {"grid": {"tau": [0.0]}}, r"tau must be in \(0, 1\]"),
        ({}, {"grid": {"alpha": [-0.1]}}, r"alpha must be > 0"),
        ({}, {"grid": {"reward_scale": [float("nan")]}}, r"member 0: reward_scale must be a finite number, got nan"),
        ({}, {"grid": {"reward_scale": [1e39]}}, r"reward_scale must be finite and within float32 range"),
        ({}, {"grid": {"tau": [True]}}, r"member 0: tau must be a finite number, got True"),
        ({}, {"grid": {"tau": "0.01"}}, r"grid values of tau must be a non-empty list"),
        ({}, {"grid": {"tau": []}}, r"grid values of tau must be a non-empty list"),
        ({}, {"grid": {}}, r"grid must be a non-empty mapping"),
        ({}, {"members": []}, r"members must be a non-empty list"),
        ({}, {"members": [0.1]}, r"member 0 must be an object of name: value, got 0.1"),
        ({}, {"grid": {"lr": [1e-3]}, "members": [{}]}, r"either --grid or --members"),
        ({}, {"grid": {"v_lr": [1e-3]}}, r"cannot sweep v_lr: algo v2 does not use it"),
        ({"algo": "v1"}, {"grid": {"target_entropy": [-1.0]}}, r"cannot sweep target_entropy: algo v1 does not use it"),
        ({"learn_alpha": False}, {"grid": {"alpha_lr": [1e-3]}},
         r"cannot sweep alpha_lr: algo v2 without a learned temperature does not use it"),
    ],
)
def test_invalid_sweeps_fail_with_one_line_messages(base, kwargs, message):
    cfg = TrainConfig(**{**TINY, **base})
    with pytest.raises(ConfigError, match=message) as info:
        sweep.expand(cfg, _sweepable(cfg), **kwargs)
    assert "\n" not in str(info.value)
    if "members" in kwargs and "grid" not in kwargs:  # the driver checks the members it is given alike
        with pytest.raises(ConfigError, match=message):
            train(cfg, kwargs["members"])


# ---------------------------------------------------------------------------------- the command


def test_sweep_command_refuses_bad_input_before_it_writes(tmp_path, capsys):
    members_file = tmp_path / "members.json"
    members_file.write_text(json.dumps([{"gamma": 0.9}, {"gamma": 0.95, "alpha": 0.5}]))
    out = tmp_path / "run"
    for args, message in [
        ([], "jaxsac sweep needs --grid NAME=V1,V2,... or --members"),
        (["--grid", "hidden_sizes=8"], "cannot sweep hidden_sizes: it is static"),
        (["--grid", "lr"], "grid entries are NAME=V1,V2,..., got 'lr'"),
        (["--grid", "lr=fast"], "grid values of lr must be numbers, got 'fast'"),
        (["--grid", "matmul_dtype=bfloat16"], "cannot sweep matmul_dtype: it is static"),
        (["--grid", "lr=1e-3", "tau=0.01", "lr=1e-4"], "grid axis lr is given twice"),
        (["--grid", "lr=1e-3", "--members", str(members_file)], "give either --grid or --members, not both"),
        (["--members", "nope.json"], "--members is neither a JSON list nor a file: 'nope.json'"),
        (["--members", "[{\"gamma\": 2}]"], "member 0 (gamma=2): gamma must be in [0, 1], got 2.0"),
        (["--members", "[{\"gamma\": "], "--members is not valid JSON"),
        (["--total-steps", "0", "--grid", "lr=1e-3"], "--total-steps must be > 0"),
        (["--grid", "lr=1e-3", "--devices", "0"], "--devices must be in 1 .. 1, got 0"),
        (["--grid", "lr=1e-3", "--env", "nope"], "unknown env 'nope'"),
        (["--grid", "lr=1e-3", "--buffer-size", "2000000000", "--total-steps", "2000000000"],
         "the replay buffer (2,000,000,000 transitions x 2 agents) needs 144.0 GB, more than the"),
        (["--grid", "reward_scale=1e39"], "reward_scale must be finite and within float32 range"),
    ]:
        assert main(["sweep", *FLAGS, "--out", str(out), *args]) == 2, args
        err = capsys.readouterr().err
        assert err.startswith("jaxsac: error: ") and message in err and err.count("\n") == 1, (args, err)
        assert not out.exists(), args
    cfg = TrainConfig(**TINY)
    assert sweep.expand(cfg, _sweepable(cfg), members=sweep.parse_members(str(members_file)))[1] == {
        "gamma": 0.95, "alpha": 0.5}


def test_a_sweep_whose_evaluation_does_not_fit_is_refused_before_it_writes(tmp_path, monkeypatch, capsys):
    from jaxsac.run import memory

    # 4 agents' state is well under 1 MB, so it passes the state's check; their 20,000
    # evaluation episodes each need 2.9 MB of env states alone.
    monkeypatch.setattr(memory, "available", lambda held=0, devices=None: (2_000_000, "test memory"))
    out = tmp_path / "run"
    argv = [*FLAGS, "--total-steps", "200", "--eval-episodes", "20000", "--grid", "lr=1e-3,3e-4", "--out", str(out)]
    assert main(["sweep", *argv]) == 2
    err = capsys.readouterr().err
    assert re.fullmatch(r"jaxsac: error: evaluating 20,000 episodes at once x 4 agents needs at least 2\.9 MB, more "
                        r"than the 1\.\d MB of test memory left for it; lower --eval-episodes\n", err), err
    assert not out.exists()  # no config, members or metrics


def _hold_lock(run):
    """The run directory's lock, held through an open file of our own (as another process
    would hold it)."""
    fd = os.open(run / ".lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    return contextlib.closing(os.fdopen(fd))


@pytest.mark.slow
def test_sweep_command(tmp_path, capsys):
    out = tmp_path / "run"
    grid = ["--grid", "lr=1e-3,3e-4", "tau=0.005,0.01"]
    assert main(["sweep", *FLAGS, "--out", str(out), *grid]) == 0
    printed = capsys.readouterr().out
    assert "| rank | member | lr | tau | eval return | seed 0 | seed 1 |" in printed
    assert re.search(r"jaxsac: done: 400 env steps; eval return \S+ \(mean over 8 agents, min \S+, max \S+\); "
                     rf"run directory {re.escape(str(out))}\n$", printed), printed
    record = json.loads((out / "config.json").read_text())
    assert record["format"] == 2 and record["replicas"] == 1 and len(record["members"]) == 4
    assert record["members"][3] == {"lr": 3e-4, "tau": 0.01} and record["config"]["num_seeds"] == 2
    for name in ("config.json", "metrics.jsonl", "summary.md", "summary.csv", "ranking.png", "curves.png"):
        assert (out / name).is_file(), name
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step_400"]
    assert any(p.name.startswith("events.out.tfevents") for p in (out / "tb").iterdir())
    with open(out / "summary.csv") as f:
        table = list(csv.DictReader(f))
    assert {(float(r["lr"]), float(r["tau"])) for r in table} == {(a, b) for a in (1e-3, 3e-4) for b in (0.005, 0.01)}
    assert [len(r["q_loss"]) for r in _rows(out)] == [8] * 4
    # Resuming the finished sweep trains nothing more and changes nothing.
    before = _snapshot(out)
    assert main(["sweep", "--resume", str(out)]) == 0
    assert f"jaxsac: {out} is already at env step 400 of 400; extend it with --resume" in capsys.readouterr().err
    assert _snapshot(out) == before
    # A resume continues the sweep's own members and config.
    assert main(["sweep", "--resume", str(out), "--grid", "lr=1e-3,1e-4"]) == 2
    assert "--resume continues the run's own members; drop --grid/--members" in capsys.readouterr().err
    assert main(["sweep", "--resume", str(out), "--gamma", "0.9"]) == 2
    assert f"--gamma 0.9 conflicts with the saved config of {out} (0.99)" in capsys.readouterr().err
    # While another process holds the directory, a resume stops at once and changes nothing.
    with _hold_lock(out):
        assert main(["sweep", "--resume", str(out), "--total-steps", "500"]) == 2
    assert f"is training in {out}; wait for it to finish" in capsys.readouterr().err
    assert _snapshot(out) == before
    nowhere = tmp_path / "nowhere"
    assert main(["sweep", "--resume", str(nowhere)]) == 2
    assert f"jaxsac: error: run directory {nowhere} does not exist\n" == capsys.readouterr().err
    assert not nowhere.exists()
    # Nor can a fresh sweep write into it (its old checkpoints would be mixed in); nothing changes.
    assert main(["sweep", *FLAGS, "--out", str(out), "--grid", "lr=1e-3,1e-4"]) == 2
    assert "already exists and is not empty" in capsys.readouterr().err
    assert _snapshot(out) == before
    # With no checkpoint left, a resume is refused in one line and changes nothing else.
    shutil.rmtree(out / "checkpoints")
    before = _snapshot(out)
    assert main(["sweep", "--resume", str(out), "--total-steps", "500"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxsac: error: cannot resume: no checkpoints in ") and err.count("\n") == 1, err
    assert _snapshot(out) == before


# -------------------------------------------------------------------------------------- resuming


@pytest.mark.slow
def test_a_finished_sweep_extended_with_more_steps_equals_the_longer_sweep(tmp_path, whole_sweep, capsys):
    run = tmp_path / "run"
    cfg = BASE.replace(checkpoint_every=100, keep_checkpoints=2)
    # The 200-step sweep's buffers hold 200 slots; extending it to 400 steps grows them to 400.
    short = train(cfg.replace(total_steps=200), MEMBERS, out=str(run))
    assert short.state.buffer.capacity == 200 and not (run / "checkpoints" / "step_400").exists()
    assert main(["sweep", "--resume", str(run), "--total-steps", "100"]) == 2
    assert "--total-steps can only grow on resume (saved 200, given 100)\n" in capsys.readouterr().err
    extended = train(cfg, MEMBERS, out=str(run), resume=True)
    assert extended.state.buffer.capacity == 400
    # The resumed state, grown to 400 slots, is the state the programs were compiled for.
    assert _abstract(extended.state) == _abstract(extended.program.abstract_state(driver.build(cfg, MEMBERS)[2][0]))
    _assert_bitwise_equal(_restored(run), _restored(whole_sweep))  # agents, buffers, envs, keys
    np.testing.assert_array_equal(extended.final_eval, _final(whole_sweep))
    assert json.loads((run / "config.json").read_text())["config"]["total_steps"] == 400
    assert [r["env_steps"] for r in _rows(run)] == [100, 200, 300, 400]
    assert (run / "summary.csv").read_text() == (whole_sweep / "summary.csv").read_text()


@pytest.mark.slow
def test_sweep_resume_passes_over_a_damaged_newest_checkpoint_and_keeps_it(tmp_path, capsys, whole_sweep):
    run = tmp_path / "run"
    shutil.copytree(whole_sweep, run)
    ckpts = run / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["step_300", "step_400"]
    _damage_arrays(ckpts / "step_400")
    damaged = _snapshot(ckpts / "step_400")
    capsys.readouterr()

    cfg = BASE.replace(checkpoint_every=100, keep_checkpoints=2)
    resumed = train(cfg, MEMBERS, out=str(run), resume=True)
    err = capsys.readouterr().err
    assert re.fullmatch(r"jaxsac: warning: checkpoint \S*step_400: file \S+ does not match its checksum; it is kept "
                        r"as \S*damaged-step_400 and the run resumes from env step 300\n", err), err
    # The last chunk ran again from step 300: the same population as the uninterrupted sweep.
    _assert_bitwise_equal(_restored(run), _restored(whole_sweep))
    np.testing.assert_array_equal(resumed.final_eval, _final(whole_sweep))
    assert _snapshot(ckpts / "damaged-step_400") == damaged
    assert sorted(p.name for p in ckpts.iterdir()) == ["damaged-step_400", "step_300", "step_400"]
    assert [r["env_steps"] for r in _rows(run)] == [100, 200, 300, 400]

    # Every checkpoint damaged: a one-line error, and nothing in the run directory changes.
    _damage_arrays(ckpts / "step_300")
    _damage_arrays(ckpts / "step_400")
    before = _snapshot(run)
    with pytest.raises(checkpoint.DamagedCheckpoint, match=r"^checkpoint \S*step_400: file \S+ does not match its "
                                                         r"checksum \(and 1 older\)$") as info:
        train(cfg, MEMBERS, out=str(run), resume=True)
    assert "\n" not in str(info.value)
    assert _snapshot(run) == before


@pytest.mark.slow
def test_ctrl_c_ends_a_sweep_after_its_chunk_with_a_checkpoint_and_resume_finishes_it(
        tmp_path, capsys, monkeypatch, whole_sweep):
    flags = [*FLAGS, "--seed", "3", "--grid", "lr=" + ",".join(map(str, LRS))]
    run = tmp_path / "run"
    plain = driver.train

    def interrupted_in_chunk_2(*args, **kwargs):
        def report(row):
            if row["env_steps"] == 200:  # as a Ctrl-C while chunk 2 runs would
                signal.raise_signal(signal.SIGINT)
        return plain(*args, callback=report, **kwargs)

    monkeypatch.setattr(driver, "train", interrupted_in_chunk_2)
    handler = signal.getsignal(signal.SIGINT)  # SIG_IGN where the suite runs as a background job
    assert main(["sweep", *flags, "--out", str(run)]) == 0
    err = capsys.readouterr().err
    assert "interrupted: finishing the current chunk and saving a checkpoint" in err
    assert f"stopped at env step 200; checkpoint saved. Resume with: jaxsac train --resume {run}" in err
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step_200"]
    assert not (run / "summary.md").exists()
    assert [r["env_steps"] for r in _rows(run)] == [100, 200]
    assert signal.getsignal(signal.SIGINT) is handler

    monkeypatch.undo()
    assert main(["sweep", "--resume", str(run)]) == 0
    # The same sweep as one that ran through (the fixture, through the Python API).
    assert [r["env_steps"] for r in _rows(run)] == [100, 200, 300, 400]
    np.testing.assert_array_equal(_final(run), _final(whole_sweep))
    assert (run / "summary.csv").read_text() == (whole_sweep / "summary.csv").read_text()


# ------------------------------------------------------------------ the other commands on a sweep


def _tb_scalars(tb_dir):
    """tag -> [(step, value)] of the TensorBoard event files in `tb_dir` (TFRecord framing)."""
    from tensorboardX.proto import event_pb2

    out: dict = {}
    for path in sorted(tb_dir.glob("events.out.tfevents.*")):
        data, i = path.read_bytes(), 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i:i + 8])
            event = event_pb2.Event.FromString(data[i + 12:i + 12 + n])
            i += 12 + n + 4
            for value in event.summary.value:
                out.setdefault(value.tag, []).append((event.step, value.simple_value))
    return out


@pytest.mark.slow
def test_a_sweep_directory_works_with_plot_eval_render_and_tensorboard(tmp_path, capsys, whole_sweep):
    from jaxsac.plotting import load_curves

    run = whole_sweep
    final = _final(run)
    # plot: a curve per member, each over its 2 seeds.
    curves = load_curves(str(run))
    assert [c.name for c in curves] == [f"run [{m}: lr={lr:g}]" for m, lr in enumerate(LRS)]
    assert all(c.returns.shape == (2, 2) and c.env_steps.tolist() == [200, 400] for c in curves)
    np.testing.assert_allclose([c.returns[-1] for c in curves], final)
    png = tmp_path / "curves.png"
    assert main(["plot", str(run), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"written to {png}" in capsys.readouterr().out

    # eval: every agent of the newest checkpoint; the run's own 2 episodes give its final eval.
    report_path = tmp_path / "eval.json"
    assert main(["eval", str(run), "--episodes", "2", "--out", str(report_path)]) == 0
    assert f"written to {report_path}" in capsys.readouterr().out
    report = first = json.loads(report_path.read_text())
    assert report["env_steps"] == 400 and report["episodes_per_agent"] == 2
    assert report["agents"][:3] == ["member 0, seed 3", "member 0, seed 4", "member 1, seed 3"]
    assert len(report["agents"]) == 8 and np.shape(report["eval_returns"]) == (8, 2)
    np.testing.assert_allclose(np.reshape(report["eval_return_mean"], (4, 2)), final, rtol=1e-5, atol=1e-3)
    assert main(["eval", str(run), "--episodes", "3", "--step", "300", "--out", str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    assert report["env_steps"] == 300 and np.shape(report["eval_returns"]) == (8, 3)
    assert not (run / "eval.json").exists()

    # render: member 2, seed 1 (seed 4) plays the first episode of its evaluation.
    gif = tmp_path / "member2.gif"
    assert main(["render", str(run), "--member", "2", "--seed", "1", "--out", str(gif)]) == 0
    printed = capsys.readouterr().out
    found = re.search(r"rendered a deterministic episode of member 2, seed 4 at env step 400 \(return (\S+)\) to ",
                      printed)
    assert found, printed
    assert float(found.group(1)) == pytest.approx(first["eval_returns"][2 * 2 + 1][0], abs=0.1)
    assert gif.read_bytes()[:6] == b"GIF89a"
    for args, message in [(["--member", "4"], "--member must be in 0 .. 3, got 4"),
                          (["--seed", "2"], "--seed must be in 0 .. 1, got 2")]:
        assert main(["render", str(run), *args, "--out", str(gif)]) == 2
        assert message in capsys.readouterr().err

    # tb/: the mean over all agents, and over each member's seeds.
    scalars = _tb_scalars(run / "tb")
    assert [s for s, _ in scalars["train/q_loss"]] == [100, 200, 300, 400]
    for m in range(4):
        assert [s for s, _ in scalars[f"member_{m}/train/q_loss"]] == [100, 200, 300, 400]
        (step, value), = scalars[f"member_{m}/eval/return_mean"][-1:]
        assert step == 400 and value == pytest.approx(final[m].mean(), rel=1e-5, abs=1e-3)
    assert scalars["eval/return_mean"][-1][1] == pytest.approx(final.mean(), rel=1e-5, abs=1e-3)
    assert "time/steps_per_second" in scalars
