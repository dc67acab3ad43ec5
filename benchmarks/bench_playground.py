"""MuJoCo Playground, jaxsac against Brax's SAC in one process, on MJX-JAX and on MuJoCo Warp.

The env is a Playground DM Control Suite env (default CheetahRun) with Playground's physics
`impl` ("jax": MJX-JAX; "warp": MuJoCo Warp, which needs warp-lang and a CUDA GPU). Three arms:

- brax: Brax's SAC driven as Playground's notebook (learning/notebooks/dm_control_suite.ipynb)
  drives it: `sac.train(**brax_sac_config(env), network_factory=partial(make_sac_networks,
  **config.network_factory), environment=registry.load(env, config_overrides={"impl": impl}),
  wrap_env_fn=wrapper.wrap_for_brax_training)`. Overridden: num_timesteps (the run's total),
  num_evals (an evaluation at step 0 and every `--eval-every` env steps: total / eval-every + 1),
  seed, num_eval_envs (`--eval-episodes`, 128 as Brax's default). Dropped: the config's
  keys that Brax's `sac.train` does not take (playground 0.2.0's `num_resets_per_eval`, a PPO
  setting; the notebook's `**dict(sac_params)` raises a TypeError with brax 0.14.2). Brax's
  seeds run one after another, one `sac.train` call each, in the same process, after jaxsac's
  run. `jax.device_put_replicated`, which Brax calls and current JAX lacks, is shimmed onto
  the mesh of Brax's own pmap (else its evaluator recompiles every evaluation or so). Both
  sides evaluate deterministically (the mean action), so their returns measure the same thing;
  Playground's own runs evaluate Brax's stochastic policy (`--brax-stochastic-eval`).
- jaxsac: the `playground-dmc` preset (the same file's values) on the same env and impl, with
  `--num-seeds` agents vmapped in one program, evaluated on `--eval-episodes` deterministic
  episodes at the first chunk end past every multiple of `--eval-every` and after the last.
- floor: the env alone, a jitted rollout of `--floor-steps` steps of every env (random actions
  in [-1, 1], `lax.scan` over `vmap(step)`) at each `--num-envs`: Playground's raw env
  (`raw`), the same under Brax's training wrapper as Brax's SAC steps it (`brax_wrapped`:
  episode limit and autoreset) and jaxsac's env (`jaxsac_env`).

    python benchmarks/bench_playground.py --arm floor jaxsac brax --physics jax --out r.json
    python benchmarks/bench_playground.py --arm floor --physics jax warp --num-envs 128 1024 4096
    python benchmarks/bench_playground.py --summarize benchmarks/results/pg_*_h100.json

Every training row has: `setup_s` (building the env and the program or, for Brax, loading the
env), `compile_s` (jaxsac: the ahead-of-time compile of its programs; Brax: its first epoch
minus the median later one), `compile_measured_s` (JAX's own trace, lower and compile events
inside the run, `CompileClock`), `total_s` (wall-clock, compile and evaluation included),
`eval_s` (every evaluation's seconds; Brax's hold its evaluator's compiles, jaxsac's
evaluation program is compiled before the run, beside its chunk, in compile_s),
`train_wall_s` (total_s minus eval_s: the run as if it had not evaluated), `env_steps_per_s`
(env steps of all its agents over train_wall_s, compile included),
`train_env_steps_per_s_per_agent` (the steady rate: jaxsac's chunks past warm-up, Brax's
epochs with JAX's compile inside them taken out), `eval_curve` (per evaluation: env steps,
return, `wall_s` since the run started, `eval_s`, `train_wall_s`), `eval_return_mean` (the
final evaluation's return; jaxsac: the mean over its seeds, each in `eval_returns`), `card` and,
for jaxsac, `compile_cache` (per program compiled: JAX's persistent cache held it or not, and
its key there, to tell a key that changed between processes from a slow read).
The file is rewritten after every row, every jaxsac chunk and every Brax evaluation, so a
process stopped by a time limit keeps what it finished (an unfinished run as a `partial` row).

`--summarize FILES` prints the headline numbers of result files (of one card) as JSON, under
keys starting `playground_` (for benchmarks/results/summary.json): per env and impl, the mean
final eval return of each side, their wall-clock and train wall-clock (mean per Brax seed),
env steps/s, `speedup_vs_brax` (Brax's mean train_wall_s times jaxsac's seed count over
jaxsac's train_wall_s: the time to train as many seeds, compile included, evaluation not) and
the floor's raw env steps/s at each num_envs.
"""

from __future__ import annotations

import argparse
import functools
import inspect
import json
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, __file__.rsplit("/benchmarks/", 1)[0])

from benchmarks import bench_train  # noqa: E402
from benchmarks.bench_train import CacheLog, CompileClock, brax_timeline, install_brax_shim, training_rate  # noqa: E402
from benchmarks.common import card_name, environment, markdown_table, write_json  # noqa: E402
from benchmarks.ttr import first_crossing  # noqa: E402
from jaxsac.config import ConfigError  # noqa: E402
from jaxsac.envs import playground  # noqa: E402

PRESET = "playground-dmc"
FLOOR_VARIANTS = ("raw", "brax_wrapped", "jaxsac_env")


# --- checks -----------------------------------------------------------------------------------


