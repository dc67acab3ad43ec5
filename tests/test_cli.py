"""The `jaxsac` command: end to end, presets and flags, help texts, and one-line errors for bad
input that leave everything on disk as it was."""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import io
import json
import math
import os
import re
import shutil
import sys
import zlib
from unittest import mock

import jax
import numpy as np
import pytest
from PIL import Image

from _runs import SMALL, TINY, cli_env, fails, flip_byte, run_cli, snapshot, step_dir, trained_copy
from jaxsac import cli, presets
from jaxsac.cli import main
from jaxsac.config import TrainConfig


def _decode_png(path) -> np.ndarray:
    with Image.open(path) as im:
        assert im.format == "PNG"
        return np.asarray(im.convert("RGB"), np.float32)


def _not_blank(pixels: np.ndarray) -> bool:
    # A figure with axes, curves and text has many distinct colors and a spread of values.
    return pixels.std() > 5.0 and len(np.unique(pixels.reshape(-1, 3), axis=0)) > 20


def _parse_train(argv) -> tuple[TrainConfig, cli.TrainArgs, str]:
    """(config, flags, stderr) that `jaxsac train ARGV` would run, without running it."""
    seen, err = {}, io.StringIO()

    def run(cfg, members, out, resume, args, notes=()):
        seen.update(cfg=cfg, args=args)
        print(*notes, sep="\n", file=sys.stderr)  # what the driver prints once the run is checked
        return 0

    with mock.patch.object(cli, "_run", run), contextlib.redirect_stderr(err):
        status = main(["train", *map(str, argv)])
    assert status == 0, err.getvalue()
    return seen["cfg"], seen["args"], err.getvalue()


@pytest.mark.slow
def test_train_eval_plot_render_end_to_end(tmp_path, capsys):
    # train as a user starts it (a process of its own); eval, plot and render of its directory
    # through the same command, in this process.
    env = cli_env()
    run = tmp_path / "run"
    train = run_cli(["train", *TINY, "--total-steps", "600", "--num-seeds", "2", "--checkpoint-every", "300",
                     "--out", run], env, tmp_path)
    assert train.returncode == 0, train.stderr
    assert "Traceback" not in train.stderr and "done: 600 env steps" in train.stdout

    record = json.loads((run / "config.json").read_text())
    assert (record["format"], record["members"], record["replicas"]) == (2, [{}], 1)
    cfg = record["config"]
    assert TrainConfig(**{**cfg, "hidden_sizes": tuple(cfg["hidden_sizes"])}) == TrainConfig(
        **{**cfg, "hidden_sizes": (16, 16)})
    assert cfg["total_steps"] == 600 and cfg["num_seeds"] == 2 and cfg["reward_scale"] == 10.0
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in rows] == [100, 200, 300, 400, 500, 600]
    for r in rows:
        assert r["grad_steps"] == r["env_steps"] - 99
        assert r["wall_time"] > 0 and r["steps_per_second"] > 0
        for name in ("q_loss", "v_loss", "policy_loss", "alpha", "entropy", "episode_return"):
            assert len(r[name]) == 2 and all(v is None or math.isfinite(v) for v in r[name]), name
    evals = [r for r in rows if "eval_return_mean" in r]
    assert [r["env_steps"] for r in evals] == [300, 600]
    assert all(len(r["eval_return_mean"]) == len(r["eval_return_std"]) == 2 for r in evals)
    assert list((run / "tb").glob("events.out.tfevents.*"))
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step_300", "step_600"]
    assert _not_blank(_decode_png(run / "curves.png"))

    def command(*argv):
        capsys.readouterr()
        status = main([str(a) for a in argv])
        out = capsys.readouterr()
        assert status == 0 and "Traceback" not in out.err, out.err
        return out

    evaluated = command("eval", run, "--episodes", "2")
    report = json.loads((run / "eval.json").read_text())
    assert report["env_steps"] == 600 and report["episodes_per_agent"] == 2
    assert report["agents"] == ["seed 0", "seed 1"]
    # Evaluation is deterministic: the same episodes as the run's own final evaluation.
    np.testing.assert_allclose(report["eval_return_mean"], evals[-1]["eval_return_mean"], rtol=1e-6)
    assert "eval at env step 600 over 2 episodes per agent" in evaluated.out

    command("plot", run, run, "--labels", "first", "second", "--out", tmp_path / "cmp.png")
    assert _not_blank(_decode_png(tmp_path / "cmp.png"))

    render = command("render", run, "--seed", "1", "--out", tmp_path / "episode.gif")
    assert f"episode of seed {cfg['seed'] + 1} at env step 600" in render.out
    with Image.open(tmp_path / "episode.gif") as gif:
        assert gif.format == "GIF" and gif.n_frames == 51  # the reset state and 50 steps
        gif.seek(25)
        assert _not_blank(np.asarray(gif.convert("RGB"), np.float32)) or np.asarray(gif.convert("L")).std() > 5
    ret = float(re.search(r"return (-?[\d.]+)\)", render.out).group(1))
    assert ret == pytest.approx(report["eval_returns"][1][0], abs=0.06)  # eval episode 0 of seed 1


