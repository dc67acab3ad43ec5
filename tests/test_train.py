"""The training loop: learning, seeds, compile count, time limits, donation, the Python API."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsac
from jaxsac import agents, envs, losses
from jaxsac.agents import sac
from jaxsac.config import ConfigError, TrainConfig
from jaxsac.run import driver, population, rundir
from jaxsac.types import Transition

from _walk import walk

TINY = dict(hidden_sizes=(16, 16), total_steps=400, log_every=100, eval_every=200, eval_episodes=2,
            learning_starts=100, batch_size=32, episode_length=50)

# Pendulum settings for the CPU learning tests (small networks keep them to ~30 s each).
PENDULUM = dict(hidden_sizes=(64, 64), total_steps=20_000, log_every=1_000, eval_every=5_000,
                eval_episodes=10, policy_lr=1e-3, q_lr=1e-3, v_lr=1e-3, alpha_lr=1e-3)


def train(cfg, **kwargs):
    return driver.train(cfg, show=False, **kwargs)


def fresh_state(program, cfg, seeds):
    """The population state before any step: agent k with seed seeds[k]."""
    hparams = program.loop.agent.hparams(cfg)
    return program.init(*population.population_inputs(program, [hparams] * len(seeds), seeds))


def networks(agent_state):
    """The networks, targets, temperature and hyperparameters of an agent state (either variant)."""
    return {k: v for k, v in vars(agent_state).items() if k.endswith("params") or k == "log_alpha"}


@pytest.mark.slow
@pytest.mark.parametrize("algo, extra", [("v1", {"reward_scale": 10.0}), ("v2", {})])
def test_solves_pendulum_within_20k_steps(algo, extra):
    cfg = TrainConfig(algo=algo, **PENDULUM, **extra)
    result = jaxsac.train(cfg, show=False)
    evals = [float(row["eval_return_mean"][0]) for row in result.history if "eval_return_mean" in row]
    print(f"SAC {algo} Pendulum eval returns (every 5k steps):", [round(r, 1) for r in evals])
    assert result.history[-1]["env_steps"] == 20_000 and len(evals) == 4
    if algo == "v1":  # a fixed temperature is reported as itself, not a rounded mean of it
        assert [float(row["alpha"][0]) for row in result.history[-3:]] == [1.0] * 3
    assert result.history[-1]["eval_returns"].shape == (1, 10)
    assert result.final_eval.shape == (1, 1) and result.final_eval[0, 0] >= -250.0
    # It really learned: the same evaluation of the untrained agent is far from solved.
    untrained = result.program.evaluate(fresh_state(result.program, cfg, [cfg.seed]))
    print("untrained:", float(untrained["eval_return_mean"][0]))
    assert float(untrained["eval_return_mean"][0]) < -500
    # The returned policy acts: deterministic actions in [-1, 1] for a batch of observations.
    actions = result.policy(np.zeros((5, 3), np.float32))
    assert actions.shape == (5, 1) and bool(jnp.all(jnp.abs(actions) <= 1.0))


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["v1", "v2"])
def test_seed_k_of_a_population_equals_a_single_run_with_seed_k(algo):
    # Two seeds: the population program of the sweep tests' two-seed runs (one compile for both).
    pop = train(TrainConfig(algo=algo, num_seeds=2, seed=0, **TINY))
    # The single runs are one program (the seed is an input): it compiles once.
    singles = [train(TrainConfig(algo=algo, seed=k, **TINY)) for k in range(2)]
    for k, single in enumerate(singles):
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6),
                     networks(pop.agent(0, k)), networks(single.agent()))
        np.testing.assert_allclose(pop.history[-1]["q_loss"][k], single.history[-1]["q_loss"][0], rtol=1e-5)
        np.testing.assert_allclose(pop.final_eval[0, k], single.final_eval[0, 0], rtol=1e-5, atol=1e-3)
    kernels = [pop.agent(0, k).policy_params["params"]["mean"]["kernel"] for k in range(2)]
    assert not np.allclose(kernels[0], kernels[1])


@pytest.mark.slow
def test_a_populations_env_reset_stays_a_conditional_that_the_agents_share():
    # Under the agents' vmap a reset decided per agent would become a select that resets every
    # env on every step (Playground's CheetahRun reset is 200 physics steps); the agents share
    # the decision, so the compiled chunk keeps the reset as a conditional. The warm-up's
    # no-update branch is per agent and becomes a select.
    # Replicas split the envs (2); the other two are the programs of the seed-k test above.
    cfg = TrainConfig(algo="v1", num_seeds=2, **TINY)
    for size, replicas in ((2, 1), (1, 2), (1, 1)):
        program = population.make_program(cfg.replace(num_envs=replicas), size=size, replicas=replicas)
        like = program.abstract_state(program.loop.agent.hparams(cfg))
        text = program.run_chunk.lower(like).compile().as_text()
        assert text.count("conditional(") == (1 if size * replicas > 1 else 2), (size, replicas)


def _rolled_out_by_hand(loop, ts, num):
    """The returns of `num` evaluation episodes stepped with autoreset, each summed up to its
    env's first end; and where each ended."""
    env = loop.env

    @jax.jit
    def roll(ts):
        states = jax.vmap(env.reset)(jax.random.split(jax.random.fold_in(ts.eval_key, ts.env_steps), num))

        def body(states, _):
            states, step = env.step_batch(states, loop.act(ts.agent, ts.obs_stats, states.obs))
            return states, (step.done, step.reward)

        return jax.lax.scan(body, states, None, length=env.episode_length)[1]

    done, reward = map(np.asarray, roll(ts))
    alive = np.cumprod(np.vstack([np.ones((1, num)), 1 - done[:-1]]), axis=0)
    return (alive * reward).sum(axis=0), done