def check_physics(args) -> None:
    """Refuse, in one line and before anything runs, an env or impl that cannot run here."""
    if args.env not in playground.DMC_ENVS:
        reason = playground.refusal(args.env) if playground.is_playground(args.env) else None
        raise ConfigError(reason or f"--env must be a Playground DM Control Suite env ({', '.join(playground.DMC_ENVS)}), "
                          f"got {args.env!r}")
    if not playground.installed():
        raise ConfigError(f"MuJoCo Playground is not installed; {playground.INSTALL_HINT}")
    for impl in args.physics:
        try:
            playground.resolve_impl(impl)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        if impl == "warp" and not playground.cuda_gpu() and not args.allow_warp_on_cpu:
            raise ConfigError(f"--physics warp needs a CUDA GPU (MuJoCo Warp); JAX here has only "
                              f"{jax.devices()[0].platform} (--allow-warp-on-cpu runs Warp's CPU kernels, for tests)")
    for name in ("total_steps", "eval_every", "eval_episodes", "floor_steps", "floor_repeats", "chunk_steps"):
        if getattr(args, name) < 1:
            raise ConfigError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    if min(args.num_envs) < 1 or min(args.num_seeds) < 1:
        raise ConfigError("--num-envs and --num-seeds must be at least 1")


def load_env(name: str, impl: str):
    """Playground's env as the notebook loads it, with its physics set to `impl`."""
    registry = playground.registry()
    if impl == "warp":
        playground._init_warp()  # Warp's own banner and kernel-load lines swallowed, as jaxsac's env does
    try:
        with playground.quiet():
            return registry.load(name, config_overrides={"impl": impl})
    except (ValueError, KeyError, RuntimeError) as e:
        raise ConfigError(f"Playground could not load {name!r} with impl {impl!r}: {' '.join(str(e).split())}") from None


def env_info(env=None, name: str | None = None) -> dict:
    """The timing and size settings of a loaded Playground env's config, or of env `name`'s default one."""
    config = getattr(env, "_config", None) if env is not None else playground.registry().get_default_config(name)
    keys = ("ctrl_dt", "sim_dt", "episode_length", "action_repeat", "naconmax", "njmax")
    return {k: config.get(k) for k in keys if config is not None and k in config}


# --- Brax ----------------------------------------------------------------------------------------

def brax_sac_config(env_name: str) -> dict:
    """Playground's `brax_sac_config(env_name)` as a plain dict (network_factory a dict too)."""
    with playground.quiet():
        from mujoco_playground.config import dm_control_suite_params

        config = dm_control_suite_params.brax_sac_config(env_name)
    values = dict(config)
    if "network_factory" in values:
        values["network_factory"] = dict(config.network_factory)
    return values