@pytest.mark.slow
def test_brax_render_writes_an_html_viewer(tmp_path):
    from jaxsac.render import render_state
    from jaxsac.run import driver, population

    cfg = TrainConfig(env="inverted_pendulum", backend="generalized", episode_length=10, hidden_sizes=(8, 8),
                      total_steps=100, log_every=100, batch_size=8, eval_episodes=1)
    program, _, hparams, seeds = driver.build(cfg)
    # An untrained policy is enough to test the writer.
    state = program.init(*population.population_inputs(program, hparams, seeds))
    path, ret = render_state(program.loop, state, str(tmp_path / "viewer.html"))
    text = (tmp_path / "viewer.html").read_text()
    assert text.startswith("<!DOCTYPE html>") and "Brax visualizer" in text and np.isfinite(ret)
    payload = re.search(r'system = "([A-Za-z0-9+/=]+)"', text).group(1)
    system = json.loads(zlib.decompress(base64.b64decode(payload)))
    frames = len(system["states"]["x"])
    assert 2 <= frames <= 11  # the reset state and up to 10 steps (fewer if the pole fell)
    with pytest.raises(ValueError, match="use an --out ending in .html"):
        render_state(program.loop, state, str(tmp_path / "viewer.gif"))


def test_default_train_is_the_pendulum_v1_preset():
    cfg, args, _ = _parse_train([])
    assert cfg == TrainConfig(**presets.resolve("pendulum-v1"))
    assert (cfg.env, cfg.algo, cfg.total_steps, cfg.hidden_sizes, cfg.reward_scale) == (
        "Pendulum-v1", "v1", 20_000, (64, 64), 10.0)
    assert args.out is None and args.resume is None and not args.grid and args.members is None
    # --algo v2 on Pendulum picks that variant's tuned settings.
    assert _parse_train(["--algo", "v2"])[0] == TrainConfig(**presets.resolve("pendulum-v2"))
    # Other envs start from the library defaults.
    assert _parse_train(["--env", "hopper"])[0] == TrainConfig(env="hopper")


def test_presets_resolve_per_env_and_flags_override_them():
    brax = _parse_train(["--preset", "brax-halfcheetah", "--batch-size", "64", "--num-envs=16"])[0]
    assert (brax.env, brax.backend, brax.algo, brax.updates_per_iteration, brax.normalize_obs) == (
        "halfcheetah", "generalized", "v2", 32, True)
    assert (brax.batch_size, brax.num_envs, brax.buffer_size, brax.learning_starts) == (64, 16, 1_048_576, 8192)
    assert brax.policy_lr == brax.q_lr == 6e-4
    # Brax's SAC's temperature and std, and the flags still override them.
    assert (brax.alpha_lr, brax.target_entropy, brax.target_entropy_per_action, brax.log_std_param) == (
        3e-4, None, -0.5, "softplus")
    assert brax.target_entropy_for(6) == -3.0 and math.isclose(math.exp(brax.log_std_min), 1e-3)
    paper = _parse_train(["--preset", "brax-halfcheetah", "--target-entropy-per-action", "-1", "--log-std-param",
                          "clip", "--alpha-lr", "6e-4"])[0]
    assert (paper.target_entropy_for(6), paper.log_std_param, paper.alpha_lr) == (-6.0, "clip", 6e-4)

    v1 = _parse_train(["--preset", "v1-paper"])[0]
    assert (v1.env, v1.algo, v1.reward_scale, v1.alpha, v1.hidden_sizes, v1.batch_size) == (
        "halfcheetah", "v1", 5.0, 1.0, (256, 256), 256)
    assert (v1.buffer_size, v1.tau, v1.gamma, v1.updates_per_iteration, v1.q_lr) == (10**6, 0.005, 0.99, 1, 3e-4)
    assert _parse_train(["--preset", "v1-paper", "--env", "humanoid"])[0].reward_scale == 20.0
    v2 = _parse_train(["--env=humanoid", "--preset=v2-paper"])[0]
    assert (v2.env, v2.algo, v2.reward_scale, v2.learn_alpha, v2.target_entropy) == ("humanoid", "v2", 1.0, True, None)
    assert _parse_train(["--preset", "pendulum-v2", "--hidden-sizes", "32", "32", "32"])[0].hidden_sizes == (32, 32, 32)


def test_lr_sets_every_rate_unless_one_is_given():
    cfg = _parse_train(["--lr", "0.01", "--q-lr", "0.5"])[0]
    assert (cfg.policy_lr, cfg.q_lr, cfg.v_lr, cfg.alpha_lr) == (0.01, 0.5, 0.01, 0.01)
    cfg = _parse_train(["--preset", "v2-paper", "--lr=0.002"])[0]
    assert {cfg.policy_lr, cfg.q_lr, cfg.v_lr, cfg.alpha_lr} == {0.002}


def _record(cfg: TrainConfig) -> dict:
    return {"format": 2, "config": dataclasses.asdict(cfg), "members": [{}], "replicas": 1}


