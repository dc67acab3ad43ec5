"""MuJoCo Playground envs: every DM Control Suite env loads (the rest are refused with a reason),
the AutoResetEnv contract on a real Playground env (truncation, action clipping, the invalid
flag on NaN physics), the physics choice, LayerNorm critics, the playground-dmc preset, and a
tiny CLI run that checkpoints and resumes exactly.

MJX-JAX on a CPU compiles slowly, so the real env here is PendulumSwingup (a single hinge:
a tiny run of it compiles in about two thirds of CartpoleBalance's time) with 2-6 envs, a few
steps and tiny networks."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("mujoco_playground")

from _runs import TINY, assert_trees_bitwise_equal, cli_env, constant_action_rollout, restore_tree  # noqa: E402
from jaxsac import envs, presets  # noqa: E402
from jaxsac.cli import main  # noqa: E402
from jaxsac.config import TrainConfig  # noqa: E402
from jaxsac.envs import playground  # noqa: E402
from jaxsac.envs.base import AutoResetEnv  # noqa: E402
from jaxsac.networks import QEnsemble  # noqa: E402

ENV = "PendulumSwingup"


@pytest.fixture(scope="module")
def registry():
    return playground.registry()


# ------------------------------------------------------------------------------ names, loading


def test_the_name_lists_are_playground_0_2_0s(registry):
    assert playground.DMC_ENVS == tuple(registry.dm_control_suite.ALL_ENVS)
    assert sorted(playground.DMC_ENVS + playground.MENAGERIE_ENVS) == sorted(registry.ALL_ENVS)
    names = envs.names()
    assert set(playground.DMC_ENVS) <= set(names) and names == sorted(names)
    assert not set(playground.MENAGERIE_ENVS) & set(names)
    assert set(envs.refused()) == set(playground.MENAGERIE_ENVS)


@pytest.mark.slow
@pytest.mark.parametrize("name", playground.DMC_ENVS)
def test_every_dm_control_suite_env_loads(name):
    env = envs.make(name)
    assert env.impl == "jax"  # the default without a CUDA GPU
    assert env.episode_length == 1000  # 1000 control steps, action repeat 1
    assert env.observation_size > 0 and env.action_size > 0
    np.testing.assert_array_equal(env.action_low, -1.0)
    np.testing.assert_array_equal(env.action_high, 1.0)
    # [-1, 1] is the models' own range: every actuator is limited to it, which the physics clamps to.
    model = env.raw.env.mj_model
    assert model.actuator_ctrllimited.all() and (model.actuator_ctrlrange == [-1.0, 1.0]).all()
    state = jax.eval_shape(env.reset, jax.random.key(0))
    assert state.obs.shape == (env.observation_size,) and state.obs.dtype == jnp.float32


@pytest.mark.parametrize("name", playground.MENAGERIE_ENVS)
def test_menagerie_envs_are_refused_with_a_one_line_reason(name):
    with pytest.raises(ValueError, match=rf"MuJoCo Playground env '{name}' needs MuJoCo Menagerie's") as err:
        envs.make(name)
    assert "\n" not in str(err.value)
    assert envs.refused()[name] in str(err.value)


def test_backend_and_impl_are_refused_where_they_do_not_apply():
    with pytest.raises(ValueError, match=r"backend is for Brax envs; 'PendulumSwingup' is a MuJoCo Playground env"):
        envs.make(ENV, backend="mjx")
    for name in ("Pendulum-v1", "hopper"):
        with pytest.raises(ValueError, match=rf"impl is for MuJoCo Playground envs; '{name}' is not one"):
            envs.make(name, impl="jax")
    with pytest.raises(ValueError, match=r"unknown impl 'cuda'; valid impls: jax, warp"):
        envs.make(ENV, impl="cuda")


# -------------------------------------------------------------------------- the physics choice


def test_the_default_impl_is_warp_only_on_a_cuda_gpu_with_warp(monkeypatch):
    for gpu in (False, True):
        for warp in (False, True):
            monkeypatch.setattr(playground, "cuda_gpu", lambda gpu=gpu: gpu)
            monkeypatch.setattr(playground, "warp_installed", lambda warp=warp: warp)
            assert playground.default_impl() == ("warp" if gpu and warp else "jax")
            assert playground.resolve_impl(None) == playground.default_impl()
    monkeypatch.undo()
    assert playground.resolve_impl("jax") == "jax"


def test_warp_asked_for_without_warp_lang_is_one_clear_line(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(playground, "warp_installed", lambda: False)
    with pytest.raises(ValueError, match=r"impl 'warp' needs warp-lang, which is not installed") as err:
        envs.make(ENV, impl="warp")
    assert "\n" not in str(err.value)
    run = tmp_path / "run"
    assert main(["train", "--env", ENV, "--impl", "warp", "--out", str(run)]) == 2
    out = capsys.readouterr()
    assert out.out == "" and out.err.count("\n") == 1
    assert out.err.startswith("jaxsac: error: --impl 'warp' needs warp-lang") and not run.exists()


# A child process in which warp cannot be imported, as on a machine without warp-lang.
_NO_WARP = """
import importlib.abc, json, sys
class NoWarp(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name == "warp" or name.startswith("warp."):
            raise ModuleNotFoundError("No module named 'warp'")
sys.meta_path.insert(0, NoWarp())
from jaxsac import envs
from jaxsac.cli import main
env = envs.make("PendulumSwingup")
print("made", env.impl, env.observation_size, "torch" in sys.modules, flush=True)
sys.exit(main(["train", "--env", "PendulumSwingup", "--impl", "warp", "--out", sys.argv[1]]))
"""


@pytest.mark.slow
def test_without_warp_only_jaxsacs_own_lines_reach_the_user(tmp_path):
    # Playground and MJX print "Failed to import warp" on import when warp is missing.
    proc = subprocess.run([sys.executable, "-c", _NO_WARP, str(tmp_path / "run")], capture_output=True, text=True,
                          timeout=300, cwd=tmp_path, env=cli_env())
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == "made jax 3 False\n"  # and Playground's import left torch unimported
    assert proc.stderr.startswith("jaxsac: error: --impl 'warp' needs warp-lang") and proc.stderr.count("\n") == 1


def test_playgrounds_torch_wrapper_imports_torch_at_its_first_use():
    import types

    wrapper = types.SimpleNamespace()
    wrapper.torch = playground._DeferredTorch(wrapper)
    assert wrapper.torch.float32 is not None
    import torch

    assert wrapper.torch is torch


def test_a_one_device_runs_setup_traces_the_envs_physics_once(registry, monkeypatch):
    # Tracing MJX's reset takes seconds for a large model: the env's own trace for its shapes is
    # the one the state's shapes and the memory check reuse (a jit's trace is cached per sharding),
    # and the evaluation steps fresh resets with the chunk's trace of the step.
    from jaxsac.run import checkpoint, driver

    cls = type(registry.load(ENV))
    traced, stepped = [], []
    reset, step = cls.reset, cls.step
    monkeypatch.setattr(cls, "reset", lambda self, rng: traced.append(rng) or reset(self, rng))
    monkeypatch.setattr(cls, "step", lambda self, state, action: stepped.append(action) or step(self, state, action))
    cfg = TrainConfig(**{**presets.resolve("playground-dmc", ENV), "hidden_sizes": (8,), "buffer_size": 64,
                         "num_envs": 2, "batch_size": 8, "eval_episodes": 2, "total_steps": 64})
    env = envs.make(ENV, impl="jax", episode_length=cfg.episode_length)
    assert len(traced) == 1
    program, _, hparams, _ = driver.build(cfg, env=env)
    like = program.abstract_state(hparams[0])
    driver.check_memory(program, like, checkpoint.nbytes(like))
    assert len(traced) == 1
    for fn, args in program.compiled_functions(like, hparams[0]).values():
        fn.trace(*args)
    assert (len(traced), len(stepped)) == (1, 1)


def test_a_populations_evaluation_steps_with_the_chunks_trace_of_the_physics():
    # The agents' vmap has an axis name in the chunk (for the shared reset decision); the init and
    # the evaluation carry the same name, so that their traces of Playground's physics are shared.
    from jaxsac.run import driver

    cfg = TrainConfig(**{**presets.resolve("playground-dmc", ENV), "hidden_sizes": (8,), "buffer_size": 64,
                         "num_envs": 2, "batch_size": 8, "eval_episodes": 2, "total_steps": 64, "num_seeds": 2})
    env = envs.make(ENV, impl="jax", episode_length=cfg.episode_length)
    program, _, hparams, _ = driver.build(cfg, env=env)
    like = program.abstract_state(hparams[0])
    for fn, args in program.compiled_functions(like, hparams[0]).values():
        fn.trace(*args)
    assert env.raw.traces == {"reset": 2, "step": 1}  # the env's own probe, then one per vmap context


# ------------------------------------------------------------------ the contract on PendulumSwingup

LIMIT = 3
T = 7


@pytest.fixture(scope="module")
def rollout():
    """Seven PendulumSwingup envs stepped T times with a time limit of LIMIT, each with its own
    constant action: 0 and 3 start alike (3 never reaches the limit: its step count starts far
    below 0); 1, 2 and 5 start alike with actions 5 (clipped), 1 and 0.3; 4 acts NaN; 6 starts
    with the pole upright (its key's reset puts it within 6 degrees of vertical)."""
    env = envs.make(ENV, episode_length=LIMIT)
    k0, k1 = jax.random.split(jax.random.key(0))
    upright = jax.random.fold_in(jax.random.key(1), 4)
    keys = jnp.stack([k0, k1, k1, k0, k0, k1, upright])
    offsets = jnp.array([0, 0, 0, -1000, 0, 0, 0], jnp.int32)
    actions = jnp.array([[0.3], [5.0], [1.0], [0.3], [jnp.nan], [0.3], [0.0]])

    s0, (results, obs, counts) = jax.device_get(constant_action_rollout(env, T)(keys, offsets, actions))
    return env, s0, results, obs, counts


def test_truncation_bootstraps_from_the_real_last_observation(rollout):
    env, _, r, obs, counts = rollout
    ends = [t for t in range(T) if (t + 1) % LIMIT == 0]  # steps 3 and 6 end episodes
    for e in (0, 1, 2):
        for t in range(T):
            end = t in ends
            assert r.truncated[t, e] == float(end) and r.done[t, e] == float(end)
            assert r.terminated[t, e] == 0.0  # Playground's DM Control Suite envs never terminate
            assert r.invalid[t, e] == 0.0
        for t in ends:
            assert r.episode_length[t, e] == LIMIT and counts[t, e] == 0
            # next_obs is the episode's own last observation; the state moved on to a reset one.
            assert not np.allclose(r.next_obs[t, e], obs[t, e], atol=1e-3)
    # Env 3 is env 0 without the time limit: env 0's next_obs at its truncation is the real
    # continuation of its episode, to the bit, not a reset observation.
    assert r.done[:, 3].sum() == 0
    np.testing.assert_array_equal(r.next_obs[: ends[0] + 1, 0], r.next_obs[: ends[0] + 1, 3])
    np.testing.assert_array_equal(r.reward[: ends[0] + 1, 0], r.reward[: ends[0] + 1, 3])
    np.testing.assert_array_equal(r.next_obs[: ends[0], 0], obs[: ends[0], 0])
    # Playground's own reward: 1 while the pole is within 30 degrees of upright (its next
    # observation's second entry is the pole's vertical component), else 0.
    assert r.next_obs[0, 6, 1] > 0.99 and r.reward[0, 6] == 1.0
    finite = [0, 1, 2, 3, 5, 6]
    upright = r.next_obs[:, finite, 1] >= np.cos(np.pi / 6)
    np.testing.assert_array_equal(r.reward[:, finite], upright.astype(np.float32))


def test_actions_outside_minus_one_one_are_clipped(rollout):
    env, _, r, _, _ = rollout
    assert env.scale_action(jnp.array([0.3])) == jnp.float32(0.3)  # [-1, 1] is the env's own range
    np.testing.assert_array_equal(r.next_obs[:, 1], r.next_obs[:, 2])  # action 5 acts as 1
    np.testing.assert_array_equal(r.reward[:, 1], r.reward[:, 2])
    assert not np.allclose(r.next_obs[1, 5], r.next_obs[1, 1], atol=1e-4)  # the action does act


def test_nan_physics_is_flagged_invalid_not_terminal(rollout):
    env, _, r, _, _ = rollout
    assert r.invalid[:, 4].tolist() == [1.0] * T
    assert not np.isfinite(r.next_obs[:, 4]).all(axis=-1).any()  # some entry is NaN at every step
    assert r.terminated[:, 4].sum() == 0.0  # not a termination: nothing to bootstrap from
    assert r.invalid[:, :4].sum() == 0.0 and r.invalid[:, 5].sum() == 0.0


# ---------------------------------------------------------------- the adapter, on a fake env


@flax.struct.dataclass
class _State:
    data: dict
    obs: dict
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


class _FakePlayground:
    """A Playground-shaped env: dict observations, reward = its clock `t`, `done` from its
    `done_at`-th step on, and a zero-size array in its state (as MJX's contacts of a model
    without any)."""

    action_size = 2
    dt = 0.02

    def __init__(self, done_at=100):
        self.done_at = done_at
        self._config = {"episode_length": 10, "action_repeat": 1}

    @property
    def unwrapped(self):
        return self

    def _obs(self, t, action):
        return {"b_action": action, "a_time": jnp.full((2, 1), t)}

    def reset(self, rng):
        t = jax.random.uniform(rng, (), minval=100.0, maxval=200.0)
        data = {"t": t, "n": jnp.zeros((), jnp.int32), "contacts": jnp.zeros((0, 3))}
        zero = jnp.zeros(())
        return _State(data, self._obs(t, jnp.zeros(2)), zero, zero, {}, {"rng": rng})

    def step(self, state, action):
        t, n = state.data["t"] + 1, state.data["n"] + 1
        data = {"t": t, "n": n, "contacts": jnp.zeros((0, 3))}
        done = (n >= self.done_at).astype(jnp.float32)
        return state.replace(data=data, obs=self._obs(t, action), reward=t, done=done)


def test_dict_observations_are_flattened_in_sorted_key_order():
    raw = playground.PlaygroundEnv("fake", env=_FakePlayground())
    assert raw.obs_keys == ("a_time", "b_action") and raw.observation_size == 4
    env = AutoResetEnv(raw, raw.default_episode_length)
    s = env.reset(jax.random.key(0))
    _, r = env.step(s, jnp.array([0.25, -2.0]))
    t = float(s.obs[0]) + 1
    np.testing.assert_allclose(r.next_obs, [t, t, 0.25, -1.0])  # a_time raveled, then b_action (clipped)
    picked = playground.PlaygroundEnv("fake", env=_FakePlayground(), obs_keys=["b_action"])
    assert picked.observation_size == 2
    with pytest.raises(ValueError, match=r"obs_keys \['c'\] are not among fake's observation keys"):
        playground.PlaygroundEnv("fake", env=_FakePlayground(), obs_keys=["c"])


def test_zero_size_state_arrays_are_kept_out_of_the_state():
    raw = playground.PlaygroundEnv("fake", env=_FakePlayground())
    inner, _ = raw.reset(jax.random.key(0))
    assert inner.data["contacts"] is None  # checkpoints cannot store zero-size arrays
    assert all(math.prod(x.shape) > 0 for x in jax.tree.leaves(inner))
    inner2, *_ = jax.jit(raw.step_checked)(inner, jnp.zeros(2))
    assert jax.tree.structure(inner2) == jax.tree.structure(inner)


def test_action_repeat_sums_rewards_and_shortens_the_default_episode():
    raw = playground.PlaygroundEnv("fake", env=_FakePlayground(), action_repeat=3)
    assert raw.action_repeat == 3 and raw.default_episode_length == 4  # ceil(10 / 3)
    assert raw.control_dt == pytest.approx(0.06)
    inner, _ = raw.reset(jax.random.key(0))
    t0 = float(inner.data["t"])
    inner, obs, reward, terminated, invalid = raw.step_checked(inner, jnp.zeros(2))
    assert float(inner.data["t"]) == t0 + 3 and float(obs[0]) == t0 + 3
    assert float(reward) == pytest.approx(3 * t0 + 6)
    with pytest.raises(ValueError, match="action_repeat must be a positive int, got 0"):
        playground.PlaygroundEnv("fake", env=_FakePlayground(), action_repeat=0)


@pytest.mark.parametrize("done_is_invalid", [True, False])
def test_playgrounds_done_is_invalid_physics_or_a_termination(done_is_invalid):
    # Finite observations: only the env's own done says something went wrong.
    raw = playground.PlaygroundEnv("fake", env=_FakePlayground(done_at=2), done_is_invalid=done_is_invalid)
    env = AutoResetEnv(raw, 50)
    s = env.reset(jax.random.key(0))
    s, first = env.step(s, jnp.zeros(2))
    assert float(first.invalid) == 0.0 and float(first.terminated) == 0.0
    _, r = env.step(s, jnp.zeros(2))
    assert bool(jnp.all(jnp.isfinite(r.next_obs)))
    assert (float(r.invalid), float(r.terminated)) == ((1.0, 0.0) if done_is_invalid else (0.0, 1.0))


def test_a_non_finite_observation_or_reward_is_invalid_for_every_env():
    env = envs.make("Pendulum-v1")
    s = env.reset(jax.random.key(0))
    _, ok = env.step(s, jnp.array([0.5]))
    _, bad = env.step(s, jnp.array([jnp.nan]))
    assert float(ok.invalid) == 0.0 and float(bad.invalid) == 1.0 and float(bad.terminated) == 0.0


# ----------------------------------------------------------------------- LayerNorm critics, preset


@pytest.mark.slow
def test_q_layer_norm_matches_brax_q_network_layer_norm():
    from brax.training import networks as brax_networks

    obs, act = jax.random.normal(jax.random.key(1), (4, 5)), jax.random.uniform(jax.random.key(2), (4, 2))
    ours = QEnsemble(hidden_sizes=(8, 8), num_critics=2, layer_norm=True)
    params = ours.init(jax.random.key(0), obs, act)
    p = params["params"]["critics"]
    # Random LayerNorm scales and biases, so that they are not the identity they start as.
    p = jax.tree.map(lambda x: x + 0.3 * jax.random.normal(jax.random.key(x.size), x.shape), p)
    brax = brax_networks.make_q_network(5, 2, hidden_layer_sizes=(8, 8), layer_norm=True)
    bp = {"params": {}}
    for k in range(2):
        member = {f"hidden_{i}": {n: p["torso"][f"hidden_{i}"][n][k] for n in ("kernel", "bias")} for i in range(2)}
        member["hidden_2"] = {n: p["out"][n][k] for n in ("kernel", "bias")}
        for i in range(2):
            member[f"LayerNorm_{i}"] = {n: p["torso"][f"layer_norm_{i}"][n][k] for n in ("scale", "bias")}
        bp["params"][f"MLP_{k}"] = member
    assert jax.tree.structure(bp) == jax.tree.structure(brax.init(jax.random.PRNGKey(0)))
    expected = brax.apply(None, bp, obs, act)  # [batch, critics]
    got = ours.apply({"params": {"critics": p}}, obs, act)  # [critics, batch]
    np.testing.assert_allclose(got, expected.T, rtol=1e-5, atol=1e-6)
    # Without the option the parameters are those of a network that never had it.
    plain = QEnsemble(hidden_sizes=(8, 8), num_critics=2).init(jax.random.key(0), obs, act)
    assert "layer_norm_0" not in plain["params"]["critics"]["torso"]


def test_the_playground_dmc_preset_is_playgrounds_tuned_sac(registry):
    from mujoco_playground.config import dm_control_suite_params

    for env in ("CheetahRun", "WalkerWalk", "HopperHop", "PendulumSwingup"):
        cfg = TrainConfig(**presets.resolve("playground-dmc", env))
        theirs = dm_control_suite_params.brax_sac_config(env)
        assert cfg.env == env and cfg.algo == "v2" and cfg.backend is None and cfg.impl is None
        assert cfg.num_envs == theirs.num_envs == 128
        assert cfg.batch_size == theirs.batch_size == 512
        assert cfg.updates_per_iteration == theirs.grad_updates_per_step == 8
        assert cfg.policy_lr == cfg.q_lr == theirs.learning_rate == 1e-3
        assert cfg.gamma == theirs.discounting == 0.99
        assert cfg.reward_scale == theirs.reward_scaling
        assert cfg.buffer_size == theirs.max_replay_size == 4_194_304
        assert cfg.learning_starts == theirs.min_replay_size == 8_192
        assert cfg.normalize_obs == theirs.normalize_observations is True
        assert cfg.q_layer_norm == theirs.network_factory.q_network_layer_norm is True
        assert cfg.total_steps == theirs.num_timesteps
        assert cfg.eval_every * theirs.num_evals == cfg.total_steps
        # What the preset leaves to the env: the time limit and action repeat are the env config's.
        env_config = registry.get_default_config(env)
        assert theirs.action_repeat == env_config.action_repeat == 1
        assert theirs.episode_length == env_config.episode_length == 1000
    assert TrainConfig(**presets.resolve("playground-dmc")).env == "CheetahRun"
    # Moved onto a Brax env it keeps its hyperparameters; a Brax preset on a Playground env drops its backend.
    assert presets.resolve("playground-dmc", "halfcheetah")["q_layer_norm"] is True
    assert presets.resolve("brax-halfcheetah", "CheetahRun")["backend"] is None


def test_the_fast_preset_is_playground_dmc_at_the_gpus_shape():
    for env in ("CheetahRun", "FingerSpin"):
        fast, dmc = presets.resolve("fast", env), presets.resolve("playground-dmc", env)
        changed = {k for k in fast if fast[k] != dmc.get(k)}
        # The shape, the chunking, the budget and the policy's delay differ; the critics' and the
        # temperature's settings are Playground's, the policy's and temperature's learning rates
        # doubled for their half as many steps.
        assert changed == {"num_envs", "batch_size", "updates_per_iteration", "log_every", "learning_starts",
                           "eval_every", "checkpoint_every", "total_steps", "policy_delay", "policy_lr", "alpha_lr"}
        assert (fast["policy_lr"], fast["alpha_lr"]) == (2 * dmc["policy_lr"], 2 * dmc["alpha_lr"])
        assert fast["q_lr"] == dmc["q_lr"]
        cfg = TrainConfig(**fast)
        assert (cfg.num_envs, cfg.batch_size, cfg.updates_per_iteration, cfg.policy_delay) == (1024, 2048, 16, 2)
        # Whole chunks of 64 iterations, evaluations on chunk ends, a warm-up of 16 iterations.
        assert cfg.log_every % cfg.num_envs == 0 and cfg.eval_every % cfg.log_every == 0
        assert cfg.total_steps % cfg.log_every == 0 and cfg.learning_starts == 16 * cfg.num_envs


# ------------------------------------------------------------------------------- the command line


@pytest.mark.slow
def test_train_checkpoints_and_resumes_exactly(tmp_path, capfd):
    flags = [*TINY, "--env", ENV, "--num-envs", "2", "--total-steps", "400", "--checkpoint-every", "200"]
    whole = tmp_path / "whole"
    assert main(["train", *flags, "--out", str(whole)]) == 0
    out = capfd.readouterr()
    lines = [line for line in (out.out + out.err).splitlines() if line.strip()]
    assert lines and all(line.startswith(("jaxsac: ", "SAC v1: ")) for line in lines), lines
    cfg = json.loads((whole / "config.json").read_text())["config"]
    # The physics the run used is recorded, so a resume on another machine keeps it.
    assert cfg["env"] == ENV and cfg["impl"] == "jax" and cfg["q_layer_norm"] is False
    assert sorted(os.listdir(whole / "checkpoints")) == ["step_200", "step_400"]
    rows = [json.loads(line) for line in (whole / "metrics.jsonl").read_text().splitlines()]
    assert [r["invalid_steps"] for r in rows] == [[0.0]] * 4

    # What a run killed after its first checkpoint leaves: resuming it replays the rest exactly.
    killed = tmp_path / "killed"
    shutil.copytree(whole, killed)
    shutil.rmtree(killed / "checkpoints" / "step_400")
    assert main(["train", "--resume", str(killed)]) == 0
    assert "resuming" in capfd.readouterr().err
    a, meta_a = restore_tree(whole)
    b, meta_b = restore_tree(killed)
    assert meta_a["env_steps"] == meta_b["env_steps"] == 400
    assert assert_trees_bitwise_equal(a, b) > 50
    strip = ("wall_time", "steps_per_second")
    rows_b = [json.loads(line) for line in (killed / "metrics.jsonl").read_text().splitlines()]
    assert [{k: v for k, v in r.items() if k not in strip} for r in rows_b] == [
        {k: v for k, v in r.items() if k not in strip} for r in rows]

    # The stored transitions: a time limit is never a termination, and the next_obs stored at
    # an episode's end is its real last observation, not the reset one that follows it.
    data = a.buffer.data
    assert not data.terminated.any()
    for e in range(2):
        obs, next_obs = data.obs[0, 0, e::2], data.next_obs[0, 0, e::2]
        same = np.all(next_obs[:-1] == obs[1:], axis=-1)
        ends = np.flatnonzero(~same)
        assert ends.tolist() == [49, 99, 149], e  # episode length 50 (the fourth ends the run)


# ------------------------------------------------------------------------- MuJoCo Warp, on the CPU


@pytest.mark.slow
@pytest.mark.skipif(not playground.warp_installed(), reason="warp-lang is not installed")
def test_warp_steps_a_population_as_it_steps_the_same_envs_one_batch():
    """MuJoCo Warp runs on the CPU too: a population's step (a vmap over agents of each agent's
    batched step, resets in a conditional whose decision the agents share, as the loop runs it)
    equals one flat batch of the same envs, to the bit, and the physics agrees with MJX-JAX's."""
    env = envs.make(ENV, impl="warp", episode_length=LIMIT)
    assert env.impl == "warp"
    agents, per_agent = 2, 2
    shared = lambda ended: jax.lax.psum(ended.astype(jnp.int32), "agents") > 0  # noqa: E731
    keys = jax.random.split(jax.random.key(3), agents * per_agent)
    actions = jnp.linspace(-1.0, 1.0, agents * per_agent).reshape(-1, 1)

    def rollout(step, states, actions):
        def body(s, _):
            s, r = step(s, actions)
            return s, (r.next_obs, r.truncated)

        return jax.lax.scan(body, states, None, length=T)[1]

    flat0 = jax.jit(jax.vmap(env.reset))(keys)
    flat = jax.device_get(jax.jit(lambda s, a: rollout(env.step_batch, s, a))(flat0, actions))
    nest = lambda x: x.reshape(agents, per_agent, *x.shape[1:])  # noqa: E731
    step = jax.vmap(lambda s, a: env.step_batch(s, a, shared), axis_name="agents")
    program = jax.jit(lambda s, a: rollout(step, s, a))
    assert "stablehlo.case" in program.lower(jax.tree.map(nest, flat0), nest(actions)).as_text()
    pop = jax.device_get(program(jax.tree.map(nest, flat0), nest(actions)))
    assert flat[1].sum() == 2 * agents * per_agent  # two time limits each within T steps
    np.testing.assert_array_equal(pop[0].reshape(flat[0].shape), flat[0])
    # The same start states stepped by MJX-JAX.
    jax_env = envs.make(ENV, impl="jax", episode_length=LIMIT)
    start = jax.jit(jax.vmap(jax_env.reset))(keys)
    reference = jax.device_get(jax.jit(lambda s, a: rollout(jax_env.step_batch, s, a))(start, actions))
    np.testing.assert_allclose(flat[0], reference[0], atol=1e-4)


def _stalled_solver_env(episode_length: int):
    """PendulumSwingup on MuJoCo Warp with a friction constraint on its hinge and a solver that
    stops at its limit on every step (one iteration and a tolerance of zero), and a joint limit
    whose margin keeps it active on every step, one row more than njmax allows (an overflow of
    the constraint pool: the limit's rows are dropped, the friction row stays)."""
    from mujoco import mjx
    env = playground.registry().load(ENV, config_overrides={"impl": "warp", "njmax": 1})
    model = env.mj_model
    model.dof_frictionloss[:] = 1.0
    model.jnt_limited[:], model.jnt_range[:], model.jnt_margin[:] = 1, [-1.0, 1.0], 10.0
    model.opt.iterations, model.opt.ls_iterations, model.opt.tolerance, model.opt.ls_tolerance = 1, 1, 0.0, 0.0
    env._mjx_model = mjx.put_model(model, impl="warp")
    return AutoResetEnv(playground.PlaygroundEnv(ENV, "warp", env=env), episode_length)


@pytest.mark.slow
@pytest.mark.skipif(not playground.warp_installed(), reason="warp-lang is not installed")
def test_warps_solver_limits_and_pool_overflows_are_counted_and_said_once_instead_of_printed_per_step(monkeypatch, capfd):
    from mujoco.mjx.third_party.mujoco_warp import OverflowType
    from jaxsac.run import driver

    limits = OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS
    env = _stalled_solver_env(20)
    assert set(env.step_warnings) == {"solver_limit", "pool_overflow"}
    assert not env.raw.env.mjx_model.opt._impl.warn_overflow
    monkeypatch.setattr(envs, "make", lambda *args, **kwargs: env)
    cfg = TrainConfig(env=ENV, impl="warp", num_envs=2, episode_length=20, hidden_sizes=(8, 8), total_steps=8,
                      log_every=4, eval_every=8, eval_episodes=1, learning_starts=1_000, batch_size=4)
    capfd.readouterr()
    result = driver.train(cfg)
    assert [r["solver_limit_steps"].tolist() for r in result.history] == [[4.0], [4.0]]  # every env, every step
    assert [r["pool_overflow_steps"].tolist() for r in result.history] == [[4.0], [4.0]]
    out = capfd.readouterr()
    # Warp's own line (and hint) per env and step.
    assert "limit reached" not in out.out + out.err and "overflow - please" not in out.out + out.err, out
    said = [line for line in out.err.splitlines() if "pools" in line]
    assert said == ["jaxsac: MuJoCo Warp dropped contacts or constraints that did not fit its pools (the env config's "
                    "njmax, naconmax) in 4 of 4 env steps (100.0%) of the chunk to env step 4; metrics.jsonl counts "
                    "them (pool_overflow_steps); JAXSAC_WARP_MESSAGES=1 prints Warp's own message at each",
                    "jaxsac: MuJoCo Warp dropped contacts or constraints that did not fit its pools in 8 of 8 env "
                    "steps (100.0%) of the run"], out.err
    said = [line for line in out.err.splitlines() if "solver" in line]
    assert said == ["jaxsac: MuJoCo Warp's solver stopped at its iteration limit in 4 of 4 env steps (100.0%) of the "
                    "chunk to env step 4; metrics.jsonl counts them (solver_limit_steps); JAXSAC_WARP_MESSAGES=1 "
                    "prints Warp's own message at each",
                    "jaxsac: MuJoCo Warp's solver stopped at its iteration limit in 8 of 8 env steps (100.0%) of the "
                    "run"], out.err
    # Asked for, Warp prints its own messages.
    monkeypatch.setenv(playground.WARP_MESSAGES, "1")
    assert _stalled_solver_env(20).raw.env.mjx_model.opt._impl.warn_overflow & limits == limits
    assert _stalled_solver_env(20).raw.env.mjx_model.opt._impl.warn_overflow & OverflowType.NEFC


RENDER = """
import os, sys
os.environ["MUJOCO_GL"] = "egl"
from jaxsac.config import TrainConfig
from jaxsac.render import render_state
from jaxsac.run import driver, population
cfg = TrainConfig(env="PendulumSwingup", episode_length=20, hidden_sizes=(8, 8), total_steps=100, log_every=100,
                  batch_size=8, eval_episodes=1, num_envs=1)
program, _, hparams, seeds = driver.build(cfg)
# Without EGL both refusals must come before the state is read (before the rollout's compile).
state = program.init(*population.population_inputs(program, hparams, seeds)) if sys.argv[3] == "egl" else None
try:
    render_state(program.loop, state, sys.argv[2])
    raise SystemExit("a Playground env rendered to something other than a GIF")
except ValueError as e:
    print("refused:", e)
try:
    path, ret = render_state(program.loop, state, sys.argv[1])
except ValueError as e:
    print("no renderer:", e)
else:
    print("rendered", path, ret)
"""


@pytest.mark.slow
def test_render_writes_a_gif_of_mujocos_renderer_or_says_why_not(tmp_path):
    import mujoco  # noqa: F401  (only the child process renders)
    from PIL import Image

    gif = tmp_path / "episode.gif"
    probe = subprocess.run([sys.executable, "-c", "import os; os.environ['MUJOCO_GL'] = 'egl'\n"
                            "import mujoco; mujoco.GLContext(8, 8).make_current()"], capture_output=True)
    done = subprocess.run([sys.executable, "-c", RENDER, str(gif), str(tmp_path / "episode.html"),
                           "egl" if probe.returncode == 0 else "none"],
                          capture_output=True, text=True, env=cli_env(tmp_path), timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "refused: A Playground env renders to an animated GIF; use an --out ending in .gif" in done.stdout
    if probe.returncode != 0:  # no EGL here: the refusal is one line naming what is missing
        (line,) = [s for s in done.stdout.splitlines() if s.startswith("no renderer:")]
        assert "no MuJoCo renderer on this machine" in line and "EGL" in line
        return
    assert "rendered" in done.stdout, done.stdout
    with Image.open(gif) as image:
        # The reset state and 20 steps of 0.02 s, at most 30 frames per simulated second: every second.
        assert image.format == "GIF" and image.n_frames == 11 and image.size == (320, 240)
        image.seek(3)
        frame = np.asarray(image.convert("RGB"), np.float32)
        assert frame.std() > 5  # not a blank image
