"""Variants of other packages (`jaxsac.agents.registry`): the example REDQ package of examples/redq
installed as its entry point says, trained, swept over its own setting, resumed and evaluated by
the `jaxsac` command with no environment variable; its presets and settings as flags; and
variants loaded from a module named on the command line, in the environment or by a run."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _runs import ROOT, SMALL, cli_env, fails, run_cli, snapshot
from jaxsac import TrainConfig, agents, presets
from jaxsac.agents import registry
from jaxsac.cli import main
from jaxsac.config import ConfigError
from jaxsac.run import driver

EXAMPLE = os.path.join(ROOT, "examples", "redq")


def install(site) -> str:
    """What `pip install examples/redq` leaves in site-packages: the module and the metadata
    (METADATA, and entry_points.txt from the package's pyproject.toml) that importlib.metadata reads."""
    with open(os.path.join(EXAMPLE, "pyproject.toml"), "rb") as f:
        project = tomllib.load(f)["project"]
    site.mkdir()
    shutil.copy(os.path.join(EXAMPLE, "jaxsac_redq.py"), site)
    info = site / f"{project['name'].replace('-', '_')}-{project['version']}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {project['name']}\nVersion: {project['version']}\n")
    (info / "entry_points.txt").write_text("".join(
        f"[{group}]\n" + "".join(f"{name} = {value}\n" for name, value in eps.items())
        for group, eps in project["entry-points"].items()))
    return str(site)


@pytest.fixture
def installed(tmp_path, monkeypatch):
    """The example installed for this process too; afterwards the process sees only v1 and v2 again."""
    site = install(tmp_path / "site")
    monkeypatch.syspath_prepend(site)
    monkeypatch.delenv(registry.ENV_VAR, raising=False)
    registry.entry_points.cache_clear()
    yield site
    registry._VARIANTS.pop("redq", None)
    sys.modules.pop("jaxsac_redq", None)
    registry.entry_points.cache_clear()


def _example():
    """The example's module, loaded by its entry point."""
    registry.variant("redq")
    return sys.modules["jaxsac_redq"]


@pytest.mark.slow  # REDQ's programs compile once here (20-40 s on a 2-core CPU); all else reads them back
def test_the_installed_example_trains_sweeps_resumes_and_evaluates_through_the_command(installed, tmp_path, capsys):
    env = cli_env()
    env["PYTHONPATH"] = os.pathsep.join([installed, env["PYTHONPATH"]])
    env.pop(registry.ENV_VAR, None)
    run = tmp_path / "sweep"
    # A fresh `jaxsac` finds it by its entry point. A sweep is a training run with members: REDQ's
    # own Pendulum preset, its subset size swept.
    swept = run_cli(["sweep", "--algo", "redq", *SMALL, "--total-steps", "200", "--grid", "subset_size=1,2",
                     "--out", run], env, tmp_path)
    assert swept.returncode == 0, swept.stderr
    record = json.loads((run / "config.json").read_text())
    cfg = record["config"]
    assert (cfg["algo"], cfg["num_critics"], cfg["subset_size"], cfg["reward_scale"], cfg["policy_lr"]) == (
        "redq", 10, 2, 1.0, 1e-3)  # pendulum-redq: v2's Pendulum settings, 10 critics (not v1's reward scale 10)
    assert record["members"] == [{"subset_size": 1}, {"subset_size": 2}]
    assert record["agent"] == {"algo": "redq", "module": "jaxsac_redq", "distribution": "jaxsac-redq",
                               "version": "0.1.0"}
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["env_steps"] == 200 and np.isfinite(rows[-1]["q_loss"]).all()
    assert rows[-1]["q_loss"][0] != rows[-1]["q_loss"][1]  # the traced subset size changes the targets
    # This process has not loaded it: the run's config.json does (its programs come from the cache).
    assert "redq" not in [v.name for v in registry.loaded()]
    before = snapshot(run)
    fails(capsys, ["train", "--resume", run, "--subset-size", "1"],
          r"--subset-size 1 conflicts with the saved config of .*sweep \(2\); a resumed run may only change")
    after = snapshot(run)
    del before["./.lock"], after["./.lock"]  # it holds the pid of its last holder
    assert after == before
    assert main(["train", "--resume", str(run), "--total-steps", "300"]) == 0
    assert json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])["env_steps"] == 300
    assert main(["eval", str(run), "--episodes", "2"]) == 0
    assert json.loads((run / "eval.json").read_text())["agents"] == ["member 0, seed 0", "member 1, seed 0"]