def test_config_file_reruns_a_saved_config(tmp_path, capsys):
    cfg = TrainConfig(env="hopper", algo="v2", hidden_sizes=(32, 32), total_steps=1234)
    path = tmp_path / "run" / "config.json"
    path.parent.mkdir()
    path.write_text(json.dumps(_record(cfg)))
    assert _parse_train(["--config", path])[0] == cfg
    assert _parse_train(["--config", path, "--seed", "7"])[0] == cfg.replace(seed=7)
    # A config without a field added since keeps that field's default (-|A|, what it ran with).
    older = _record(cfg)
    del older["config"]["target_entropy_per_action"]
    path.write_text(json.dumps(older))
    assert _parse_train(["--config", path])[0].target_entropy_for(3) == -3.0
    # A run directory of the first format (the bare config) is named as such.
    path.write_text(json.dumps(dataclasses.asdict(cfg)))
    fails(capsys, ["train", "--config", path], r"written by an older jaxsac \(run directory format 1\); this version "
          r"reads format 2")
    fails(capsys, ["train", "--config", tmp_path / "x.json"], r"--config takes a run directory's config.json, got")
    # A field this version does not know, or a value it refuses: one line naming it.
    for change, message in [({"warp_speed": 9}, r"has an unknown field 'warp_speed'$"),
                            ({"gamma": 1.5}, r"is not valid: gamma must be in \[0, 1\], got 1\.5$")]:
        bad = _record(cfg)
        bad["config"].update(change)
        path.write_text(json.dumps(bad))
        fails(capsys, ["train", "--config", path], "^jaxsac: error: the config.json of this run " + message)
    assert sorted(os.listdir(tmp_path)) == ["run"] and os.listdir(tmp_path / "run") == ["config.json"]


def _collapse(text: str) -> str:
    return " ".join(re.sub(r"[│╭╮╰╯─]", " ", text).split())


def test_help_lists_every_flag_with_a_help_text(capsys):
    assert main(["train", "--help"]) == 0
    help_text = _collapse(capsys.readouterr().out)
    for f in dataclasses.fields(cli.TrainArgs):
        flag = "--" + f.name.replace("_", "-")
        match = re.search(re.escape(flag) + r"(?:, --no-\S+)? (?:\S*[A-Z]\S*|\{\S*\}\|\S+)? ?(.*?)\((?:default:|repeatable)",
                          help_text)
        assert match and len(match.group(1).split()) >= 2, f"{flag} has no help text"
    for name in presets.names():
        assert name in help_text
    for command, flags in (("eval", ("--episodes", "--step", "--out")), ("plot", ("--labels", "--title", "--out")),
                           ("render", ("--member", "--seed", "--step", "--out"))):
        assert main([command, "--help"]) == 0
        text = _collapse(capsys.readouterr().out)
        assert all(flag in text for flag in flags), text
    assert main(["--help"]) == 0
    usage = capsys.readouterr().out
    assert all(command in usage for command in ("train", "sweep", "eval", "plot", "render"))


