"""Hyperparameter sweeps in one program: members equal their single runs, the run directory,
validation of the grid, and the `jaxsac sweep` command."""

import csv
import json
import logging
import re
import shutil

import jax
import numpy as np
import pytest

from jaxsac import sweep
from jaxsac.config import ConfigError, TrainConfig
from jaxsac.train import train

# Every sweep here shares these static settings (and 8 agents), so they share one compilation.
TINY = dict(algo="v2", hidden_sizes=(16, 16), total_steps=400, log_every=100, eval_every=200,
            eval_episodes=2, learning_starts=100, batch_size=32, episode_length=50)
LRS = [1e-3, 3e-4, 1e-4, 3e-3]


def _params(agent, k=None):
    tree = agent.policy_params, agent.q_params, agent.target_params, agent.log_alpha, agent.hparams
    return jax.tree.map(lambda x: np.asarray(x if k is None else x[k]), tree)


def _assert_same_agents(result, member, single, num_seeds):
    for k in range(num_seeds):
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6),
                     _params(result.agent(member, k)), _params(single.state.agent, k))
        np.testing.assert_allclose(result.final_eval[member, k], single.final_eval["eval_return_mean"][k],
                                   rtol=1e-5, atol=1e-3)


def _assert_nothing_left_to_compile(result, caplog):
    """The sweep compiled its programs on its abstract state before anything ran: a jit call on
    the real state must find them (same types, shardings included), not compile them again."""
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level(logging.WARNING):
            caplog.clear()
            result.population.evaluate(result.state)
            result.population.run_chunk(result.state)  # donates the state: call it last
            compiled = [r.getMessage() for r in caplog.records if "Finished XLA compilation" in r.getMessage()]
    finally:
        jax.config.update("jax_log_compiles", False)
    assert compiled == []