def test_a_variant_brings_its_presets_and_settings_as_flags(installed, capsys):
    from test_cli import _collapse, _parse_train

    redq = _example()
    cfg = _parse_train(["--algo", "redq"])[0]
    assert type(cfg) is redq.REDQConfig and cfg == redq.REDQConfig(**presets.resolve("pendulum-redq"))
    assert (cfg.num_critics, cfg.subset_size, cfg.reward_scale, cfg.hidden_sizes) == (10, 2, 1.0, (64, 64))
    assert TrainConfig.from_preset(algo="redq") == cfg and redq.REDQConfig.from_preset() == cfg
    assert TrainConfig.from_preset(algo="redq", env="hopper") == redq.REDQConfig(env="hopper")
    assert _parse_train(["--algo", "redq", "--subset-size", "3", "--num-critics", "5"])[0].subset_size == 3
    assert _parse_train(["--preset", "pendulum-redq"])[0] == cfg
    fails(capsys, ["train", "--algo", "redq", "--subset-size", "11"],
          r"--subset-size must be an integer in 1 \.\. --num-critics \(10\), got 11$")
    fails(capsys, ["train", "--algo", "v2", "--subset-size", "3"],
          r"--subset-size is a setting of algo redq, not of v2$")
    fails(capsys, ["train", "--preset", "pendulum-redq", "--algo", "v2"],
          r"preset pendulum-redq sets subset_size, which algo v2 does not take$")
    fails(capsys, ["sweep", "--algo", "redq", "--grid", "subset_size=1.5"], r"subset_size must be an integer, got 1.5")
    fails(capsys, ["sweep", "--algo", "v2", "--grid", "subset_size=1,2"],
          r"cannot sweep subset_size: it is a setting of algo redq; algo v2 can sweep")
    with pytest.raises(ConfigError, match=r"algo redq has its runs in jaxsac_redq.REDQConfig, not TrainConfig"):
        TrainConfig(algo="redq")
    assert main(["train", "--algo", "redq", "--help"]) == 0
    text = _collapse(capsys.readouterr().out)
    assert "--subset-size INT REDQ: critics in the random subset" in text
    assert "redq: REDQ (Chen et al. 2021)" in text and "pendulum-redq (the default of redq on Pendulum-v1)" in text
    assert main(["--help"]) == 0 and "agents (--algo): v1, v2, redq." in capsys.readouterr().out


def test_subset_min_takes_the_minimum_over_a_random_subset(installed):
    redq = _example()
    q = jnp.arange(10.0)[:, None] * jnp.ones((10, 3))  # critic i values i
    draw = jax.jit(jax.vmap(lambda k, m: redq.subset_min(q, k, {"subset_size": m}), in_axes=(0, None)))
    keys = jax.random.split(jax.random.key(0), 200)
    picked = np.asarray(draw(keys, 1.0))
    assert (picked == picked[:, :1]).all()  # one subset for the whole batch
    assert set(picked[:, 0]) == set(range(10))  # each critic drawn
    pairs = np.asarray(draw(keys, 2.0))[:, 0]
    assert pairs.max() == 8 and np.mean(pairs == 0) == pytest.approx(0.2, abs=0.07)  # P(critic 0 in a pair) = 2/10
    assert (np.asarray(draw(keys, 10.0)) == 0).all()  # M = N: SAC's min over all


def _record(tmp_path, algo: str, agent) -> str:
    run = tmp_path / "run"
    run.mkdir(parents=True)
    config = dataclasses.asdict(TrainConfig())
    config["algo"] = algo
    (run / "config.json").write_text(json.dumps({"format": 2, "config": config, "members": [{}], "replicas": 1,
                                                 "agent": agent}))
    return str(run)