# ---------------------------------------------------------------------------------------------
# bad input: one line, exit status 2, nothing written


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--env", "CartPole-v9"], r"unknown env 'CartPole-v9'; valid names: .*Pendulum-v1.*halfcheetah"),
        (["--env", "hopper", "--backend", "warp"], r"unknown backend 'warp'; valid backends: generalized, positional, spring, mjx"),
        (["--backend", "mjx"], r"--backend is for Brax envs; Pendulum-v1 has none"),
        (["--preset", "cheetah-fast"], r"unknown preset 'cheetah-fast'; choose one of pendulum-v1, pendulum-v2, v1-paper, v2-paper, brax-halfcheetah"),
        (["--algo", "v3"], r"--algo must be one of v1, v2, got 'v3'"),
        (["--log-std-param", "exp"], r"--log-std-param must be one of clip, softplus, got 'exp'"),
        (["--matmul-dtype", "float16"], r"--matmul-dtype must be one of float32, bfloat16, got 'float16'"),
        (["--total-steps", "0"], r"^jaxsac: error: --total-steps must be > 0, got 0"),
        (["--num-envs", "-4"], r"--num-envs must be > 0, got -4"),
        (["--batch-size", "0"], r"--batch-size must be > 0, got 0"),
        (["--num-seeds", "0"], r"--num-seeds must be > 0, got 0"),
        (["--buffer-size", "-1"], r"--buffer-size must be > 0, got -1"),
        (["--hidden-sizes", "64", "0"], r"--hidden-sizes must be non-empty positive widths, got \(64, 0\)"),
        (["--episode-length", "0"], r"--episode-length must be > 0"),
        (["--lr", "0"], r"error: --lr must be > 0, got 0.0"),
        (["--lr", "inf"], r"error: --lr must be finite and within float32 range .*got inf"),
        (["--q-lr", "-0.001"], r"--q-lr must be > 0, got -0.001"),
        (["--alpha-lr", "0"], r"--alpha-lr must be > 0, got 0.0"),
        (["--tau", "0"], r"--tau must be in \(0, 1\], got 0.0"),
        (["--gamma", "1.5"], r"--gamma must be in \[0, 1\], got 1.5"),
        (["--reward-scale", "-1"], r"--reward-scale must be > 0, got -1.0"),
        (["--checkpoint-every", "0"], r"--checkpoint-every must be > 0, got 0"),
        (["--replicas", "0"], r"--replicas must be >= 1, got 0"),
        (["--cpu-devices", "0"], r"--cpu-devices must be >= 1, got 0"),
        (["--batch-size", "512", "--buffer-size", "100"], r"--batch-size \(512\) is larger than --buffer-size \(100\)"),
        (["--buffer-size", str(10**12), "--total-steps", "2000000000", "--num-seeds", "64"],
         r"the replay buffer \(2,000,000,000 transitions x 64 agents\) needs 4\.6 TB, more than the .* of "
         r"(available host RAM|free .* memory); lower --buffer-size"),
        (["--preset", "v1-paper", "--config", "x.json"], r"--preset and --config cannot be combined"),
        (["--seed", str(2**32 - 1), "--num-seeds", "2"],
         r"--seed \+ --num-seeds - 1 must be <= 2\*\*32 - 1, got --seed 4294967295 with 2 seeds"),
        (["--episode-length", str(3 * 10**9)], r"--episode-length must be <= 2\*\*31 - 1"),
        (["--policy-lr", "inf"], r"--policy-lr must be finite and within float32 range"),
        (["--log-std-min", "nan"], r"--log-std-min must be finite"),
        (["--reward-scale", "1e39"], r"--reward-scale must be finite and within float32 range .*got 1e\+39"),
        (["--eval-episodes", str(10**11)],
         r"evaluating 100,000,000,000 episodes at once x 1 agent needs at least .* lower --eval-episodes"),
        (["--hidden-sizes", "100000", "100000"],
         r"the networks, optimizer and env state \(1 agent\) need .* lower --hidden-sizes"),
        (["--grid", "batch_size=32,64"], r"cannot sweep batch_size: it is static"),
        # what the flag parser itself rejects
        (["--lr", "fast"], r"Error parsing --lr: .*\['fast'\]"),
        (["--num-seeds", "2.5"], r"Error parsing --num-seeds: invalid literal for int\(\) with base 10: '2.5'"),
        (["--num-seeds"], r"Missing value for argument '--num-seeds'"),
        (["--no-such-flag", "1"], r"Unrecognized options: --no-such-flag, 1"),
    ],
)
def test_bad_train_flags_are_one_line_errors(tmp_path, monkeypatch, capsys, flags, message):
    monkeypatch.chdir(tmp_path)
    fails(capsys, ["train", *flags, "--out", str(tmp_path / "run")], message)
    assert list(tmp_path.iterdir()) == []  # no run directory, no runs/


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--env", "NoSuchEnv-v0", "--total-steps", "5000"], r"unknown env 'NoSuchEnv-v0'"),
        # A warning about the flags waits for the checks: bad input is its one error line alone.
        (["--env", "NoSuchEnv-v0", "--total-steps", "1000"], r"unknown env 'NoSuchEnv-v0'"),
        (["--algo", "v2", "--v-lr", "1e-3", "--tau", "2"], r"--tau must be in \(0, 1\], got 2.0"),
        (["--buffer-size", "2000000000", "--total-steps", "2000000000", "--num-seeds", "1000"],
         r"the replay buffer \(2,000,000,000 transitions x 1000 agents\) needs .* lower --buffer-size"),
        (["--num-envs", "-4"], r"--num-envs must be > 0, got -4"),
        (["--tau", "2"], r"--tau must be in \(0, 1\], got 2.0"),
        (["--config", "elsewhere/config.json"], r"elsewhere/config.json is not readable JSON"),
        (["--config", "elsewhere/notes.txt"], r"--config takes a run directory's config.json"),
        (["--resume", "elsewhere"], r"elsewhere/config.json is not readable JSON"),
        (["--resume", "nowhere"], r"run directory nowhere does not exist"),
    ],
)
def test_bad_input_leaves_the_file_system_as_it_was(tmp_path, monkeypatch, capsys, flags, message):
    # With the default run directory (runs/...) and with an --out whose parents do not exist.
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "config.json").write_text("{not json")
    (tmp_path / "elsewhere" / "notes.txt").write_text("notes")
    monkeypatch.chdir(tmp_path)
    before = snapshot(tmp_path)
    for out in ([], ["--out", str(tmp_path / "new" / "parents" / "run")]):
        if flags[0] == "--resume" and out:
            continue  # a resume continues in its own directory
        fails(capsys, ["train", *flags, *out], message)
        assert snapshot(tmp_path) == before


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    return trained_copy(tmp_path_factory)


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--batch-size", "64"], r"--batch-size 64 conflicts with the saved config of .*run \(32\); a resumed run may "
                                 r"only change --total-steps, --checkpoint-every, --keep-checkpoints, --checkpoint-buffer$"),
        (["--lr", "0.5"], r"--lr 0.5 conflicts with the saved config of .*run \(0.001\)"),
        (["--algo", "v2"], r"--algo v2 conflicts with the saved config"),
        (["--env", "hopper"], r"--env hopper conflicts with the saved config"),
        (["--total-steps", "200"], r"--total-steps can only grow on resume \(saved 300, given 200\)"),
        (["--preset", "pendulum-v1"], r"--resume continues with the run's own config.json; drop --preset"),
        (["--out", "elsewhere"], r"--resume continues in .*run; drop --out"),
        (["--grid", "lr=1e-3,1e-4"], r"--resume continues the run's own members; drop --grid"),
        (["--lr", "inf"], r"--lr must be finite"),
    ],
)
def test_resume_with_a_conflicting_config_changes_nothing(trained, capsys, flags, message):
    before = snapshot(trained)
    fails(capsys, ["train", "--resume", str(trained), *flags], message)
    assert snapshot(trained) == before


def test_on_the_cpu_the_memory_check_counts_the_host_ram_still_available(tmp_path):
    from jaxsac.run import memory

    meminfo = tmp_path / "meminfo"
    meminfo.write_text("MemTotal:       24000000 kB\nMemFree:          100000 kB\nMemAvailable:    3000000 kB\n")
    assert memory.host_available(str(meminfo)) == 3_000_000 * 1024
    # Without the kernel's figure, all physical RAM: the check then errs on the side of running.
    meminfo.write_text("MemTotal:       24000000 kB\n")
    physical = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    assert memory.host_available(str(meminfo)) == physical
    assert memory.host_available(str(tmp_path / "absent")) == physical
    # The CPU backend reports no memory statistics: bytes already held count as free for their owner.
    free, where = memory.available()
    assert where == "available host RAM" and 0 < free <= physical
    assert memory.available(held=5 * 10**9)[0] - free == pytest.approx(5 * 10**9, abs=10**8)