def test_a_sweep_of_four_learning_rates_equals_each_member_run_alone(tmp_path, caplog):
    base = TrainConfig(num_seeds=2, seed=3, **TINY)
    result = sweep.sweep(base, grid={"lr": LRS}, out=str(tmp_path), checkpoint_every=0)
    assert result.members == [{"lr": lr} for lr in LRS] and result.padding == 0
    for m, lr in enumerate(LRS):
        alone = TrainConfig(num_seeds=2, seed=3, **{**TINY, "policy_lr": lr, "q_lr": lr, "v_lr": lr, "alpha_lr": lr})
        assert sweep.member_config(base, {"lr": lr}, 1) == alone.replace(seed=4, num_seeds=1)
        _assert_same_agents(result, m, train(alone), 2)  # seeds 3 and 4, as members' seeds 0 and 1
    # Different learning rates really trained differently.
    kernels = [np.asarray(result.agent(m, 0).policy_params["params"]["mean"]["kernel"]) for m in range(4)]
    assert all(not np.allclose(kernels[0], kernels[m]) for m in range(1, 4))

    # The run directory.
    record = json.loads((tmp_path / "config.json").read_text())
    assert record["num_members"] == 4 and record["num_seeds"] == 2 and record["grid"] == {"lr": LRS}
    assert record["config"]["seed"] == 3
    assert json.loads((tmp_path / "members.json").read_text()) == {str(m): {"lr": lr} for m, lr in enumerate(LRS)}
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 4 * 8  # 4 chunks x 4 members x 2 seeds
    assert {(r["member"], r["seed"]) for r in rows} == {(m, s) for m in range(4) for s in (3, 4)}
    last = [r for r in rows if r["chunk"] == 3]
    assert all(r["env_steps"] == 400 and len(r["eval_returns"]) == 2 for r in last)
    for r in last:
        assert r["eval_return_mean"] == pytest.approx(float(result.final_eval[r["member"], r["seed"] - 3]))
    with open(tmp_path / "summary.csv") as f:
        table = list(csv.DictReader(f))
    means = [float(row["eval_return_mean"]) for row in table]
    assert [int(row["rank"]) for row in table] == [1, 2, 3, 4] and means == sorted(means, reverse=True)
    expected = np.mean(result.final_eval, axis=1)
    assert int(table[0]["member"]) == int(np.argmax(expected))
    best = int(table[0]["member"])
    assert float(table[0]["eval_return_std"]) == pytest.approx(np.std(result.final_eval[best]), abs=0.01)
    summary_md = (tmp_path / "summary.md").read_text()
    assert summary_md.count("\n| ") == 5 and "±" in summary_md  # header + 4 members
    png = (tmp_path / "ranking.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    assert result.summary[0]["member"] == int(table[0]["member"])
    _assert_nothing_left_to_compile(result, caplog)


def test_every_traced_hyperparameter_is_applied_per_member():
    base = TrainConfig(num_seeds=4, **TINY)  # 2 members x 4 seeds: the same 8-agent program
    every = {"alpha": 0.5, "tau": 0.02, "gamma": 0.9, "reward_scale": 5.0, "target_entropy": -2.0,
             "lr": 5e-4, "q_lr": 2e-3}
    result = sweep.sweep(base, members=[every, {"alpha": 2.0, "policy_lr": 1e-4}])
    _assert_same_agents(result, 0, train(sweep.member_config(base, every).replace(num_seeds=4)), 4)
    for k in range(4):
        hp, other = result.agent(0, k).hparams, result.agent(1, k).hparams
        assert (float(hp.q_lr), float(hp.policy_lr), float(hp.v_lr), float(hp.alpha_lr)) == tuple(
            float(np.float32(x)) for x in (2e-3, 5e-4, 5e-4, 5e-4))
        assert (float(hp.gamma), float(hp.tau), float(hp.reward_scale), float(hp.target_entropy)) == tuple(
            float(np.float32(x)) for x in (0.9, 0.02, 5.0, -2.0))
        assert float(other.policy_lr) == float(np.float32(1e-4)) and float(other.target_entropy) == -1.0
        assert float(other.q_lr) == float(np.float32(base.q_lr)) and float(other.tau) == float(np.float32(base.tau))
    # The initial temperature: log alpha before any update (the updates then move it).
    fresh = sweep._population(sweep._static_config(base), result.mesh)
    inputs = sweep.population_inputs(base, result.members, 1, 8)
    np.testing.assert_allclose(np.exp(inputs[2]), [0.5] * 4 + [2.0] * 4, rtol=1e-6)
    assert fresh is result.population  # sweeps of the same static config share one compilation
    # The per-dimension target is traced too: a base that changes it shares the program.
    half = base.replace(target_entropy_per_action=-0.5)
    assert sweep._static_config(half) == sweep._static_config(base)
    assert sweep.population_inputs(half, [{}], 1, 4)[1].target_entropy.tolist() == [-0.5] * 4


def test_members_expand_from_a_grid_or_a_list():
    base = TrainConfig(**TINY)
    assert sweep.expand_members(base, grid={"lr": [1e-3, 1e-4], "tau": [0.01, 0.02]}) == [
        {"lr": 1e-3, "tau": 0.01}, {"lr": 1e-3, "tau": 0.02}, {"lr": 1e-4, "tau": 0.01}, {"lr": 1e-4, "tau": 0.02}]
    assert sweep.expand_members(base, members=[{"gamma": 0.9}, {"alpha": 2}]) == [{"gamma": 0.9}, {"alpha": 2.0}]
    assert sweep.expand_members(base) == [{}]
    cfg = sweep.member_config(base, {"lr": 1e-3, "q_lr": 5e-3}, seed_index=2)
    assert (cfg.policy_lr, cfg.q_lr, cfg.v_lr, cfg.alpha_lr, cfg.seed, cfg.num_seeds) == (1e-3, 5e-3, 1e-3, 1e-3, 2, 1)


@pytest.mark.parametrize(
    "base, kwargs, message",
    [
        ({}, {"grid": {"foo": [1.0]}},
         r"unknown hyperparameter 'foo'; sweepable: policy_lr, q_lr, v_lr, alpha_lr, lr, gamma"),
        ({}, {"grid": {"hidden_sizes": [(8, 8)]}}, r"cannot sweep hidden_sizes: it is static"),
        ({}, {"grid": {"num_envs": [1, 2]}}, r"cannot sweep num_envs: it is static"),
        ({}, {"members": [{"algo": "v1"}]}, r"cannot sweep algo: it is static"),
        ({}, {"members": [{"env": "ant"}]}, r"cannot sweep env: it is static"),
        ({}, {"grid": {"lr": [1e-3, 0.0]}}, r"member 1: lr must be > 0, got 0"),
        ({}, {"grid": {"q_lr": [-1e-3]}}, r"member 0 \(q_lr=-0.001\): q_lr must be > 0, got -0.001"),
        ({}, {"grid": {"gamma": [0.99, 1.5]}}, r"member 1 \(gamma=1.5\): gamma must be in \[0, 1\], got 1.5"),
        ({}, {"grid": {"tau": [0.0]}}, r"tau must be in \(0, 1\]"),
        ({}, {"grid": {"alpha": [-0.1]}}, r"alpha must be > 0"),
        ({}, {"grid": {"reward_scale": [float("nan")]}}, r"reward_scale must be finite"),
        ({}, {"grid": {"tau": [True]}}, r"tau values must be numbers, got True"),
        ({}, {"grid": {"tau": "0.01"}}, r"grid values of tau must be a non-empty list"),
        ({}, {"grid": {"tau": []}}, r"grid values of tau must be a non-empty list"),
        ({}, {"grid": {}}, r"grid must be a non-empty mapping"),
        ({}, {"members": []}, r"members must be a non-empty list"),
        ({}, {"members": [0.1]}, r"member 0 must be a mapping"),
        ({}, {"grid": {"lr": [1e-3]}, "members": [{}]}, r"either a grid or a list of members"),
        ({}, {"grid": {"v_lr": [1e-3]}}, r"cannot sweep v_lr: v_lr only trains the V network of algo v1"),
        ({"algo": "v1"}, {"grid": {"target_entropy": [-1.0]}}, r"cannot sweep target_entropy: .*only affects algo v2"),
        ({"learn_alpha": False}, {"grid": {"alpha_lr": [1e-3]}}, r"alpha_lr has no effect with learn_alpha off"),
    ],
)
def test_invalid_sweeps_fail_with_one_line_messages(base, kwargs, message):
    with pytest.raises(ConfigError, match=message) as info:
        sweep.sweep(TrainConfig(**{**TINY, **base}), **kwargs)
    assert "\n" not in str(info.value)


def test_sweep_command(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["--algo", "v2", "--hidden-sizes", "16", "16", "--total-steps", "400", "--log-every", "100",
            "--eval-every", "200", "--eval-episodes", "2", "--learning-starts", "100", "--batch-size", "32",
            "--episode-length", "50", "--num-seeds", "2", "--out", str(out)]
    assert sweep.main(argv + ["--grid", "lr=1e-3,3e-4", "tau=0.005,0.01"]) == 0
    printed = capsys.readouterr().out
    assert "| rank | member | lr | tau | eval return |" in printed
    members = json.loads((out / "members.json").read_text())
    assert members["3"] == {"lr": 3e-4, "tau": 0.01}
    for name in ("config.json", "metrics.jsonl", "summary.md", "summary.csv", "ranking.png"):
        assert (out / name).is_file()
    # Resuming the finished run trains nothing more and rewrites the same ranking.
    summary = (out / "summary.csv").read_text()
    assert sweep.main(argv + ["--grid", "lr=1e-3,3e-4", "tau=0.005,0.01", "--resume"]) == 0
    assert (out / "summary.csv").read_text() == summary
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 4 * 8
    capsys.readouterr()
    # With no checkpoint left, a resume says that it starts again; the run is the same.
    shutil.rmtree(out / "checkpoints")
    assert sweep.main(argv + ["--grid", "lr=1e-3,3e-4", "tau=0.005,0.01", "--resume"]) == 0
    assert f"warning: {out} holds no checkpoint; the sweep starts again from env step 0\n" in capsys.readouterr().err
    assert (out / "summary.csv").read_text() == summary
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 4 * 8
    # A different sweep cannot resume this directory.
    assert sweep.main(argv + ["--grid", "lr=1e-3,1e-4", "--resume"]) == 2
    assert ("give the flags of the sweep it continues; these differ: population (saved 8, given 4); the members"
            in capsys.readouterr().err)
    assert sweep.main(argv + ["--grid", "lr=1e-3,3e-4", "tau=0.005,0.01", "--resume", "--gamma", "0.9"]) == 2
    assert "these differ: gamma (saved 0.99, given 0.9)" in capsys.readouterr().err
    # While another process holds the directory, a resume stops at once and changes nothing.
    from jaxsac.runlog import RunLock

    before = _snapshot(out)
    with RunLock(str(out)):  # flock: a second open file in this process conflicts as well
        assert sweep.main(argv + ["--grid", "lr=1e-3,3e-4", "tau=0.005,0.01", "--resume"]) == 2
    assert "is training in" in capsys.readouterr().err
    assert _snapshot(out) == before
    assert sweep.main(argv[:-1] + [str(tmp_path / "nowhere"), "--grid", "lr=1e-3", "--resume"]) == 2
    assert "cannot resume: " in capsys.readouterr().err and not (tmp_path / "nowhere").exists()
    # Nor can a fresh sweep write into it (its old checkpoints would be mixed in); nothing changes.
    assert sweep.main(argv + ["--grid", "lr=1e-3,1e-4"]) == 2
    assert "already exists and is not empty" in capsys.readouterr().err
    assert (out / "summary.csv").read_text() == summary
    # An unknown env is a one-line error too.
    assert sweep.main(argv[:-1] + [str(tmp_path / "other"), "--env", "nope", "--grid", "lr=1e-3"]) == 2
    err = capsys.readouterr().err
    assert "unknown env 'nope'" in err and err.count("\n") == 1, err
    assert err.startswith("jaxsac: error: "), err  # the same prefix as every other command

    members_file = tmp_path / "members.json"
    members_file.write_text(json.dumps([{"gamma": 0.9}, {"gamma": 0.95, "alpha": 0.5}]))
    for args, message in [
        (["--grid", "hidden_sizes=8"], "cannot sweep hidden_sizes: it is static"),
        (["--grid", "lr"], "grid entries are NAME=V1,V2,..., got 'lr'"),
        (["--grid", "lr=fast"], "grid values of lr must be numbers"),
        (["--grid", "lr=1e-3", "--members", str(members_file)], "either --grid or --members"),
        (["--members", "nope.json"], "--members is neither a JSON list nor an existing file"),
        (["--members", "[{\"gamma\": 2}]"], "member 0 (gamma=2): gamma must be in [0, 1], got 2.0"),
        (["--total-steps", "0", "--grid", "lr=1e-3"], "total_steps must be > 0"),
        (["--grid", "lr=1e-3", "--devices", "0"], "--devices: num_devices must be in [1, "),
        (["--grid", "lr=1e-3", "--buffer-size", "2000000000", "--total-steps", "2000000000"],
         "the population's state (2 agents over 1 device) needs 144.0 GB per device, more than the"),
        (["--grid", "reward_scale=1e39"], "reward_scale must be finite and within float32 range"),
    ]:
        assert sweep.main(argv + args) == 2, args
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
    assert sweep.expand_members(TrainConfig(**TINY), members=sweep.parse_members(str(members_file)))[1] == {
        "gamma": 0.95, "alpha": 0.5}


def test_a_sweep_whose_evaluation_does_not_fit_is_refused_before_it_writes(tmp_path, monkeypatch, capsys):
    from jaxsac import memory

    # 4 agents' state is about 0.3 MB, so it passes the state's check; their 20,000 evaluation
    # episodes each are the compiled evaluation's several MB.
    monkeypatch.setattr(memory, "available", lambda held=0, devices=None: (2_000_000, "test memory"))
    out = tmp_path / "run"
    argv = ["--algo", "v2", "--hidden-sizes", "16", "16", "--total-steps", "200", "--log-every", "100",
            "--eval-episodes", "20000", "--learning-starts", "100", "--batch-size", "32", "--episode-length", "50",
            "--num-seeds", "2", "--grid", "lr=1e-3,3e-4", "--out", str(out)]
    assert sweep.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(
        "jaxsac: error: evaluating 20,000 episodes at once x 4 agents over 1 device needs "), err
    assert re.search(r"needs [\d.]+ MB per device with the population's state, more than the 2\.0 MB of test "
                     r"memory; lower --eval-episodes$", err.strip()), err
    assert [p.name for p in out.iterdir()] == [".lock"]  # no config, members or metrics


def _snapshot(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _damage_arrays(step_dir):
    blobs = [p for p in (step_dir / "state").rglob("*") if p.is_file() and p.parent.name == "d"]
    assert blobs, sorted(str(p) for p in step_dir.rglob("*"))
    for blob in blobs:
        blob.write_bytes(b"\0" * 7)


@pytest.fixture(scope="module")
def whole_sweep(tmp_path_factory):
    """A 400-step sweep checkpointed every 100 steps, keeping 2: (its result, its directory)."""
    run = tmp_path_factory.mktemp("whole") / "run"
    base = TrainConfig(num_seeds=2, seed=3, **TINY)
    return sweep.sweep(base, grid={"lr": LRS}, out=str(run), checkpoint_every=100, keep_checkpoints=2), run


def test_a_finished_sweep_extended_with_more_steps_equals_the_longer_sweep(tmp_path, whole_sweep, caplog):
    full, _ = whole_sweep
    base, grid, run = TrainConfig(num_seeds=2, seed=3, **TINY), {"lr": LRS}, tmp_path / "run"
    # The 200-step sweep's buffers hold 200 slots; extending it to 400 steps grows them to 400.
    short = sweep.sweep(base.replace(total_steps=200), grid=grid, out=str(run), checkpoint_every=100)
    assert short.state.buffer.capacity == 200 and not (run / "checkpoints" / "step_400").exists()
    with pytest.raises(ConfigError, match=r"--total-steps can only grow on resume \(saved 200, given 100\)$"):
        sweep.sweep(base.replace(total_steps=100), grid=grid, out=str(run), checkpoint_every=100, resume=True)
    extended = sweep.sweep(base, grid=grid, out=str(run), checkpoint_every=100, resume=True)
    assert extended.state.buffer.capacity == 400
    assert extended.state.buffer.data.obs.sharding == full.state.buffer.data.obs.sharding
    jax.tree.map(np.testing.assert_array_equal, _params(extended.state.agent), _params(full.state.agent))
    np.testing.assert_array_equal(extended.final_eval, full.final_eval)
    assert json.loads((run / "config.json").read_text())["config"]["total_steps"] == 400
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 4 * 8
    assert [r["member"] for r in extended.summary] == [r["member"] for r in full.summary]
    _assert_nothing_left_to_compile(extended, caplog)  # the resumed state, grown to 400 slots


def test_sweep_resume_passes_over_a_damaged_newest_checkpoint_and_keeps_it(tmp_path, capsys, whole_sweep):
    base = TrainConfig(num_seeds=2, seed=3, **TINY)
    full, grid = whole_sweep[0], {"lr": LRS}
    run = tmp_path / "run"
    shutil.copytree(whole_sweep[1], run)
    ckpts = run / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["step_300", "step_400"]
    _damage_arrays(ckpts / "step_400")
    damaged = _snapshot(ckpts / "step_400")
    capsys.readouterr()

    resumed = sweep.sweep(base, grid=grid, out=str(run), checkpoint_every=100, keep_checkpoints=2, resume=True)
    err = capsys.readouterr().err
    assert re.search(r"^jaxsac: warning: checkpoint \S*step_400 cannot be (read|restored) \(.*\); it is kept as "
                     r"\S*damaged-step_400 and the sweep resumes from env step 300\n$", err), err
    # The last chunk ran again from step 300: the same agents as the uninterrupted sweep.
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6),
                 _params(resumed.state.agent), _params(full.state.agent))
    assert _snapshot(ckpts / "damaged-step_400") == damaged
    assert sorted(p.name for p in ckpts.iterdir()) == ["damaged-step_400", "step_300", "step_400"]
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 4 * 8

    # Every checkpoint damaged: a one-line error, and nothing in the run directory changes.
    _damage_arrays(ckpts / "step_300")
    _damage_arrays(ckpts / "step_400")
    before = _snapshot(run)
    with pytest.raises(ConfigError, match=r"^cannot resume: checkpoint \S*step_400 cannot be .* "
                                          r"\(and the 1 older one\)$") as info:
        sweep.sweep(base, grid=grid, out=str(run), checkpoint_every=100, keep_checkpoints=2, resume=True)
    assert "\n" not in str(info.value)
    assert _snapshot(run) == before


def test_ctrl_c_ends_a_sweep_after_its_chunk_with_a_checkpoint_and_resume_finishes_it(tmp_path, capsys, monkeypatch):
    import signal

    flags = ["--algo", "v2", "--hidden-sizes", "16", "16", "--total-steps", "400", "--log-every", "100",
             "--eval-every", "200", "--eval-episodes", "2", "--learning-starts", "100", "--batch-size", "32",
             "--episode-length", "50", "--num-seeds", "2", "--seed", "3", "--grid", "lr=" + ",".join(map(str, LRS))]
    run, whole = tmp_path / "run", tmp_path / "whole"
    plain = sweep.sweep

    def interrupted_in_chunk_1(*args, callback, **kwargs):
        def report(chunk, row):
            callback(chunk, row)
            if chunk == 0:  # arrives while chunk 1 runs, as a Ctrl-C would
                signal.raise_signal(signal.SIGINT)
        return plain(*args, callback=report, **kwargs)

    monkeypatch.setattr(sweep, "sweep", interrupted_in_chunk_1)
    handler = signal.getsignal(signal.SIGINT)  # SIG_IGN where the suite runs as a background job
    assert sweep.main([*flags, "--out", str(run)]) == 0
    err = capsys.readouterr().err
    assert "interrupted: finishing the current chunk and saving a checkpoint" in err
    assert "stopped at env step 200; checkpoint saved. Continue with the same flags and --resume" in err
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step_200"]
    assert not (run / "summary.md").exists()
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 2 * 8
    assert signal.getsignal(signal.SIGINT) is handler

    monkeypatch.undo()
    assert sweep.main([*flags, "--out", str(run), "--resume"]) == 0
    assert sweep.main([*flags, "--out", str(whole)]) == 0

    def final(path):
        rows = [json.loads(line) for line in (path / "metrics.jsonl").read_text().splitlines()]
        return {(r["member"], r["seed"]): r["eval_return_mean"] for r in rows if r["chunk"] == 3}

    assert len(final(run)) == 8 and final(run) == final(whole)
    assert (run / "summary.csv").read_text() == (whole / "summary.csv").read_text()