TOY = '''"""Toy: SAC v2 with the mean over the critics for its policy."""
from jaxsac import agents, losses
from jaxsac.agents import sac_v2
agents.register("{name}", lambda *a: sac_v2.make(*a, reduce_policy=losses.mean_over_critics))
'''


def test_a_run_loads_its_variant_from_the_module_it_records_or_says_how(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv(registry.ENV_VAR, raising=False)
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "toy_recorded.py").write_text(TOY.format(name="toy-recorded"))
    try:
        run = _record(tmp_path, "toy-recorded", {"algo": "toy-recorded", "module": "toy_recorded"})
        from jaxsac.run import rundir
        assert driver.load_config(rundir.read_record(run)).algo == "toy-recorded"
        assert registry.origin("toy-recorded") == {"algo": "toy-recorded", "module": "toy_recorded",
                                                   "distribution": None, "version": None}
    finally:
        registry._VARIANTS.pop("toy-recorded", None)
    lost = _record(tmp_path / "a", "lost", {"algo": "lost", "module": "lost_pkg", "distribution": "lost-pkg"})
    for command in (["eval", lost], ["train", "--resume", lost], ["render", lost]):
        fails(capsys, command, r"^jaxsac: error: this run's algo lost comes from module lost_pkg \(distribution "
              r"lost-pkg\), which cannot be imported \(ModuleNotFoundError: No module named 'lost_pkg'\); install lost-pkg, or load "
              r"the module with --plugin lost_pkg or JAXSAC_PLUGINS=lost_pkg$")
    fails(capsys, ["eval", _record(tmp_path / "b", "v9", None)], r"config.json of this run is not valid: algo must be "
          r"one of v1, v2, got 'v9' \(another package's variant: install its package, or load its module with")


def test_modules_named_by_flag_or_environment_register_variants(tmp_path, monkeypatch, capsys):
    from test_cli import _parse_train

    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "toy_flag.py").write_text(TOY.format(name="toy-flag"))
    (tmp_path / "toy_env.py").write_text(TOY.format(name="toy-env"))
    try:
        assert _parse_train(["--plugin", "toy_flag", "--algo", "toy-flag"])[0].algo == "toy-flag"
        monkeypatch.setenv(registry.ENV_VAR, "toy_env, toy_flag")
        cfg = _parse_train(["--algo", "toy-env"])[0]
        assert cfg.algo == "toy-env" and agents.make(cfg, 3, 1).name == "toy-env"
        monkeypatch.setenv(registry.ENV_VAR, "nowhere_mod")
        fails(capsys, ["eval", tmp_path], r"cannot import nowhere_mod \(JAXSAC_PLUGINS\): ModuleNotFoundError")
    finally:
        for name in ("toy-flag", "toy-env"):
            registry._VARIANTS.pop(name, None)
    monkeypatch.delenv(registry.ENV_VAR)
    fails(capsys, ["plot", tmp_path, "--plugin", "nowhere_mod"], r"cannot import nowhere_mod \(--plugin\)")
    fails(capsys, ["train", "--algo", "redq"], r"--algo must be one of v1, v2, got 'redq' \(another package's variant: "
          r"install its package, or load its module with --plugin MODULE or JAXSAC_PLUGINS=MODULE\)$")


def test_register_refuses_a_name_or_preset_that_is_taken():
    with pytest.raises(ValueError, match=r"algo 'v2' is already registered by jaxsac.agents.sac_v2; register this one"):
        agents.register("v2", lambda *a: None)
    with pytest.raises(ValueError, match=r"preset 'pendulum-v1' of algo 'mine' is already defined"):
        agents.register("mine", lambda *a: None, presets={"pendulum-v1": {}})
    with pytest.raises(ValueError, match=r"default preset 'nope' of algo 'mine' is not a preset"):
        agents.register("mine", lambda *a: None, default_presets={"Pendulum-v1": "nope"})

    @dataclasses.dataclass(frozen=True)
    class MineConfig(TrainConfig):
        extra: int = 1

    with pytest.raises(ValueError, match=r"MineConfig.algo must default to 'mine'"):
        agents.register("mine", lambda *a: None, config=MineConfig)
    assert "mine" not in agents.names()