def test_on_accelerators_the_memory_check_counts_the_fullest_device():
    from jaxsac.run import memory

    class Device:
        device_kind = "Fake GPU"

        def __init__(self, id, limit, in_use):
            self.id, self.stats = id, {"bytes_limit": limit, "bytes_in_use": in_use}

        def memory_stats(self):
            return self.stats

    devices = [Device(0, 80 * 10**9, 10**9), Device(1, 80 * 10**9, 30 * 10**9), Device(2, 80 * 10**9, 0)]
    assert memory.available(devices=devices) == (50 * 10**9, "free Fake GPU memory on device 1")
    # What this process already holds there counts as free for it, on each device.
    assert memory.available(held=10**9, devices=devices)[0] == 51 * 10**9
    assert memory.available(devices=devices[:1]) == (79 * 10**9, "free Fake GPU memory")
    # Devices without statistics (the CPU's) share the host RAM available, a part each.
    for device in devices:
        device.stats = None
    free, where = memory.available(held=10**6, devices=devices)
    assert where == "available host RAM per device (3 devices share it)"
    assert free - 10**6 == pytest.approx(memory.host_available() / 3, rel=0.05)


def _between_bounds_and_needs(cfg: TrainConfig, episodes: int) -> tuple[int, dict]:
    """(The run's state and its evaluation episodes' env states: the lower bound that
    `check_memory` passes; name -> bytes each compiled program needs with the state, as
    `jaxsac train` counts them.)"""
    from jaxsac.run import checkpoint, driver, memory

    program, _, hparams, _ = driver.build(cfg)
    like = program.abstract_state(hparams[0])
    state = checkpoint.nbytes(like)
    lower = state + checkpoint.nbytes(jax.eval_shape(program.loop.env.reset, jax.random.key(0))) * episodes
    needs = {name: memory.beyond_arguments(compiled) + state for name, (compiled, _) in program.compile(like).items()}
    return lower, needs


@pytest.mark.slow
def test_a_run_whose_programs_do_not_fit_is_refused_before_anything_is_written(trained, tmp_path, monkeypatch, capsys):
    from jaxsac.run import checkpoint, driver, memory, rundir

    def limit_to(nbytes):
        monkeypatch.setattr(memory, "available", lambda held=0, devices=None: (int(nbytes), "test memory"))

    # A new run: 20,000 evaluation episodes need several times their env states.
    flags = [*SMALL, "--total-steps", "300", "--eval-episodes", "20000"]
    lower, needs = _between_bounds_and_needs(_parse_train(flags)[0], 20_000)
    assert needs["eval"] == max(needs.values()) and needs["eval"] > lower + 1_000_000
    limit_to((lower + needs["eval"]) / 2)
    # The programs compile before XLA can count what they need: the compile's lines come first.
    # Neither the default run directory nor an --out and its parents are created.
    monkeypatch.chdir(tmp_path)
    for out in (["--out", tmp_path / "new" / "run"], []):
        fails(capsys, ["train", *flags, *out],
              r"evaluating 20,000 episodes at once x 1 agent needs .* MB with the run's state, more than the .* MB of "
              r"test memory; lower --eval-episodes", progress=True)
        assert not (tmp_path / "new").exists() and not (tmp_path / "runs").exists()

    # A resumed run: the training chunk needs more than the state, and the run stays as it was.
    run = shutil.copytree(trained, tmp_path / "run")
    before = snapshot(run)
    cfg = driver.load_config(rundir.read_record(str(run)))
    lower, needs = _between_bounds_and_needs(cfg.replace(total_steps=600), 2)
    assert needs["chunk"] == max(needs.values()) and needs["chunk"] > lower
    limit_to((lower + needs["chunk"]) / 2)
    fails(capsys, ["train", "--resume", run, "--total-steps", "600"],
          r"a chunk of 1 agent needs .* KB with the run's state, more than the .* KB of test memory; "
          r"lower --num-envs, --batch-size, --buffer-size or --num-seeds", progress=True)
    assert snapshot(run) == before

    # The eval command: its evaluation beside the restored parameters.
    program = driver.build(cfg)[0]
    limit_to(2 * checkpoint.nbytes(jax.eval_shape(program.loop.env.reset, jax.random.key(0))) * 20_000)
    fails(capsys, ["eval", run, "--episodes", "20000"],
          r"evaluating 20,000 episodes at once x 1 agent needs .* MB beside the run's parameters, more than the "
          r".* MB of test memory; lower --episodes")
    assert snapshot(run) == before


def _damage(step, how: str) -> None:
    if how == "arrays":
        for blob in (step / "state").rglob("d/*"):
            if blob.is_file():
                blob.write_bytes(b"\0" * 7)
    else:
        (step / "layout" / "metadata").write_text("garbage")