@pytest.mark.slow
def test_evaluation_counts_each_episode_up_to_its_first_end(monkeypatch):
    # The evaluation steps without resets; the same episodes stepped with autoreset and summed
    # up to each env's first end give the same returns (the walks end at different steps; the
    # loop does not depend on the env, and a toy one compiles in a fraction of a physics engine's).
    monkeypatch.setattr(envs, "make", lambda *args, episode_length, **kwargs: walk(episode_length))
    cfg = TrainConfig(episode_length=100, eval_episodes=5, hidden_sizes=(8, 8), total_steps=100, log_every=100,
                      eval_every=100)
    loop = population.make_program(cfg).loop  # the functions of one agent, unjitted
    ts = jax.jit(loop.init)(jax.random.key(2), loop.agent.hparams(cfg))
    got = jax.jit(loop.evaluate)(ts)
    want, done = _rolled_out_by_hand(loop, ts, 5)
    assert len(set(np.argmax(done > 0, axis=0).tolist())) > 1
    np.testing.assert_allclose(np.asarray(got["eval_returns"]), want, rtol=1e-5)
    assert float(got["eval_return_mean"]) == pytest.approx(float(np.mean(want)), rel=1e-5)


@pytest.mark.slow
def test_run_chunk_compiles_once_and_donates_its_state():
    cfg = TrainConfig(algo="v2", num_seeds=2, **TINY)
    program = population.make_program(cfg, size=2)
    state = fresh_state(program, cfg, [0, 1])
    for _ in range(4):
        old = state
        state, metrics = program.run_chunk(state)
        assert old.buffer.data.obs.is_deleted()  # donated: the buffer was reused in place
        assert old.agent.q_params["params"]["critics"]["out"]["kernel"].is_deleted()
    assert program.run_chunk._cache_size() == 1
    assert np.asarray(metrics["env_steps"]).tolist() == [[400], [400]]
    # The driver runs the programs it compiled for the abstract state before anything ran: the
    # real state has exactly that abstract state (shapes, dtypes, shardings), so nothing else
    # is compiled for it, before or after a resume.
    result = train(cfg)
    assert _abstract(result.state) == _abstract(result.program.abstract_state(result.program.loop.agent.hparams(cfg)))
    assert len(result.history) == 4 and result.history[-1]["env_steps"] == 400
    assert result.history[-1]["grad_steps"] == 301  # updates start at step 100
    jax.tree.map(np.testing.assert_array_equal, population.to_host(result.state.agent), population.to_host(state.agent))


def _abstract(tree):
    return jax.tree.map(lambda x: (x.shape, x.dtype, x.sharding), tree)