def brax_num_evals(args) -> int:
    """An evaluation at step 0 and one after each of total / eval-every epochs."""
    return max(1, args.total_steps // args.eval_every) + 1


def brax_call(args, seed: int) -> tuple[dict, dict, dict]:
    """(sac.train's keyword values, the network factory's, {dropped key: value}): Playground's
    config with this run's overrides, less what `sac.train` does not take."""
    from brax.training.agents.sac import train as brax_sac

    values = brax_sac_config(args.env)
    network = values.pop("network_factory", {}) or {}
    values.update(num_timesteps=args.total_steps, num_evals=brax_num_evals(args), seed=seed,
                  num_eval_envs=args.eval_episodes)
    values["deterministic_eval"] = not args.brax_stochastic_eval
    # The toy-run overrides (CPU proofs); None keeps Playground's values.
    for key, given in (("num_envs", args.train_envs), ("min_replay_size", args.learning_starts),
                       ("batch_size", args.batch_size), ("episode_length", args.episode_length)):
        if given is not None:
            values[key] = given
    if args.hidden:
        network["hidden_layer_sizes"] = tuple(args.hidden)
    accepted = inspect.signature(brax_sac.train).parameters
    dropped = {k: values.pop(k) for k in list(values) if k not in accepted}
    return values, network, dropped


def brax_env(args, impl: str):
    """(Brax's env, its `warp_messages`): Playground's env as `load_env` gives it. On Warp, with
    `--brax-warp-messages quiet`, MuJoCo Warp's overflow messages are stopped as jaxsac's env
    stops them: printed from inside its kernels, a line per env and step, they cost a run's
    wall-clock (millions of lines on WalkerRun) and are no part of Brax's SAC."""
    env = load_env(args.env, impl)
    if impl != "warp":
        return env, None
    if args.brax_warp_messages == "quiet" and not playground.quiet_warp_messages(env):
        raise ConfigError(f"{args.env}'s model on Warp has no overflow messages to stop (MuJoCo Warp changed?)")
    return env, args.brax_warp_messages


def run_brax(args, impl: str, seed: int, on_eval=None) -> dict:
    """One Brax SAC run; `on_eval(row)` gets the row so far after each evaluation (`partial`)."""
    install_brax_shim()
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as brax_sac
    from mujoco_playground import wrapper

    kwargs, network, dropped = brax_call(args, seed)
    num_evals = kwargs["num_evals"]
    prefill_steps = -(-kwargs.get("min_replay_size", 0) // kwargs["num_envs"]) * kwargs["num_envs"]
    stamps = []  # (perf_counter, env steps, scalar metrics) at each progress call (after each evaluation)
    head = {"arm": "brax", "label": "brax", "startup_s": process_age(), "impl": impl, "env": args.env, "seeds": 1,
            "seed": seed, "card": card_name(),
            "num_envs": kwargs["num_envs"], "num_evals": num_evals, "brax_kwargs": kwargs,
            "network_factory": network, "dropped_config_keys": dropped,
            "deterministic_eval": bool(kwargs.get("deterministic_eval", False))}
    with CompileClock() as clock:
        t0 = time.perf_counter()
        env, head["warp_messages"] = brax_env(args, impl)
        setup_s = time.perf_counter() - t0

        def progress(step, metrics):
            stamps.append((time.perf_counter(), int(step), {k: float(v) for k, v in metrics.items() if np.ndim(v) == 0}))
            print("brax eval", step, round(stamps[-1][2].get("eval/episode_reward", float("nan")), 1),
                  f"{stamps[-1][0] - t0:.1f}s", flush=True)
            if on_eval is not None:
                on_eval({**head, "partial": True, "setup_s": setup_s, **brax_timeline(stamps, t0, clock, prefill_steps)})

        _, _, metrics = brax_sac.train(
            environment=env, wrap_env_fn=wrapper.wrap_for_brax_training,
            network_factory=functools.partial(sac_networks.make_sac_networks, **network),
            progress_fn=progress, **kwargs)
        total_s = time.perf_counter() - t0
    walltimes = [m["training/walltime"] for _, _, m in stamps if "training/walltime" in m]
    epochs = np.diff([0.0] + walltimes).tolist() if walltimes else []
    compile_est = (epochs[0] - statistics.median(epochs[1:])) if len(epochs) > 1 else None
    timeline = brax_timeline(stamps, t0, clock, prefill_steps)
    env_steps = stamps[-1][1] if stamps else None
    train_wall_s = total_s - timeline["eval_s"]
    return {
        **head, "env_info": env_info(env), "env_steps": env_steps, "setup_s": setup_s, "total_s": total_s,
        "compile_s": compile_est, "compile_measured_s": clock.within(t0, t0 + total_s),
        "train_wall_s": train_wall_s,
        "env_steps_per_s": env_steps / train_wall_s if env_steps else None,
        # JAX's compile inside Brax's evaluations (in its eval_s; see install_brax_shim in bench_train).
        "eval_compile_measured_s": sum(point["eval_compile_s"] for point in timeline["eval_curve"]),
        "epoch_training_s": epochs,
        "outside_training_s": total_s - sum(epochs) if epochs else None,
        "brax_sps_last_epoch": float(metrics.get("training/sps", np.nan)),
        "eval_return_mean": float(metrics["eval/episode_reward"]),
        "eval_return_std": float(metrics.get("eval/episode_reward_std", np.nan)),
        **timeline,
    }


# --- jaxsac --------------------------------------------------------------------------------------


def parse_sets(entries) -> dict:
    """NAME=VALUE entries (VALUE as JSON where it parses: numbers, true/false, [256, 256]) as config fields."""
    values = {}
    for entry in entries or ():
        name, sep, text = entry.partition("=")
        if not sep or not name.strip():
            raise ConfigError(f"--set entries are NAME=VALUE, got {entry!r}")
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        values[name.strip().replace("-", "_")] = tuple(value) if isinstance(value, list) else value
    return values


def jaxsac_config(args, impl: str, seeds: int):
    """The preset (`--preset`, default `playground-dmc`) on this env and impl, with the run's
    length and evaluation, then `--set-file` and `--set`."""
    from jaxsac import presets
    from jaxsac.config import TrainConfig

    values = presets.resolve(args.preset, args.env)
    values.update(impl=impl, num_seeds=seeds, seed=args.seed, total_steps=args.total_steps,
                  log_every=args.chunk_steps, eval_every=args.eval_every, eval_episodes=args.eval_episodes)
    given = dict(num_envs=args.train_envs, learning_starts=args.learning_starts, batch_size=args.batch_size,
                 episode_length=args.episode_length, hidden_sizes=tuple(args.hidden) if args.hidden else None)
    values.update({k: v for k, v in given.items() if v is not None})
    if args.set_file:
        with open(args.set_file) as f:
            values.update(parse_sets(f"{k}={json.dumps(v)}" for k, v in json.load(f).items()))
    values.update(parse_sets(args.set))
    try:
        return TrainConfig(**values)
    except TypeError as e:
        raise ConfigError(f"--set: {e}") from None


def run_jaxsac(args, impl: str, seeds: int, on_chunk=None) -> dict:
    """One jaxsac run of `seeds` vmapped agents (x `--members`): bench_train's, on the
    Playground env. Its row's `impl` is the physics (bench_train's names the arm, here `arm`)."""
    from jaxsac import envs, sweep
    from jaxsac.run import population

    cfg = jaxsac_config(args, impl, seeds)
    members = sweep.parse_members(args.members)
    head = {"arm": "jaxsac", "impl": impl, "env": args.env, "card": card_name(), "preset": args.preset,
            "label": args.label or args.preset, "eval_episodes": cfg.eval_episodes, "deterministic_eval": True,
            "startup_s": process_age()}
    partial = None if on_chunk is None else (lambda part: on_chunk({**part, **head}))
    with CompileClock() as clock, CacheLog() as cache:
        try:
            t0 = time.perf_counter()
            population.start_backend()  # as `driver.train` does: it starts while Playground imports
            overrides = {"naconmax": args.naconmax} if args.naconmax else None
            env = envs.make(cfg.env, impl=cfg.impl, episode_length=cfg.episode_length, config_overrides=overrides)
            env_s = time.perf_counter() - t0
            row = bench_train.run_jaxsac(argparse.Namespace(), seeds, on_chunk=partial, cfg=cfg, members=members,
                                         env=env)
        except ConfigError:
            raise
        except ValueError as e:
            raise ConfigError(" ".join(str(e).split())) from None
    row["setup_s"] += env_s  # bench_train's setup starts after the env: the env's load is setup too
    row["train_wall_s"] += env_s
    row["total_s"] += env_s
    for point in row["eval_curve"]:
        point["train_wall_s"] += env_s
        point["wall_s"] += env_s
    return {
        **row, **head, "env_info": env_info(name=args.env), "compile_measured_s": clock.within(),
        # Env steps of all agents over the wall-clock without evaluations, compile included.
        "env_steps_per_s": row["env_steps"] * row["agents"] / row["train_wall_s"],
        "config": {k: getattr(cfg, k) for k in ("num_envs", "batch_size", "updates_per_iteration", "policy_delay",
                                                "policy_lr",
                                                "q_lr", "alpha_lr", "gamma", "tau", "hidden_sizes", "q_layer_norm",
                                                "normalize_obs", "buffer_size", "learning_starts", "log_every",
                                                "target_entropy_per_action", "log_std_param", "log_std_min",
                                                "matmul_dtype", "total_steps")},
        "naconmax": args.naconmax,
        # Per program: held by JAX's persistent cache or not, and its key there.
        "compile_cache": cache.programs,
    }


def process_age() -> float | None:
    """Seconds since this process started (imports included), for times "from the process start"."""
    try:
        import psutil
    except ImportError:
        return None
    return time.time() - psutil.Process().create_time()


# --- floor ---------------------------------------------------------------------------------------


def run_floor(args, impl: str, num_envs: int) -> dict:
    """Env steps/s of the env alone at num_envs, for each of `args.floor_variants`."""
    from mujoco_playground import wrapper

    from jaxsac import envs

    t0 = time.perf_counter()
    raw = load_env(args.env, impl)
    setup_s = time.perf_counter() - t0
    episode_length = args.episode_length or int(env_info(raw).get("episode_length", 1000))
    steps = args.floor_steps
    key = jax.random.key(0)
    keys = jax.random.split(key, num_envs)
    raw_keys = jax.random.key_data(keys)
    actions = jax.random.uniform(key, (steps, num_envs, raw.action_size), minval=-1, maxval=1)

    def scan(step):
        return lambda states, actions: jax.lax.scan(lambda s, a: (step(s, a), None), states, actions)[0]

    def variant(name):
        if name == "raw":
            return scan(jax.vmap(raw.step)), jax.jit(jax.vmap(raw.reset))(raw_keys)
        if name == "brax_wrapped":
            wrapped = wrapper.wrap_for_brax_training(raw, episode_length=episode_length, action_repeat=1)
            return scan(wrapped.step), jax.jit(wrapped.reset)(raw_keys)
        ours = envs.make(args.env, impl=impl, episode_length=episode_length)
        return scan(lambda s, a: ours.step_batch(s, a)[0]), jax.jit(jax.vmap(ours.reset))(keys)

    row = {"arm": "floor", "impl": impl, "env": args.env, "num_envs": num_envs, "card": card_name(),
           "floor_steps": steps, "setup_s": setup_s, "env_info": env_info(raw)}
    for name in args.floor_variants:
        with CompileClock() as clock, playground.quiet():
            t = time.perf_counter()
            fn, states = variant(name)
            jax.block_until_ready(states)
            reset_s = time.perf_counter() - t  # building the variant and its jitted reset, compile included
            f = jax.jit(fn)
            t = time.perf_counter()
            jax.block_until_ready(f(states, actions))
            first = time.perf_counter() - t
            times = []
            for _ in range(args.floor_repeats):
                t = time.perf_counter()
                jax.block_until_ready(f(states, actions))
                times.append(time.perf_counter() - t)
        median = statistics.median(times)
        sps = steps * num_envs / median
        row[name] = {"env_steps_per_s": sps, "ms_per_step": 1e3 * median / steps, "reset_s": reset_s, "first_call_s": first,
                     "compile_s": first - median, "compile_measured_s": clock.within(), "times_s": times,
                     "seconds_for_total_steps": args.total_steps / sps}
        print("floor", impl, num_envs, name, f"{sps:,.0f} env steps/s", f"compile {first - median:.1f}s", flush=True)
    if args.random_return:
        row["random_return"] = random_return(args.env, impl, num_envs, episode_length)
        print("floor", impl, num_envs, "random-policy return", round(row["random_return"]["mean"], 2), flush=True)
    return row


def random_return(name: str, impl: str, episodes: int, episode_length: int) -> dict:
    """The return of uniformly random actions in [-1, 1] over `episodes` whole episodes (the
    "random policy" the time-to-return table compares Brax's return with)."""
    from jaxsac import envs

    env = envs.make(name, impl=impl, episode_length=episode_length)

    @jax.jit
    def rollout(key):
        key_reset, key_act = jax.random.split(key)
        states = jax.vmap(env.reset)(jax.random.split(key_reset, episodes))

        def body(carry, key):
            states, returns, alive = carry
            action = jax.random.uniform(key, (episodes, env.action_size), minval=-1.0, maxval=1.0)
            states, step = env.advance_batch(states, action)
            return (states, returns + alive * step.reward, alive * (1.0 - step.done)), None

        ones = jnp.ones((episodes,), jnp.float32)
        (_, returns, _), _ = jax.lax.scan(body, (states, 0.0 * ones, ones), jax.random.split(key_act, env.episode_length))
        return returns

    with playground.quiet():
        returns = np.asarray(rollout(jax.random.key(0)), np.float64)
    return {"mean": float(returns.mean()), "std": float(returns.std()), "episodes": episodes}


# --- the run -------------------------------------------------------------------------------------


def run_all(args, on_row=None) -> list[dict]:
    """For each impl: the floor at every num_envs, jaxsac at every seed count, Brax's seeds.
    `on_row(rows)` after every finished row, and with a partial row last after every jaxsac
    chunk and Brax evaluation."""
    rows = []
    done = on_row or (lambda rows: None)
    partial = lambda part: done([*rows, part])  # noqa: E731
    for impl in args.physics:
        if "floor" in args.arm:
            for num_envs in args.num_envs:
                rows.append(run_floor(args, impl, num_envs))
                done(rows)
        if "jaxsac" in args.arm:
            for seeds in args.num_seeds:
                rows.append(run_jaxsac(args, impl, seeds, on_chunk=partial))
                print(brief(rows[-1]), flush=True)
                done(rows)
        if "brax" in args.arm:
            for seed in args.brax_seeds:
                rows.append(run_brax(args, impl, seed, on_eval=partial))
                print(brief(rows[-1]), flush=True)
                done(rows)
    return rows


def brief(row: dict) -> dict:
    keys = ("arm", "impl", "seeds", "seed", "env_steps", "setup_s", "compile_s", "compile_measured_s", "total_s",
            "eval_s", "train_wall_s", "env_steps_per_s", "train_env_steps_per_s_per_agent", "eval_return_mean")
    return {k: row[k] for k in keys if k in row}


# --- headline numbers ----------------------------------------------------------------------------


def load_results(paths: list[str], one_card=None) -> tuple[list[tuple[str, dict]], str | None]:
    """((path, payload) of each bench_playground result file, their one card). `one_card(payload)`
    picks the files that must share a card (default: all); the card returned is theirs."""
    payloads = []
    for path in paths:
        try:
            with open(path) as f:
                payload = json.load(f)
        except (OSError, ValueError) as e:
            raise ConfigError(f"{path}: {e}") from None
        if not isinstance(payload, dict) or payload.get("benchmark") != "playground":
            raise ConfigError(f"{path} is not a bench_playground result")
        payloads.append((path, payload))
    cards = {payload["environment"]["card"] for _, payload in payloads if one_card is None or one_card(payload)}
    if len(cards) > 1:
        which = "the files" if one_card is None else "the files with timed runs"
        raise ConfigError(f"{which} come from different cards: {', '.join(sorted(cards))}")
    return payloads, (cards.pop() if cards else None)


def _timed(row: dict, concurrent: bool) -> bool:
    """A run whose evaluations time it: alone on its card, evaluated along the way."""
    return not concurrent and len(row.get("eval_curve") or []) > 2


def summarize(paths: list[str]) -> dict:
    """The `playground_` headline numbers of these result files (finished rows only)."""
    payloads, card = load_results(paths)
    rows = [r for _, payload in payloads for r in payload["rows"] if not r.get("partial")]
    out = {"playground_card": card}
    for env, impl in sorted({(r["env"], r["impl"]) for r in rows}):
        p = f"playground_{env.lower()}_{impl}_"
        mine = [r for r in rows if r["env"] == env and r["impl"] == impl]
        for floor in (r for r in mine if r["arm"] == "floor" and "raw" in r):
            out[f"{p}floor_{floor['num_envs']}envs_env_steps_per_s"] = round(floor["raw"]["env_steps_per_s"], 1)
        jax_rows = [r for r in mine if r["arm"] == "jaxsac"]
        brax_rows = [r for r in mine if r["arm"] == "brax"]
        if jax_rows:
            js = max(jax_rows, key=lambda r: r["seeds"])
            out.update({f"{p}jaxsac_seeds": js["seeds"], f"{p}jaxsac_final_return": round(js["eval_return_mean"], 1),
                        f"{p}jaxsac_wall_s": round(js["total_s"], 1),
                        f"{p}jaxsac_train_wall_s": round(js["train_wall_s"], 1),
                        f"{p}jaxsac_compile_s": round(js["compile_s"], 1),
                        f"{p}jaxsac_env_steps_per_s": round(js["env_steps_per_s"], 1)})
        if brax_rows:
            def mean(key):
                return float(np.mean([r[key] for r in brax_rows]))

            out.update({f"{p}brax_seeds": len(brax_rows), f"{p}brax_final_return": round(mean("eval_return_mean"), 1),
                        f"{p}brax_wall_s": round(mean("total_s"), 1),
                        f"{p}brax_train_wall_s": round(mean("train_wall_s"), 1),
                        f"{p}brax_compile_measured_s": round(mean("compile_measured_s"), 1),
                        f"{p}brax_env_steps_per_s": round(mean("env_steps_per_s"), 1)})
            if jax_rows:
                out[f"{p}speedup_vs_brax"] = round(mean("train_wall_s") * js["seeds"] / js["train_wall_s"], 3)
    return out


def ttr_table(paths: list[str]) -> dict:
    """Time to return per env and physics: R = the mean final return of the files' Brax rows (one
    seed each); a row's time to R = its `startup_s` (the process start to the run's start) plus the
    `train_wall_s` of its first evaluation at or above R (evaluations' seconds left out on both
    sides). A jaxsac row's seeds share one wall-clock: it reaches R where the mean over its seeds
    first does (each seed's own crossing beside it). Rows run beside others (`--concurrent`) and
    Brax rows evaluated only at the start and end give R, not times. Speed-ups are Brax's mean
    time to R (over its timed seeds that reached R) over each jaxsac row's; where none reached R,
    `speedup_vs_brax_lower_bound` is their shortest whole run over the jaxsac row's time.

    Times compare only on one card: the files with timed runs must share one (`card`). Files that
    give R alone may come from any (`r_cards`), as R is a return. A timed Brax run stopped before
    its end (a `partial` row, a time limit) gives no R; it gives its time to R where it got there,
    else its last evaluation's time as a lower bound, as a whole run that never got there does.
    Brax's timed runs of one env must agree on `warp_messages` (rows before that field printed
    Warp's messages): printing costs a run its wall-clock, so the two kinds do not mix.

    Per env, `labels` gives each jaxsac label's mean time to R over its timed rows (one process
    each, as separate seeds run) and Brax's mean over that: None where one of them never reached R
    (with `speedup_vs_brax_lower_bound` where only Brax never did). `median_speedup_vs_brax` is,
    per label, the median of those over the envs that have one; where some envs have a lower bound
    alone, `median_speedup_vs_brax_lower_bound` takes it in their place: the median of lower
    bounds bounds the median from below."""
    def has_timed(payload):
        concurrent = bool((payload.get("args") or {}).get("concurrent"))
        return any(_timed(r, concurrent) for r in payload["rows"])

    payloads, card = load_results(paths, one_card=has_timed)
    rows, dates = [], {str(payload["environment"].get("date", ""))[:10] for _, payload in payloads}
    # The timed files share `card`: any other card is an R-only file's.
    r_cards = {payload["environment"]["card"] for _, payload in payloads} - {card}
    for path, payload in payloads:
        args = payload.get("args") or {}
        concurrent = bool(args.get("concurrent"))
        # A jaxsac row's first seed is its file's --seed. Of the partial rows only Brax's timed ones
        # count (for times, not R).
        rows += [dict(r, concurrent=concurrent, file=path, seed=r.get("seed", args.get("seed"))) for r in payload["rows"]
                 if r["arm"] in ("jaxsac", "brax") and len(r.get("members") or [{}]) == 1
                 and (not r.get("partial") or (r["arm"] == "brax" and _timed(r, concurrent)))]
    table = {"card": card, "r_cards": sorted(r_cards), "dates": sorted(d for d in dates if d), "envs": {}}
    for env, impl in sorted({(r["env"], r["impl"]) for r in rows}):
        mine = [r for r in rows if r["env"] == env and r["impl"] == impl]
        brax = [r for r in mine if r["arm"] == "brax" and not r.get("partial")]
        entry = {"brax_final_returns": [r["eval_return_mean"] for r in brax], "rows": []}
        if not brax:
            table["envs"][f"{env}/{impl}"] = entry
            continue
        target = float(np.mean(entry["brax_final_returns"]))
        entry["R"] = target
        for r in mine:
            timed = _timed(r, r["concurrent"])
            key = "eval_return" if r["arm"] == "brax" else "eval_return_mean"
            hit = first_crossing(r["eval_curve"], lambda point: point.get(key), target) if timed else None
            startup = r.get("startup_s") or 0.0
            partial = bool(r.get("partial"))
            # A partial row's run ends at its last evaluation.
            last = r["eval_curve"][-1] if partial else r
            # Brax's Warp rows from before `--brax-warp-messages` printed them.
            messages = r.get("warp_messages", "printed") if r["arm"] == "brax" and impl == "warp" else None
            out = {"label": r.get("label", r["arm"]), "arm": r["arm"], "seeds": r.get("seeds", 1),
                   "warp_messages": messages,
                   "seed": r.get("seed"), "timed": timed, "partial": partial,
                   "final_return": None if partial else r["eval_return_mean"],
                   "env_steps": last["env_steps"], "startup_s": r.get("startup_s"), "setup_s": r.get("setup_s"),
                   "compile_s": r.get("compile_s"), "train_wall_s": last["train_wall_s"],
                   "ttr_s": None if hit is None else startup + hit["train_wall_s"],
                   "ttr_env_steps": None if hit is None else hit["env_steps"],
                   # Never reaching R in a timed run: its whole run (from the process start) is a lower bound.
                   "ttr_lower_bound_s": startup + last["train_wall_s"] if timed and hit is None else None}
            if r["arm"] == "jaxsac" and timed:
                out["seed_ttr_s"] = []
                for k in range(len(r["eval_curve"][0]["eval_returns"])):
                    seed_hit = next((p for p in r["eval_curve"] if p["eval_returns"][k] >= target), None)
                    out["seed_ttr_s"].append(None if seed_hit is None else startup + seed_hit["train_wall_s"])
            entry["rows"].append(out)
        reached = [o["ttr_s"] for o in entry["rows"] if o["arm"] == "brax" and o["ttr_s"] is not None]
        timed_brax = [o for o in entry["rows"] if o["arm"] == "brax" and o["timed"]]
        kinds = sorted({o["warp_messages"] for o in timed_brax if o["warp_messages"]})
        if len(kinds) > 1:
            raise ConfigError(f"{env}/{impl}: Brax's timed runs differ in Warp's messages ({', '.join(kinds)}); "
                              "give the files of one kind")
        entry["brax_warp_messages"] = kinds[0] if kinds else None
        entry["brax_ttr_s"] = float(np.mean(reached)) if reached else None
        entry["brax_timed_seeds"], entry["brax_timed_reached"] = len(timed_brax), len(reached)
        # Where no timed Brax seed reached R, their shortest whole run bounds the speed-up from below.
        bound = min(o["ttr_lower_bound_s"] for o in timed_brax) if timed_brax and not reached else None
        entry["brax_ttr_lower_bound_s"] = bound
        for o in entry["rows"]:
            if o["arm"] == "jaxsac" and entry["brax_ttr_s"] and o["ttr_s"]:
                o["speedup_vs_brax"] = entry["brax_ttr_s"] / o["ttr_s"]
            elif o["arm"] == "jaxsac" and o["ttr_s"] and bound:
                o["speedup_vs_brax_lower_bound"] = bound / o["ttr_s"]
        entry["labels"] = {}
        for label in sorted({o["label"] for o in entry["rows"] if o["arm"] == "jaxsac" and o["timed"]}):
            times = [o["ttr_s"] for o in entry["rows"] if o["arm"] == "jaxsac" and o["timed"] and o["label"] == label]
            mean = float(np.mean(times)) if None not in times else None
            summary = entry["labels"][label] = {
                "rows": len(times), "mean_ttr_s": mean,
                "speedup_vs_brax": entry["brax_ttr_s"] / mean if mean and entry["brax_ttr_s"] else None}
            if mean and bound:
                summary["speedup_vs_brax_lower_bound"] = bound / mean
        table["envs"][f"{env}/{impl}"] = entry
    # Per label: (env, speed-up or its lower bound, whether a bound), over the envs that have either.
    per_label: dict[str, list] = {}
    for name, entry in table["envs"].items():
        for label, summary in entry.get("labels", {}).items():
            exact, bound = summary["speedup_vs_brax"], summary.get("speedup_vs_brax_lower_bound")
            if exact is not None or bound is not None:
                per_label.setdefault(label, []).append((name, bound if exact is None else exact, exact is None))
    table["median_speedup_vs_brax"], table["median_speedup_vs_brax_lower_bound"] = {}, {}
    for label, items in sorted(per_label.items()):
        exact = [(n, x) for n, x, b in items if not b]
        if exact:
            table["median_speedup_vs_brax"][label] = {"median": float(np.median([x for _, x in exact])),
                                                      "envs": [n for n, _ in exact]}
        if len(exact) < len(items):
            table["median_speedup_vs_brax_lower_bound"][label] = {
                "lower_bound": float(np.median([x for _, x, _ in items])), "envs": [n for n, _, _ in items],
                "bounded_envs": [n for n, _, b in items if b]}
    return table


def ttr_markdown(table: dict) -> str:
    r_cards = f" (R also from: {', '.join(table['r_cards'])})" if table.get("r_cards") else ""
    lines = [f"Card: {table['card']}{r_cards}; {', '.join(table['dates'])}", "",
             "| env, physics | R (Brax, seeds) | side | seeds | time to R (s) | env steps to R | speed-up | "
             "final return | env steps | setup s | compile s |", "|---|---|---|---|---|---|---|---|---|---|---|"]

    def f(x, digits=1):
        return "-" if x is None else f"{x:,.{digits}f}"

    for name, entry in table["envs"].items():
        if "R" not in entry:
            continue
        r = f"{entry['R']:.1f} ({len(entry['brax_final_returns'])})"
        for o in sorted(entry["rows"], key=lambda o: (o["arm"] != "brax", o["label"])):
            if not o["timed"]:
                continue
            side = o["label"] + (", Warp printing" if o.get("warp_messages") == "printed" else "")
            ttr = f(o["ttr_s"]) if o["ttr_s"] is not None else f"> {f(o['ttr_lower_bound_s'])}"
            speedup = (f"> {f(o['speedup_vs_brax_lower_bound'], 2)}" if "speedup_vs_brax_lower_bound" in o
                       else f(o.get("speedup_vs_brax"), 2))
            seed, n = o.get("seed"), o["seeds"]
            seeds = str(n) if seed is None else str(seed) if n == 1 else f"{seed}-{seed + n - 1}"
            seeds += " (stopped)" if o.get("partial") else ""
            lines.append(f"| {name} | {r} | {side} | {seeds} | {ttr} | {f(o['ttr_env_steps'], 0)} | "
                         f"{speedup} | {f(o['final_return'])} | {f(o['env_steps'], 0)} | "
                         f"{f(o['setup_s'])} | {f(o['compile_s'])} |")
    lines += ["", "| env, physics | side | runs | mean time to R (s) | Brax's mean (s) | speed-up |",
              "|---|---|---|---|---|---|"]
    for name, entry in table["envs"].items():
        for label, summary in entry.get("labels", {}).items():
            speedup = (f"> {f(summary['speedup_vs_brax_lower_bound'], 2)}" if "speedup_vs_brax_lower_bound" in summary
                       else f(summary["speedup_vs_brax"], 2))
            bound = entry.get("brax_ttr_lower_bound_s")
            brax = f"> {f(bound)}" if bound else f(entry.get("brax_ttr_s"))
            lines.append(f"| {name} | {label} | {summary['rows']} | {f(summary['mean_ttr_s'])} | {brax} | {speedup} |")
    for label, median in table.get("median_speedup_vs_brax", {}).items():
        lines.append(f"\nMedian speed-up of {label} over {len(median['envs'])} envs: {median['median']:.2f}")
    for label, median in table.get("median_speedup_vs_brax_lower_bound", {}).items():
        lines.append(f"\nMedian speed-up of {label} over {len(median['envs'])} envs, with lower bounds for "
                     f"{', '.join(median['bounded_envs'])}: > {median['lower_bound']:.2f}")
    return "\n".join(lines)


def parser(add_help: bool = True) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], add_help=add_help)
    p.add_argument("--arm", nargs="+", default=["jaxsac", "brax"], choices=["floor", "jaxsac", "brax"])
    p.add_argument("--physics", nargs="+", default=["jax"], choices=list(playground.IMPLS),
                   help="Playground's impl: jax (MJX-JAX) or warp (MuJoCo Warp, CUDA GPU only); each in turn")
    p.add_argument("--env", default="CheetahRun", help="a Playground DM Control Suite env")
    p.add_argument("--total-steps", type=int, default=1_000_000, help="env steps per run (per agent)")
    p.add_argument("--num-envs", type=int, nargs="+", default=[128, 1024, 4096], help="floor: envs per rollout")
    p.add_argument("--floor-steps", type=int, default=200, help="floor: env steps per timed rollout")
    p.add_argument("--floor-repeats", type=int, default=3, help="floor: timed rollouts after the first")
    p.add_argument("--floor-variants", nargs="+", default=list(FLOOR_VARIANTS), choices=FLOOR_VARIANTS)
    p.add_argument("--num-seeds", type=int, nargs="+", default=[3], help="jaxsac: agents vmapped in one run")
    p.add_argument("--brax-seeds", type=int, nargs="+", default=[0, 1, 2], help="Brax: one run each, in turn")
    p.add_argument("--seed", type=int, default=0, help="jaxsac: its first seed")
    p.add_argument("--eval-every", type=int, default=100_000, help="env steps between evaluations")
    p.add_argument("--eval-episodes", type=int, default=128, help="episodes per evaluation (Brax: num_eval_envs)")
    p.add_argument("--chunk-steps", type=int, default=20_480,
                   help="jaxsac: env steps per compiled chunk (160 iterations of 128 envs; evaluations fall on "
                   "chunk ends, 102,400 steps apart at the default --eval-every)")
    p.add_argument("--brax-warp-messages", default="quiet", choices=["quiet", "printed"],
                   help="Brax on Warp: MuJoCo Warp's overflow messages stopped, as jaxsac's env stops them (quiet), "
                   "or printed from its kernels as Playground leaves them (printed; rows before this option)")
    p.add_argument("--brax-stochastic-eval", action="store_true",
                   help="Brax: evaluate the stochastic policy, as Playground's own runs do (default: the mean action, "
                   "as jaxsac)")
    # Toy-run overrides for CPU proofs; left out, both arms take Playground's values.
    p.add_argument("--train-envs", type=int, default=None, help="training envs per agent (Playground: 128)")
    p.add_argument("--learning-starts", type=int, default=None, help="min replay size (Playground: 8192)")
    p.add_argument("--batch-size", type=int, default=None, help="Playground: 512")
    p.add_argument("--episode-length", type=int, default=None, help="Playground: the env's (1000)")
    p.add_argument("--hidden", type=int, nargs="+", default=None, help="hidden layer widths (Playground: 256 256)")
    p.add_argument("--allow-warp-on-cpu", action="store_true", help="let --physics warp run without a CUDA GPU")
    p.add_argument("--preset", default=PRESET, help="jaxsac: the preset its run starts from (playground-dmc, fast)")
    p.add_argument("--set", nargs="+", default=[], metavar="NAME=VALUE", help="jaxsac: config fields over the preset")
    p.add_argument("--set-file", default=None, help="jaxsac: a JSON object of config fields over the preset (before --set)")
    p.add_argument("--members", default=None, help="jaxsac: a sweep's members, a JSON list or file (as jaxsac sweep)")
    p.add_argument("--label", default=None, help="jaxsac: the row's name in tables (default: the preset)")
    p.add_argument("--naconmax", type=int, default=None, help="jaxsac: MuJoCo Warp's contact pool (the env config's)")
    p.add_argument("--random-return", action="store_true", help="floor: also the return of random actions")
    p.add_argument("--concurrent", action="store_true",
                   help="this process runs beside others on the GPU: its times are not comparable (R only)")
    p.add_argument("--table", nargs="+", default=None, metavar="FILE",
                   help="print the time-to-return table of these result files (R from their Brax rows) and exit")
    p.add_argument("--summarize", nargs="+", default=None, metavar="FILE",
                   help="print the playground_ headline numbers of these result files and exit")
    p.add_argument("--out", default=None)
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        if args.summarize:
            print(json.dumps(summarize(args.summarize), indent=2))
            return 0
        if args.table:
            table = ttr_table(args.table)
            print(ttr_markdown(table))
            write_json(args.out, {"benchmark": "playground_ttr", "files": args.table, **table})
            return 0
        check_physics(args)
        info = environment()

        def save(rows: list[dict], complete: bool) -> str:
            table = markdown_table([r for r in rows if r["arm"] != "floor"],
                                   ["arm", "impl", "seeds", "seed", "env_steps", "setup_s", "compile_s",
                                    "compile_measured_s", "total_s", "eval_s", "train_wall_s", "env_steps_per_s",
                                    "train_env_steps_per_s_per_agent", "eval_return_mean"])
            write_json(args.out, {"benchmark": "playground", "environment": info, "args": vars(args),
                                  "complete": complete, "rows": rows, "table": table})
            return table

        rows = run_all(args, on_row=lambda rows: save(rows, complete=False))
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(save(rows, complete=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