def test_resume_from_a_missing_or_damaged_run_is_a_one_line_error(trained, tmp_path, capsys):
    fails(capsys, ["train", "--resume", tmp_path / "nowhere"], r"run directory .*nowhere does not exist")
    assert not (tmp_path / "nowhere").exists()

    (tmp_path / "empty").mkdir()
    fails(capsys, ["train", "--resume", tmp_path / "empty"], r"empty has no config.json; is it a jaxsac run directory\?")
    assert os.listdir(tmp_path / "empty") == []  # not even a lock file

    (tmp_path / "afile").write_text("")
    fails(capsys, ["train", "--resume", tmp_path / "afile"], r"afile is a file, not a run directory")

    no_ckpt = tmp_path / "no_ckpt"
    no_ckpt.mkdir()
    shutil.copy(trained / "config.json", no_ckpt / "config.json")
    fails(capsys, ["train", "--resume", no_ckpt], r"cannot resume: no checkpoints in .*no_ckpt/checkpoints")

    bad_json = shutil.copytree(trained, tmp_path / "bad_json")
    (bad_json / "config.json").write_text("{not json")
    before = snapshot(bad_json)
    fails(capsys, ["train", "--resume", bad_json], r"config.json is not readable JSON")
    assert snapshot(bad_json) == before

    old = shutil.copytree(trained, tmp_path / "old")
    (old / "config.json").write_text(json.dumps(json.loads((old / "config.json").read_text())["config"]))
    before = snapshot(old)
    fails(capsys, ["train", "--resume", old], r"old was written by an older jaxsac \(run directory format 1\)")
    fails(capsys, ["eval", old], r"old was written by an older jaxsac \(run directory format 1\)")
    assert snapshot(old) == before

    # Every checkpoint damaged: nothing to resume from, and nothing changes.
    for damage in ("arrays", "meta"):
        run = shutil.copytree(trained, tmp_path / f"bad_{damage}")
        for step in (200, 300):
            _damage(run / "checkpoints" / f"step_{step}", damage)
        before = snapshot(run)
        fails(capsys, ["train", "--resume", run],
              rf"cannot resume: checkpoint .*bad_{damage}/checkpoints/step_300: file \S+ does not match its checksum "
              r"\(and 1 older\)$")
        assert snapshot(run) == before
        fails(capsys, ["eval", run], rf"checkpoint .*bad_{damage}/checkpoints/step_300: file \S+ does not match its "
              r"checksum; older checkpoints: 200 \(choose one with --step\)$")
        assert snapshot(run) == before


@pytest.mark.parametrize("bad_row", ["garbage{{", "42", '{"wall_time": 1.0}'])
def test_resume_with_damaged_metrics_changes_nothing(trained, tmp_path, capsys, bad_row):
    run = shutil.copytree(trained, tmp_path / "run")
    lines = (run / "metrics.jsonl").read_text().splitlines()
    lines[0] = bad_row  # not the last line, which a killed run may leave torn
    (run / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    before = snapshot(run)
    fails(capsys, ["train", "--resume", run, "--total-steps", "400"],
          r"metrics.jsonl: line 1 is not (valid JSON|a metrics row)")
    assert snapshot(run) == before


def test_resume_passes_over_a_damaged_newest_checkpoint_and_keeps_it(trained, tmp_path, capsys):
    run = shutil.copytree(trained, tmp_path / "run")
    _damage(run / "checkpoints" / "step_300", "arrays")
    damaged = snapshot(run / "checkpoints" / "step_300")
    good = snapshot(run / "checkpoints" / "step_200")
    capsys.readouterr()
    assert main(["train", "--resume", str(run)]) == 0
    err = capsys.readouterr().err
    warnings = [line for line in err.splitlines() if "warning" in line]
    assert len(warnings) == 1 and re.fullmatch(
        r"jaxsac: warning: checkpoint .*checkpoints/step_300: file state/\S+ does not match its checksum; it is kept "
        r"as .*checkpoints/damaged-step_300 and the run resumes from env step 200", warnings[0]), err
    # The damaged files are kept as they were, the good one untouched, and step 300 saved anew.
    assert snapshot(run / "checkpoints" / "damaged-step_300") == damaged
    assert snapshot(run / "checkpoints" / "step_200") == good
    assert sorted(os.listdir(run / "checkpoints")) == ["damaged-step_300", "step_200", "step_300"]
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in rows] == [100, 200, 300]
    assert main(["eval", str(run), "--episodes", "1"]) == 0


def test_a_resume_says_where_it_continues(trained, tmp_path, capsys):
    run = shutil.copytree(trained, tmp_path / "run")
    capsys.readouterr()
    assert main(["train", "--resume", str(run), "--total-steps", "400"]) == 0
    err = capsys.readouterr().err
    assert f"jaxsac: resuming {run} at env step 300 of 400" in err, err
    # A finished run: nothing to do, and how to extend it.
    assert main(["train", "--resume", str(run)]) == 0
    assert f"{run} is already at env step 400 of 400; extend it with --resume {run} --total-steps N" in (
        capsys.readouterr().err)


def test_a_checkpoint_step_that_is_not_a_directory_is_read_as_damaged(trained, tmp_path, capsys):
    run = shutil.copytree(trained, tmp_path / "run")
    shutil.rmtree(step_dir(run, 300))
    (run / "checkpoints" / "step_300").write_text("not a checkpoint")
    # eval and render name it rather than quietly using step 200.
    fails(capsys, ["eval", run], r"checkpoint .*checkpoints/step_300 is not a directory; older checkpoints: 200")
    fails(capsys, ["render", run, "--out", tmp_path / "x.gif"], r"checkpoint .*checkpoints/step_300 is not a directory")
    assert main(["eval", str(run), "--step", "200", "--episodes", "1", "--out", str(tmp_path / "e.json")]) == 0
    # resume sets it aside like any damaged checkpoint, then saves step 300 anew.
    capsys.readouterr()
    assert main(["train", "--resume", str(run)]) == 0
    assert re.search(r"warning: checkpoint .*checkpoints/step_300 is not a directory; it is kept as "
                     r".*damaged-step_300 and the run resumes from env step 200", capsys.readouterr().err)
    assert (run / "checkpoints" / "damaged-step_300").read_text() == "not a checkpoint"
    assert (run / "checkpoints" / "step_300").is_dir()