@pytest.mark.slow
def test_truncated_transitions_keep_their_last_obs_and_bootstrap():
    # A short time limit and random actions only (no learning). Pendulum, whose episodes only
    # end by the limit (Brax's and Playground's truncations: tests/test_envs.py, test_playground.py).
    cfg = TrainConfig(env="Pendulum-v1", episode_length=4, num_envs=3,
                      hidden_sizes=(8, 8), total_steps=60, log_every=60, learning_starts=10_000,
                      batch_size=8, eval_every=60, eval_episodes=1)
    program = population.make_program(cfg)
    state, _ = program.run_chunk(fresh_state(program, cfg, [0]))
    data = jax.tree.map(lambda x: np.asarray(x[0, 0]), state.buffer.data)
    steps = 20  # rows were written iteration by iteration, num_envs at a time
    obs = data.obs.reshape(steps, 3, -1)
    next_obs = data.next_obs.reshape(steps, 3, -1)
    # A time limit is never a termination; every 4th step of an env ends its episode, and the
    # next row starts from a reset obs, not from the next_obs stored with the last step.
    assert not data.terminated.any()
    for e in range(3):
        for t in range(steps - 1):
            if t % 4 == 3:
                assert not np.allclose(next_obs[t, e], obs[t + 1, e]), (t, e)
            else:
                np.testing.assert_array_equal(next_obs[t, e], obs[t + 1, e])
    # Bootstrapping: the critic target of a truncated row uses V(next_obs); a terminated row's doesn't.
    env = program.loop.env
    v1 = cfg.replace(algo="v1")
    agent = agents.make(v1, env.observation_size, env.action_size)
    nets = sac.networks(v1, env.action_size, with_v=True)
    state = agent.init(jax.random.key(0), agent.hparams(v1))
    target_v = jax.tree.map(lambda x: x + 0.5, state.target_v_params)
    row = Transition(*(jnp.asarray(getattr(data, f)[:1]) for f in Transition._fields))
    v_next = float(nets.v.apply(target_v, row.next_obs)[0])
    assert abs(v_next) > 0.1
    for terminated, expected in ((0.0, float(row.reward[0]) + 0.9 * v_next), (1.0, float(row.reward[0]))):
        batch = row._replace(terminated=jnp.full((1,), terminated))
        _, aux = losses.v1_q_loss(state.q_params, target_v, batch, nets=nets, gamma=0.9)
        assert abs(float(aux["q_target_mean"]) - expected) < 1e-5


@pytest.mark.slow
def test_short_brax_run_improves(tmp_path):
    # On MJX, the backend whose model has zero-size arrays; every Brax backend's step under jit
    # and vmap is tests/test_envs.py's, and the loop does not depend on the backend.
    backend = "mjx"
    cfg = TrainConfig(algo="v2", env="inverted_pendulum", backend=backend, episode_length=100,
                      hidden_sizes=(32, 32), total_steps=3000, num_envs=4, log_every=500, eval_every=500,
                      eval_episodes=4, learning_starts=400, batch_size=64, policy_lr=1e-3, q_lr=1e-3,
                      alpha_lr=1e-3)
    # With a run directory: its checkpoint holds MJX's zero-size arrays (a model without contacts).
    result = train(cfg, out=str(tmp_path / "run"))
    assert os.path.isfile(os.path.join(tmp_path, "run", "checkpoints", "step_3000", "checksums.json"))
    evals = [float(row["eval_return_mean"][0]) for row in result.history]
    train_returns = [float(row["episode_return"][0]) for row in result.history]
    print(backend, "eval returns:", evals, "training returns:", train_returns)
    assert all(np.isfinite(row["q_loss"][0]) for row in result.history)
    assert evals[-1] > 2 * evals[0]
    assert train_returns[-1] > 1.5 * train_returns[0]


@pytest.mark.slow
def test_observation_normalization_tracks_the_data():
    result = train(TrainConfig(algo="v1", normalize_obs=True, **TINY))
    stats = jax.tree.map(lambda x: np.asarray(x[0, 0]), result.state.obs_stats)
    obs = np.asarray(result.state.buffer.data.obs[0, 0])
    assert int(stats.count) == 400 and obs.shape == (400, 3)
    np.testing.assert_allclose(stats.mean, obs.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(stats.var, obs.var(0), rtol=1e-3, atol=1e-4)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"total_steps": 0}, "total_steps must be > 0"),
        ({"num_envs": -2}, "num_envs must be > 0"),
        ({"batch_size": 512, "buffer_size": 100}, r"batch_size \(512\) is larger than buffer_size \(100\)"),
        ({"learning_starts": -1}, "learning_starts must be >= 0"),
        ({"updates_per_iteration": 0}, "updates_per_iteration must be > 0"),
        ({"num_seeds": 1.5}, "num_seeds must be an integer"),
        ({"algo": "v3"}, "algo must be one of v1, v2, got 'v3'"),
    ],
)
def test_train_config_errors(changes, message):
    with pytest.raises(ConfigError, match=message) as info:
        TrainConfig(**changes)
    assert "\n" not in str(info.value)