def test_other_commands_report_bad_input_in_one_line(trained, tmp_path, capsys):
    fails(capsys, ["eval"], r"Missing from jaxsac eval: RUN_DIR")
    fails(capsys, ["eval", trained, "--episodes", "many"], r"Error parsing --episodes")
    fails(capsys, ["sweep", "--grid", "lr=1e-3", "--num-seeds", "x"], r"Error parsing --num-seeds")
    fails(capsys, ["sweep", "--num-seeds", "2"], r"jaxsac sweep needs --grid NAME=V1,V2,... or --members")
    fails(capsys, ["frobnicate"], r"unknown command 'frobnicate'; choose one of train, sweep, eval, plot, render")
    fails(capsys, ["eval", tmp_path / "nowhere"], r"run directory .*nowhere does not exist")
    fails(capsys, ["eval", trained, "--episodes", "0"], r"--episodes must be > 0")
    fails(capsys, ["eval", trained, "--episodes", 10**11], r"evaluating 100,000,000,000 episodes .* lower --episodes")
    fails(capsys, ["eval", trained, "--step", "250"], r"no checkpoint at env step 250 .*saved steps: 200, 300")
    fails(capsys, ["plot", tmp_path / "nowhere", "--out", tmp_path / "x.png"], r"run directory .*nowhere does not exist")
    fails(capsys, ["plot", trained, "--labels", "a", "b", "--out", tmp_path / "x.png"], r"got 2 labels for 1 runs")
    fails(capsys, ["render", trained, "--seed", "3"], r"--seed must be in 0 .. 0, got 3")
    fails(capsys, ["render", trained, "--member", "1"], r"--member must be in 0 .. 0, got 1")
    fails(capsys, ["render", trained, "--out", tmp_path / "x.html"], r"Pendulum renders to an animated GIF")
    assert not (tmp_path / "x.png").exists() and not (tmp_path / "x.html").exists()
    # Outputs never replace what a run keeps, nor a directory; nothing is written.
    before = snapshot(trained)
    fails(capsys, ["eval", trained, "--out", trained / "config.json"],
          r"--out .*config.json would overwrite the config.json of .*; choose another path")
    fails(capsys, ["plot", trained, "--out", trained / "checkpoints" / "x.png"], r"would overwrite the checkpoints of")
    fails(capsys, ["render", trained, "--out", trained / "metrics.jsonl"], r"would overwrite the metrics.jsonl of")
    fails(capsys, ["eval", trained, "--out", tmp_path], r"--out .* is a directory; give a file path")
    assert snapshot(trained) == before and os.listdir(tmp_path) == []
    # File-system errors are one line too.
    (tmp_path / "afile").write_text("")
    fails(capsys, ["train", *TINY, "--out", tmp_path / "afile" / "run" / "deeper"],
          r"--out .*afile/run/deeper is under .*afile, which is not a directory$")
    # A bad metrics row is named.
    bad = shutil.copytree(trained, tmp_path / "bad")
    (bad / "metrics.jsonl").write_text('{"env_steps": 1, "eval_return_mean": 3.0, "wall_time": 1}\n')
    fails(capsys, ["plot", bad, "--out", tmp_path / "s.png"], r"does not hold per-agent eval_return_mean and wall_time")


def test_a_run_that_takes_no_gradient_step_says_so():
    err = _parse_train([*SMALL, "--total-steps", "100"])[2]
    assert "warning: learning_starts (100) is not below the run's 100 env steps: it takes no gradient step" in err
    assert "learning_starts" not in _parse_train([*SMALL, "--total-steps", "101"])[2]


def test_a_flag_that_cannot_change_the_run_is_named():
    err = _parse_train(["--algo", "v2", "--no-learn-alpha", "--target-entropy", "-1", "--target-entropy-per-action",
                        "-2", "--v-lr", "1e-3", "--alpha-lr", "1e-3", "--alpha", "0.5"])[2]
    warnings = [line for line in err.splitlines() if "warning" in line]
    assert warnings == [
        "jaxsac: warning: --v-lr is ignored: algo v2 does not use it",
        "jaxsac: warning: --alpha-lr is ignored: algo v2 without a learned temperature does not use it",
        "jaxsac: warning: --target-entropy is ignored: algo v2 without a learned temperature does not use it",
        "jaxsac: warning: --target-entropy-per-action is ignored: algo v2 without a learned temperature does not use it",
    ], err
    # v2 learns its temperature by default, and still has no V network.
    err = _parse_train(["--algo", "v2", "--v-lr", "1e-3", "--alpha-lr", "1e-3", "--target-entropy", "-1"])[2]
    assert [line for line in err.splitlines() if "warning" in line] == [
        "jaxsac: warning: --v-lr is ignored: algo v2 does not use it"], err
    err = _parse_train(["--algo", "v1", "--alpha-lr", "1e-3", "--v-lr", "1e-3"])[2]
    assert [line for line in err.splitlines() if "warning" in line] == [
        "jaxsac: warning: --alpha-lr is ignored: algo v1 does not use it"], err