def test_removed_options_are_not_config_fields():
    for name in ("update_unroll", "pooled_resets", "flat_optimizer"):
        with pytest.raises(TypeError, match=name):
            TrainConfig(**{name: 1})


def test_unknown_env_is_a_clear_error():
    with pytest.raises(ConfigError, match="unknown env 'CartPole-v9'; valid names: .*Pendulum-v1"):
        jaxsac.train(TrainConfig(env="CartPole-v9"), show=False)
    with pytest.raises(ValueError, match="unknown env 'CartPole-v9'"):
        population.make_program(TrainConfig(env="CartPole-v9"))


def test_negative_seed_is_refused():
    with pytest.raises(ConfigError, match="seed must be a non-negative integer, got -1"):
        TrainConfig(seed=-1)


def test_every_row_holds_the_latest_training_return_and_how_long_ago_it_ended(capsys):
    # Episodes of 7 iterations, chunks of 3: most chunks see no episode end of their own.
    cfg = TrainConfig(episode_length=7, num_envs=2, hidden_sizes=(8, 8), total_steps=30, log_every=6,
                      learning_starts=10_000, batch_size=8, eval_every=6, eval_episodes=1)
    rows = train(cfg).history
    assert [r["env_steps"] for r in rows] == [6, 12, 18, 24, 30]
    assert [float(r["episodes"][0]) for r in rows] == [0, 0, 2, 0, 2]  # both envs end at env steps 14 and 28
    own = [float(r["episode_return"][0]) for r in rows]
    latest = [float(r["last_episode_return"][0]) for r in rows]
    np.testing.assert_array_equal(latest, [np.nan, np.nan, own[2], own[2], own[4]])
    assert own[2] != own[4]
    np.testing.assert_array_equal([float(r["last_episode_env_steps_ago"][0]) for r in rows], [np.nan, np.nan, 4, 10, 2])
    # The progress line says it with its age.
    progress = rundir.Progress(30, 0, "SAC v1")
    for row in rows[1:4:2]:
        progress.update(row)
    lines = capsys.readouterr().err.splitlines()
    assert "train return -  eval return" in lines[0]
    assert f"train return {own[2]:.1f} (10 steps ago)  eval return" in lines[1]


def test_train_starts_the_backend_before_importing_the_envs_suite_and_waits_for_it_after(monkeypatch):
    # On a GPU the backend's start (1-2 s) runs in a thread while MuJoCo Playground imports.
    order = []

    class Stop(Exception):
        pass

    def wait():
        order.append("wait")
        raise Stop

    monkeypatch.setattr(driver, "start_backend", lambda: order.append("start"))
    monkeypatch.setattr(envs, "preload", lambda name: order.append(f"preload {name}"))
    monkeypatch.setattr(driver, "wait_backend", wait)
    monkeypatch.setattr(driver, "is_primary", lambda: order.append("first JAX call") or True)
    with pytest.raises(Stop):
        train(TrainConfig(env="CheetahRun", **TINY))
    assert order == ["start", "preload CheetahRun", "wait"]


def test_a_backend_that_cannot_start_is_one_config_error_line(monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("Unable to initialize backend 'cuda':\n  no CUDA driver")

    monkeypatch.setattr(population, "_backend", {})
    monkeypatch.setattr(population.jax, "devices", broken)
    monkeypatch.setenv("JAX_PLATFORMS", "cuda")
    population.start_backend()
    with pytest.raises(ConfigError) as error:
        population.wait_backend()
    assert str(error.value) == ("JAX could not start a backend for JAX_PLATFORMS=cuda: Unable to initialize backend "
                                "'cuda': no CUDA driver")
    with pytest.raises(ConfigError):  # every later wait says so again
        population.wait_backend()