def test_plot_without_an_extension_writes_and_names_a_png(trained, tmp_path, capsys):
    assert main(["plot", str(trained), "--out", str(tmp_path / "curves")]) == 0
    assert capsys.readouterr().out.strip().endswith(f"written to {tmp_path / 'curves.png'}")
    assert (tmp_path / "curves.png").read_bytes().startswith(b"\x89PNG")


def test_a_compile_shows_a_transient_spinner_on_a_terminal_and_two_lines_elsewhere():
    import time

    from jaxsac.run.rundir import compiling

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    shown, hidden, log = Terminal(), Terminal(), io.StringIO()
    for stream, show in ((shown, True), (hidden, False), (log, True)):
        with compiling("compiling the programs", stream=stream, show=show):
            time.sleep(0.2)
    assert "compiling the programs" in shown.getvalue()
    assert shown.getvalue().endswith("\x1b[2K")  # the line is erased when the compile ends
    assert hidden.getvalue() == ""
    # Logs, nohup and CI see when the compile starts and how long it took.
    assert re.fullmatch(r"jaxsac: compiling the programs \.\.\.\njaxsac: compiled in 0\.\d s\n", log.getvalue())


@pytest.fixture
def jax_cache_config(monkeypatch):
    """`cli.compilation_cache` sets JAX's global config: it is put back afterwards."""
    names = ("jax_compilation_cache_dir", "jax_enable_compilation_cache", "jax_persistent_cache_min_compile_time_secs")
    saved = {name: getattr(jax.config, name) for name in names}
    for variable in (cli.CACHE_VARIABLE, "XDG_CACHE_HOME", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
        monkeypatch.delenv(variable, raising=False)
    yield
    for name, value in saved.items():
        jax.config.update(name, value)


def test_the_compilation_cache_is_on_in_the_users_cache_directory_unless_moved_or_off(tmp_path, monkeypatch, capsys,
                                                                                      jax_cache_config):
    # A directory JAX was given (JAX_COMPILATION_CACHE_DIR; here the tests' own) is kept.
    assert cli.compilation_cache() == jax.config.jax_compilation_cache_dir is not None
    jax.config.update("jax_compilation_cache_dir", None)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cli.compilation_cache() == jax.config.jax_compilation_cache_dir == str(tmp_path / "home/.cache/jaxsac/jax")
    assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.2
    assert not (tmp_path / "home").exists()  # made by the first program written to it
    jax.config.update("jax_compilation_cache_dir", None)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cli.compilation_cache() == str(tmp_path / "xdg/jaxsac/jax")
    # Moved: JAXSAC_COMPILATION_CACHE wins over JAX's own.
    monkeypatch.setenv(cli.CACHE_VARIABLE, str(tmp_path / "mine"))
    assert cli.compilation_cache() == jax.config.jax_compilation_cache_dir == str(tmp_path / "mine")
    # A directory that cannot be written leaves it off, in a line where the user chose it.
    (tmp_path / "afile").write_text("")
    jax.config.update("jax_compilation_cache_dir", None)
    monkeypatch.setenv(cli.CACHE_VARIABLE, str(tmp_path / "afile/cache"))
    capsys.readouterr()
    assert cli.compilation_cache() is None and jax.config.jax_compilation_cache_dir is None
    assert capsys.readouterr().err == (f"jaxsac: warning: {cli.CACHE_VARIABLE}={tmp_path / 'afile/cache'} is not a "
                                       "directory that can be written: the compilation cache is off\n")
    monkeypatch.delenv(cli.CACHE_VARIABLE)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "afile"))
    assert cli.compilation_cache() is None and capsys.readouterr().err == ""
    # Off.
    monkeypatch.setenv(cli.CACHE_VARIABLE, "off")
    assert cli.compilation_cache() is None and jax.config.jax_enable_compilation_cache is False
    assert os.listdir(tmp_path) == ["afile"]


@pytest.fixture
def own_compilation_cache(tmp_path, jax_cache_config):
    """This process compiling through a cache directory of its own, every program written to it
    (the session's cache again afterwards)."""
    from jax.experimental.compilation_cache import compilation_cache as cache
    cache.reset_cache()
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    yield tmp_path / "cache"
    cache.reset_cache()


def test_eval_reads_its_program_back_and_past_a_damaged_entry(trained, own_compilation_cache, tmp_path, capsys):
    cache = own_compilation_cache

    def evaluate() -> str:
        capsys.readouterr()
        assert main(["eval", str(trained), "--episodes", "3", "--out", str(tmp_path / "eval.json")]) == 0
        return capsys.readouterr().err

    def entries() -> dict:
        return {path.name: path.read_bytes() for path in cache.iterdir()}

    evaluate()
    written = entries()
    (program,) = cache.glob("jit_eval_agent-*")
    assert evaluate() == "" and entries() == written  # read back: nothing compiled anew
    flip_byte(program)
    broken = program.read_bytes()
    (line,) = evaluate().splitlines()
    assert re.fullmatch(rf"jaxsac: warning: compilation cache entry {re.escape(str(program))} is damaged \(.+\): "
                        r"compiled anew", line), line
    now = entries()
    assert set(now) == set(written) and now[program.name] != broken  # the new compile took its place
    assert evaluate() == "" and entries() == now
