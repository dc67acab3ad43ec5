"""The `jaxsac` command: train, sweep, eval, plot and render.

    jaxsac train [--preset NAME] [--env ENV] [--algo v1|v2] [--out DIR] [flags...]
    jaxsac sweep --grid lr=1e-4,3e-4 [--num-seeds K] [--out DIR] [flags...]
    jaxsac train --resume RUN_DIR [--total-steps N]
    jaxsac eval RUN_DIR [--episodes N]
    jaxsac plot RUN_DIR... --out FILE.png
    jaxsac render RUN_DIR [--out FILE.html|FILE.gif]

Bad input ends with one line `jaxsac: error: ...` on stderr and exit status 2; a run whose
losses or parameters turn NaN/inf stops with exit status 1.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import os
import signal
import sys
import time
from typing import Annotated, Optional, Sequence

import tyro

from jaxsac import presets
from jaxsac.config import ALGOS, ConfigError, TrainConfig, unused_setting
from jaxsac.envs.pendulum import NAMES as PENDULUM_NAMES
from jaxsac.runlog import write_json

CONFIG_FILE = "config.json"
CHECKPOINT_DIR = "checkpoints"
CURVES_FILE = "curves.png"
EVAL_FILE = "eval.json"

# What a resumed run may change: none of these alter the training computation of the steps
# already taken (a larger total_steps only appends chunks).
RESUMABLE_CHANGES = ("total_steps", "checkpoint_every", "keep_checkpoints", "checkpoint_buffer")
LR_FIELDS = ("policy_lr", "q_lr", "v_lr", "alpha_lr")

USAGE = """\
usage: jaxsac {train,sweep,eval,plot,render} ...

Soft Actor-Critic (v1 and v2) in JAX.

commands:
  train    train agents into a run directory; jaxsac train --help lists every flag
  sweep    a hyperparameter grid x seeds in one program: jaxsac sweep --grid lr=1e-4,3e-4
  eval     evaluate a run's latest checkpoint: jaxsac eval RUN_DIR [--episodes N]
  plot     learning curves of runs: jaxsac plot RUN_DIR... --out FILE.png
  render   a deterministic episode: jaxsac render RUN_DIR [--out FILE.html|FILE.gif]
"""


class UsageError(Exception):
    """Bad input: printed as one line, exit status 2."""


class NonFiniteError(Exception):
    """A loss or parameter turned NaN/inf: printed as one line, exit status 1."""


class Aborted(Exception):
    """A second interrupt: printed as one line, exit status 130 (the shell's for SIGINT)."""


@dataclasses.dataclass(frozen=True)
class _RunOptions:
    preset: Optional[str] = None
    """Hyperparameters by name: pendulum-v1 (the default for Pendulum), pendulum-v2, v1-paper, v2-paper, brax-halfcheetah, playground-dmc; flags override it."""
    config: Optional[str] = None
    """Start from a saved config.json (e.g. to rerun a run); flags override it."""
    out: Optional[str] = None
    """Run directory to create (default runs/<env>-<algo>-<date>-<time>)."""
    resume: Optional[str] = None
    """Continue the run in this directory from its latest checkpoint (its config.json is used)."""
    lr: Optional[float] = None
    """Set every learning rate (policy, q, v, alpha) at once; a specific --*-lr flag still wins."""
    parallel_compile: bool = False
    """Compile the run's programs (init, chunk, evaluation) side by side in threads before the first chunk; it saves time only where free cores can compile them at once (none on a 2-core CPU)."""


@dataclasses.dataclass(frozen=True)
class TrainArgs(TrainConfig, _RunOptions):
    """Train SAC agents and write a run directory: config.json, metrics.jsonl, tb/, checkpoints/
    and curves.png. Ctrl-C finishes the current chunk, saves a checkpoint and exits."""

    algo: str = "v1"
    """SAC variant: v1 (soft V, twin Q, target V, fixed alpha) or v2 (twin Q, target Q, learned alpha)."""
    # Plain strings here, so a bad value gets the config's one-line error rather than tyro's box.
    log_std_param: str = "clip"
    """How the policy's std head becomes a std: clip (log-std = clamp(x); no gradient outside the bounds) or softplus (std = softplus(x) + exp(log_std_min), as Brax's SAC; a gradient for every x)."""

    def __post_init__(self) -> None:
        # Validation waits for `to_config`, once --lr has been applied.
        pass

    def to_config(self, argv: Sequence[str]) -> TrainConfig:
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(TrainConfig)}
        if self.lr is not None:
            if not self.lr > 0:
                raise ConfigError(f"lr must be > 0, got {self.lr}")
            for name in LR_FIELDS:
                if not _given(argv, name):
                    values[name] = self.lr
        return TrainConfig(**values)


_RunDir = Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR")]


@dataclasses.dataclass(frozen=True)
class EvalArgs:
    """Evaluate a run's checkpoint deterministically (actions tanh(mean)) and write the
    result as JSON (default RUN_DIR/eval.json)."""

    run_dir: _RunDir
    """The run directory."""
    episodes: int = 10
    """Evaluation episodes per seed."""
    step: Optional[int] = None
    """Env step of the checkpoint to evaluate (default: the latest)."""
    out: Optional[str] = None
    """Where to write the JSON result (default RUN_DIR/eval.json)."""


@dataclasses.dataclass(frozen=True)
class PlotArgs:
    """Plot eval return against env steps and against wall-clock time for one or more runs:
    mean over seeds with the min-max band, one color per run."""

    runs: Annotated[tuple[str, ...], tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR...")]
    """Run directories."""
    out: str = "curves.png"
    """PNG file to write."""
    labels: Optional[tuple[str, ...]] = None
    """Legend names, one per run (default: the directory names)."""
    title: Optional[str] = None
    """Figure title (default: the env and algorithm)."""


@dataclasses.dataclass(frozen=True)
class RenderArgs:
    """Render one deterministic episode of a trained policy: an HTML viewer for Brax envs, an
    animated GIF for Pendulum."""

    run_dir: _RunDir
    """The run directory."""
    out: Optional[str] = None
    """File to write (.html for Brax envs, .gif for Pendulum; default RUN_DIR/render.html or .gif)."""
    seed: int = 0
    """Which agent of the run, 0 .. num_seeds - 1 (agent k is the one trained with the run's --seed + k, as eval labels it)."""
    step: Optional[int] = None
    """Env step of the checkpoint to render (default: the latest)."""


# --------------------------------------------------------------------------------------------
# helpers


_BOX_EDGES = "╭╮╰╯│─ "


def parse_flags(cls, args: Sequence[str], prog: str, **kwargs):
    """`tyro.cli`, with its framed parse errors turned into one UsageError line.

    --help still prints in full and raises SystemExit(0)."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return tyro.cli(cls, args=list(args), prog=prog, **kwargs)
    except SystemExit as exit_:
        if not exit_.code:
            sys.stderr.write(err.getvalue())
            raise
        raise UsageError(_box_to_line(err.getvalue())) from None


def _box_to_line(text: str) -> str:
    """The first paragraph of a tyro error box, on one line (its title when it has none)."""
    title, words = "", []
    for line in text.splitlines():
        if line.lstrip().startswith("╭"):
            title = line.strip(_BOX_EDGES)
            continue
        body = line.strip(_BOX_EDGES)
        if not body or set(line.strip()) <= set(_BOX_EDGES):  # blank line or separator
            if words:
                break
            continue
        words.append(body)
    return " ".join(" ".join(words).split()) or title or "bad arguments; see --help"


def _given(argv: Sequence[str], name: str) -> bool:
    """Whether flag `name` appears on the command line (as --a-b, --a_b, or with =value)."""
    flags = {"--" + name.replace("_", "-"), "--" + name}
    return any(tok in flags or tok.split("=", 1)[0] in flags for tok in argv if tok.startswith("--"))


class _PreParser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message)


def _preparse(argv: Sequence[str]) -> argparse.Namespace:
    """The few flags that decide the defaults of all the others."""
    parser = _PreParser(add_help=False, allow_abbrev=False)
    for flag in ("--preset", "--config", "--env", "--algo", "--resume"):
        parser.add_argument(flag)
    known, _ = parser.parse_known_args(list(argv))
    return known


def _without(argv: Sequence[str], flag: str) -> list[str]:
    out, skip = [], False
    for tok in argv:
        if skip:
            skip = False
            continue
        if tok == flag:
            skip = True
            continue
        if tok.startswith(flag + "="):
            continue
        out.append(tok)
    return out


def config_to_json(cfg: TrainConfig) -> dict:
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}


def _config_values(path: str) -> dict:
    try:
        with open(path) as f:
            values = json.load(f)
    except FileNotFoundError:
        raise UsageError(f"{path} does not exist") from None
    except (OSError, ValueError) as error:
        raise UsageError(f"{path} is not a readable JSON config ({' '.join(str(error).split())})") from None
    if not isinstance(values, dict):
        raise UsageError(f"{path} is not a JSON object of config fields")
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise UsageError(f"{path}: unknown config field {unknown[0]!r}")
    if isinstance(values.get("hidden_sizes"), list):
        values["hidden_sizes"] = tuple(values["hidden_sizes"])
    return values


def load_config(path: str) -> TrainConfig:
    """The TrainConfig saved in a config.json (a run directory's, or a copy)."""
    values = _config_values(path)
    try:
        return TrainConfig(**values)
    except (ConfigError, TypeError, ValueError) as error:
        raise UsageError(f"{path}: {error}") from None


def load_run_config(run_dir: str) -> TrainConfig:
    if not os.path.isdir(run_dir):
        raise UsageError(f"run directory {run_dir} does not exist")
    path = os.path.join(run_dir, CONFIG_FILE)
    if not os.path.exists(path):
        raise UsageError(f"{run_dir} has no {CONFIG_FILE}; is it a jaxsac run directory?")
    return load_config(path)


def _check_out(out: str, run_dirs: Sequence[str]) -> None:
    """An output path may not be a directory, nor what a run keeps (its config, metrics,
    checkpoints, TensorBoard events or lock)."""
    from jaxsac.runlog import LOCK_FILE, METRICS_FILE, TB_DIR

    if os.path.isdir(out):
        raise UsageError(f"--out {out} is a directory; give a file path")
    target = os.path.realpath(out)
    for run_dir in run_dirs:
        for name in (CONFIG_FILE, METRICS_FILE, CHECKPOINT_DIR, TB_DIR, LOCK_FILE):
            kept = os.path.realpath(os.path.join(run_dir, name))
            if target == kept or target.startswith(kept + os.sep):
                raise UsageError(f"--out {out} would overwrite the {name} of {run_dir}; choose another path")


def _import_quietly() -> None:
    """Import the simulators up front: mujoco prints a notice to stdout when its optional warp
    backend is missing, which would otherwise land in the command's output."""
    with contextlib.redirect_stdout(io.StringIO()):
        import brax.envs  # noqa: F401


def _make_trainer(cfg: TrainConfig):
    from jaxsac.train import make_train

    if cfg.env in PENDULUM_NAMES and cfg.backend is not None:
        raise UsageError(f"--backend is for Brax envs; {cfg.env} has none (got {cfg.backend!r})")
    try:
        return make_train(cfg)
    except ValueError as error:  # unknown env / backend and other bad sizes
        raise UsageError(" ".join(str(error).split())) from None


def check_memory(trainer) -> int:
    """Refuse a run whose state (mostly the replay buffer) or evaluation cannot fit the device,
    before anything is compiled or allocated: lower bounds, exact for the state
    (`compile_within_memory` checks the programs). Returns the estimated state size in bytes."""
    import jax

    from jaxsac import memory
    from jaxsac.buffer import estimate_nbytes
    from jaxsac.checkpoint import abstract_state, nbytes

    abstract = abstract_state(trainer)
    buf = abstract.buffer
    example = jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape[2:], s.dtype), buf.data)
    seeds = trainer.config.num_seeds
    plural = "s" if seeds > 1 else ""
    buffer_bytes = estimate_nbytes(buf.capacity, example) * seeds
    total = nbytes(abstract)
    # The message names the larger part: the replay buffer, or everything else.
    if buffer_bytes >= total / 2:
        what = (f"the replay buffer ({buf.capacity:,} transitions x {seeds} seed{plural}) needs "
                f"{memory.fmt_bytes(buffer_bytes)}")
        hint = "lower --buffer-size, --total-steps or --num-seeds"
    else:
        what = (f"the networks, optimizer and env state ({seeds} seed{plural}) need "
                f"{memory.fmt_bytes(total - buffer_bytes)}")
        hint = "lower --hidden-sizes, --num-envs or --num-seeds"
    free, where = memory.available()
    memory.require(total, what, hint, (free, where))
    check_eval_memory(trainer, (free - total, f"{where} left for it"))
    return total


def check_eval_memory(trainer, limit: Optional[tuple[int, str]] = None, flag: str = "--eval-episodes") -> None:
    """Refuse an evaluation whose episodes (all run at once, every seed) cannot fit in `limit`
    (default: the device's free memory): their env states alone, a lower bound on what the
    evaluation holds."""
    import jax

    from jaxsac import memory
    from jaxsac.checkpoint import nbytes

    cfg = trainer.config
    episodes = nbytes(jax.eval_shape(trainer.env.reset, jax.random.key(0))) * cfg.eval_episodes * cfg.num_seeds
    memory.require(episodes, f"evaluating {cfg.eval_episodes:,} episodes at once x {cfg.num_seeds} "
                   f"seed{'s' if cfg.num_seeds > 1 else ''} needs at least {{needed}}", f"lower {flag}", limit)


def compile_within_memory(trainer, state_bytes: int, state=None, parallel: bool = False) -> None:
    """Compile the run's programs (`Trainer.precompile`: the run then finds them compiled) and
    refuse, in one line, a run that one of them cannot fit: while the chunk or the evaluation
    runs, the device holds the run's state and what XLA allocates for that program beside its
    arguments. `state_bytes`: the state's size, from `check_memory`, which gave the lower
    bounds before, without compiling. `state`: a resumed run's restored state, already on the
    device (None: the run creates it)."""
    from jaxsac import memory
    from jaxsac.runlog import compiling

    cfg = trainer.config
    with compiling(f"compiling SAC {cfg.algo} on {cfg.env}"):
        compiled = trainer.precompile(state, parallel=parallel)
    programs = {name: program for name, (program, _) in compiled.items()}
    # init's output is the state; the other programs run beside it.
    largest = memory.largest_need(programs, {name: 0 if name == "init" else state_bytes for name in programs})
    if largest is None:  # the backend reports no memory analysis: the lower bounds stand
        return
    name, need = largest
    seeds = f"{cfg.num_seeds} seed{'s' if cfg.num_seeds > 1 else ''}"
    if name == "eval":
        what = f"evaluating {cfg.eval_episodes:,} episodes at once x {seeds} needs {{needed}} with the run's state"
        hint = "lower --eval-episodes"
    else:
        what = f"training {cfg.num_envs:,} envs x {seeds} needs {{needed}} with the run's state"
        hint = "lower --buffer-size, --num-envs, --batch-size or --num-seeds"
    memory.require(need, what, hint, memory.available(held=0 if state is None else state_bytes))


def _default_run_dir(cfg: TrainConfig) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = os.path.join("runs", f"{cfg.env}-{cfg.algo}-{stamp}")
    path, n = base, 1
    while os.path.exists(path):
        n += 1
        path = f"{base}-{n}"
    return path


class _StopFlag:
    """SIGINT asks the run to stop after the current chunk; a second one aborts."""

    def __init__(self):
        self.requested = False

    def __call__(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(
            "\njaxsac: interrupted: finishing the current chunk and saving a checkpoint "
            "(interrupt again to quit without saving)",
            file=sys.stderr,
            flush=True,
        )


@contextlib.contextmanager
def stop_on_interrupt():
    """Within: a first SIGINT (Ctrl-C) sets the yielded flag's `requested`, for the run to stop
    after its current chunk; a second raises KeyboardInterrupt. Signals reach only the main
    thread, so elsewhere nothing is installed."""
    stop, previous, main_thread = _StopFlag(), signal.getsignal(signal.SIGINT), _in_main_thread()
    if main_thread:
        signal.signal(signal.SIGINT, stop)
    try:
        yield stop
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, previous)


def _finite_check_fn():
    import jax
    import jax.numpy as jnp

    def check(agent) -> dict:
        groups = {
            "policy parameters": agent.policy_params,
            "Q parameters": agent.q_params,
            "V parameters": agent.v_params,
            "target parameters": agent.target_params,
            "log alpha": agent.log_alpha,
        }
        out = {}
        for name, tree in groups.items():
            leaves = jax.tree.leaves(tree)
            if leaves:
                per_seed = [jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1) for x in leaves]
                out[name] = jnp.all(jnp.stack(per_seed), axis=0)
        return out

    return jax.jit(check)


# Metrics that are NaN by design (no episode ended in the chunk) or derived from checked ones.
_NAN_ALLOWED = ("episode_return", "episode_length", "episodes")


def _first_non_finite(row: dict) -> Optional[tuple[str, int, float]]:
    import numpy as np

    for name, values in row.items():
        if name in _NAN_ALLOWED or name.startswith("eval_") or name in ("env_steps", "grad_steps", "wall_time"):
            continue
        arr = np.asarray(values, np.float64).reshape(-1)
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            return name, int(bad[0]), float(arr[bad[0]])
    return None


# --------------------------------------------------------------------------------------------
# train


def _parse_train(argv: Sequence[str]) -> tuple[TrainConfig, TrainArgs]:
    """Flags -> (config, parsed args) for a new run (not --resume)."""
    pre = _preparse(argv)
    if pre.preset is not None and pre.config is not None:
        raise UsageError("--preset and --config cannot be combined")
    if pre.config is not None:
        load_config(pre.config)  # a bad value fails here, in one line, before flags are parsed
        values = _config_values(pre.config)
    elif pre.preset is not None:
        values = presets.resolve(pre.preset, pre.env)
    elif pre.env is None or pre.env in PENDULUM_NAMES:
        algo = pre.algo if pre.algo in ALGOS else "v1"
        values = presets.resolve(f"pendulum-{algo}", pre.env)
    else:
        values = {}
    default = TrainArgs(**values)
    args = parse_flags(TrainArgs, argv, default=default, prog="jaxsac train")
    return args.to_config(argv), args


def _train_command(argv: Sequence[str]) -> int:
    pre = _preparse(argv)
    if pre.resume is not None:
        return _resume_command(argv, pre)
    cfg, args = _parse_train(argv)
    _import_quietly()
    trainer = _make_trainer(cfg)
    state_bytes = check_memory(trainer)
    run_dir = args.out or _default_run_dir(cfg)
    if os.path.exists(run_dir) and (not os.path.isdir(run_dir) or os.listdir(run_dir)):
        raise UsageError(
            f"{run_dir} already exists and is not empty; continue it with --resume {run_dir} "
            "or choose another --out"
        )
    compile_within_memory(trainer, state_bytes, parallel=args.parallel_compile)
    from jaxsac import runlog

    os.makedirs(run_dir, exist_ok=True)
    with _locked(run_dir):
        if any(name != runlog.LOCK_FILE for name in os.listdir(run_dir)):  # another new run got here first
            raise UsageError(f"{run_dir} is being filled by another run; choose another --out")
        write_json(os.path.join(run_dir, CONFIG_FILE), config_to_json(cfg))
        if cfg.learning_starts >= trainer.total_steps:
            print(f"jaxsac: warning: learning_starts ({cfg.learning_starts:,}) is not below the run's "
                  f"{trainer.total_steps:,} env steps: it takes no gradient step", file=sys.stderr)
        for name in ("v_lr", "alpha_lr", "target_entropy", "target_entropy_per_action"):
            why = _given(argv, name) and unused_setting(cfg, name)
            if why:
                print(f"jaxsac: warning: --{name.replace('_', '-')} is ignored: {why}", file=sys.stderr)
        print(f"jaxsac: training SAC {cfg.algo} on {cfg.env} for {trainer.total_steps:,} env steps "
              f"x {cfg.num_seeds} seed{'s' if cfg.num_seeds > 1 else ''}; run directory {run_dir}",
              file=sys.stderr, flush=True)
        return _run(cfg, trainer, run_dir)


@contextlib.contextmanager
def _locked(run_dir: str):
    """Hold the run directory's lock; a one-line error when another process holds it."""
    from jaxsac.runlog import RunLock, RunLocked

    try:
        lock = RunLock(run_dir).acquire()
    except RunLocked as error:
        raise UsageError(str(error)) from None
    try:
        yield
    finally:
        lock.release()


def _resume_command(argv: Sequence[str], pre: argparse.Namespace) -> int:
    from jaxsac.checkpoint import CheckpointError, Checkpointer, abstract_state, set_aside

    run_dir = pre.resume
    saved = load_run_config(run_dir)
    if pre.preset is not None or pre.config is not None:
        raise UsageError("--resume continues with the run's own config.json; drop --preset/--config")
    rest = _without(argv, "--resume")
    default = TrainArgs(**config_to_json(saved))
    args = parse_flags(TrainArgs, rest, default=default, prog="jaxsac train")
    if args.out is not None and os.path.abspath(args.out) != os.path.abspath(run_dir):
        raise UsageError(f"--resume continues in {run_dir}; drop --out")
    cfg = args.to_config(rest)
    for f in dataclasses.fields(TrainConfig):
        given, old = getattr(cfg, f.name), getattr(saved, f.name)
        if given != old and f.name not in RESUMABLE_CHANGES:
            flag = "--" + f.name.replace("_", "-")
            if f.name in LR_FIELDS and args.lr is not None and not _given(rest, f.name):
                flag = "--lr"
            raise UsageError(
                f"{flag} {given} conflicts with the saved config of {run_dir} ({old}); a resumed run "
                f"may only change {', '.join('--' + n.replace('_', '-') for n in RESUMABLE_CHANGES)}"
            )
    if cfg.total_steps < saved.total_steps:
        raise UsageError(f"--total-steps can only grow on resume (saved {saved.total_steps}, given {cfg.total_steps})")
    _import_quietly()
    trainer = _make_trainer(cfg)
    state_bytes = check_memory(trainer)
    ckpt_dir = os.path.join(run_dir, CHECKPOINT_DIR)
    try:
        with Checkpointer(ckpt_dir, read_only=True) as reader:
            state, meta, damaged = reader.restore_latest_good(abstract_state(trainer))
    except CheckpointError as error:
        raise UsageError(f"cannot resume: {error}") from None
    step = int(meta["env_steps"])
    from jaxsac.runlog import METRICS_FILE, read_metrics, truncate_metrics

    if os.path.lexists(os.path.join(run_dir, METRICS_FILE)):
        try:
            read_metrics(run_dir)  # truncate_metrics below reads it again, under the lock
        except ValueError as error:
            raise UsageError(f"cannot resume: {error}") from None
    if step < trainer.total_steps:
        compile_within_memory(trainer, state_bytes, state, parallel=args.parallel_compile)
    # Everything is checked (reading changed nothing): from here on the run directory changes,
    # under its lock. A damaged newer checkpoint is renamed, not deleted, so that the run can
    # save that step again.
    with _locked(run_dir):
        for bad_step, error in damaged:
            kept = set_aside(os.path.join(ckpt_dir, str(bad_step)))
            print(f"jaxsac: warning: {error}; it is kept as {kept} and the run resumes from env step {step:,}",
                  file=sys.stderr, flush=True)
        if cfg != saved:
            write_json(os.path.join(run_dir, CONFIG_FILE), config_to_json(cfg))
        truncate_metrics(run_dir, step)
        if step >= trainer.total_steps:
            print(f"jaxsac: {run_dir} is already at env step {step:,} of {trainer.total_steps:,}; "
                  f"extend it with --resume {run_dir} --total-steps N", file=sys.stderr)
            return 0
        note = "" if meta["has_buffer"] else " (its checkpoint has no replay buffer: it refills from here)"
        print(f"jaxsac: resuming {run_dir} at env step {step:,} of {trainer.total_steps:,}{note}",
              file=sys.stderr, flush=True)
        return _run(cfg, trainer, run_dir, state=state, meta=meta)


def _run(cfg: TrainConfig, trainer, run_dir: str, state=None, meta: Optional[dict] = None) -> int:
    """Train (the programs are compiled already: `compile_within_memory`) with logging,
    checkpoints and Ctrl-C handling."""
    import numpy as np

    from jaxsac.checkpoint import Checkpointer
    from jaxsac.runlog import Progress, RunLogger, metrics_row
    from jaxsac.train import train

    ckpt_dir = os.path.join(run_dir, CHECKPOINT_DIR)
    resume_step = None if meta is None else int(meta["env_steps"])
    start_step = resume_step or 0
    wall_offset = 0.0 if meta is None else float(meta.get("wall_time", 0.0))
    checkpointer = Checkpointer(ckpt_dir, keep=cfg.keep_checkpoints, save_buffer=cfg.checkpoint_buffer)
    logger = RunLogger(run_dir, resume_step=resume_step)
    progress = Progress(trainer.total_steps, start_step, label=f"SAC {cfg.algo}")
    finite = _finite_check_fn()
    track = {"step": start_step, "wall": wall_offset, "saved": resume_step}

    def on_chunk(state, row):
        step = int(row["env_steps"][0])
        wall = wall_offset + float(row["wall_time"])
        bad = _first_non_finite(row)
        if bad is not None:
            name, seed, value = bad
            bad = (f"{name} is {value}", seed)
        else:
            for name, ok in finite(state.agent).items():
                ok = np.asarray(ok)
                if not ok.all():
                    bad = (f"{name}: not finite", int(np.flatnonzero(~ok)[0]))
                    break
        if bad is not None:
            what, seed = bad
            last = track["saved"]
            kept = (f"the last good checkpoint (env step {last:,}) is kept in {ckpt_dir}" if last is not None
                    else "no checkpoint had been saved yet")
            raise NonFiniteError(f"{what} at env step {step:,} (seed {seed}); the run stopped without saving it and {kept}")
        sps = (step - track["step"]) / max(wall - track["wall"], 1e-9)
        track["step"], track["wall"] = step, wall
        out = metrics_row(row, wall_time=wall, steps_per_second=sps)
        logger.write(out)
        progress.update(out)
        if step // cfg.checkpoint_every > (track["saved"] or 0) // cfg.checkpoint_every:
            checkpointer.save(state, {"wall_time": wall})
            track["saved"] = step

    with stop_on_interrupt() as stop:
        try:
            result = train(cfg, trainer=trainer, state=state, state_callback=on_chunk,
                           should_stop=lambda: stop.requested)
            step = int(np.asarray(result.state.env_steps).reshape(-1)[0])
            if track["saved"] != step:
                checkpointer.save(result.state, {"wall_time": track["wall"]})
                track["saved"] = step
        except NonFiniteError:
            progress.close()
            _write_curves(run_dir)
            raise
        except KeyboardInterrupt:
            last = track["saved"]
            where = f"the last checkpoint is at env step {last:,}" if last is not None else "no checkpoint was saved"
            raise Aborted(f"interrupted again: quit without saving; {where}") from None
        finally:
            progress.close()
            logger.close()
            checkpointer.close()
    _write_curves(run_dir)
    if result.stopped or stop.requested:
        print(f"jaxsac: stopped at env step {step:,}; checkpoint saved. Resume with: "
              f"jaxsac train --resume {run_dir}", file=sys.stderr, flush=True)
        return 0
    final = result.final_eval
    summary = ""
    if final is not None:
        means = np.asarray(final["eval_return_mean"], np.float64)
        summary = f"; eval return {means.mean():.1f}" + (
            f" (mean over {len(means)} seeds, min {means.min():.1f}, max {means.max():.1f})" if len(means) > 1 else "")
    print(f"jaxsac: done: {step:,} env steps{summary}; run directory {run_dir}", flush=True)
    return 0


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _write_curves(run_dir: str) -> None:
    from jaxsac.plotting import plot_runs

    try:
        plot_runs([run_dir], os.path.join(run_dir, CURVES_FILE))
    except ValueError as error:
        print(f"jaxsac: no {CURVES_FILE}: {error}", file=sys.stderr)


# --------------------------------------------------------------------------------------------
# eval, plot, render


def _restore_for_inference(run_dir: str, step: Optional[int], cfg: TrainConfig, flag: str = "--eval-episodes"):
    from jaxsac.checkpoint import CheckpointError, Checkpointer, DamagedCheckpoint, abstract_state

    _import_quietly()
    trainer = _make_trainer(cfg)
    check_eval_memory(trainer, flag=flag)
    try:
        with Checkpointer(os.path.join(run_dir, CHECKPOINT_DIR), read_only=True) as reader:
            try:
                state, meta = reader.restore(abstract_state(trainer), step, with_buffer=False)
            except DamagedCheckpoint as error:
                failed = step if step is not None else reader.latest_step()
                older = [s for s in reader.steps() if s < failed]
                hint = f"; older checkpoints: {', '.join(map(str, older))} (choose one with --step)" if older else ""
                raise UsageError(f"{error}{hint}") from None
    except CheckpointError as error:
        raise UsageError(str(error)) from None
    return trainer, state, meta


def _eval_command(argv: Sequence[str]) -> int:
    import jax
    import numpy as np

    from jaxsac import memory

    args = parse_flags(EvalArgs, argv, prog="jaxsac eval")
    if args.episodes < 1:
        raise UsageError(f"--episodes must be > 0, got {args.episodes}")
    out = args.out or os.path.join(args.run_dir, EVAL_FILE)
    _check_out(out, [args.run_dir])
    cfg = load_run_config(args.run_dir).replace(eval_episodes=args.episodes)
    trainer, state, meta = _restore_for_inference(args.run_dir, args.step, cfg, flag="--episodes")
    evaluate = jax.jit(jax.vmap(trainer.evaluate)).lower(state).compile()
    extra = memory.beyond_arguments(evaluate)  # the restored state is on the device already
    if extra is not None:
        seeds = f"{cfg.num_seeds} seed{'s' if cfg.num_seeds > 1 else ''}"
        memory.require(extra, f"evaluating {args.episodes:,} episodes at once x {seeds} needs {{needed}} "
                       "beside the run's parameters", "lower --episodes")
    result = jax.device_get(evaluate(state))
    means = np.asarray(result["eval_return_mean"], np.float64)
    stds = np.asarray(result["eval_return_std"], np.float64)
    report = {
        "env_steps": int(meta["env_steps"]),
        "episodes_per_seed": args.episodes,
        "eval_return_mean": means.tolist(),
        "eval_return_std": stds.tolist(),
        "eval_returns": np.asarray(result["eval_returns"], np.float64).tolist(),
        "mean_over_seeds": float(means.mean()),
    }
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    write_json(out, report)
    per_seed = ", ".join(f"seed {cfg.seed + k}: {m:.1f} ± {s:.1f}" for k, (m, s) in enumerate(zip(means, stds)))
    print(f"eval at env step {report['env_steps']:,} over {args.episodes} episodes per seed: "
          f"mean {means.mean():.1f} ({per_seed}); written to {out}")
    return 0


def _plot_command(argv: Sequence[str]) -> int:
    from jaxsac.plotting import plot_runs

    args = parse_flags(PlotArgs, argv, prog="jaxsac plot")
    _check_out(args.out, args.runs)
    try:
        out = plot_runs(list(args.runs), args.out, labels=args.labels, title=args.title)
    except ValueError as error:
        raise UsageError(str(error)) from None
    print(f"plot of {len(args.runs)} run{'s' if len(args.runs) > 1 else ''} written to {out}")
    return 0


def _render_command(argv: Sequence[str]) -> int:
    from jaxsac.envs import BraxEnv
    from jaxsac.render import render_state

    args = parse_flags(RenderArgs, argv, prog="jaxsac render")
    cfg = load_run_config(args.run_dir)
    if not 0 <= args.seed < cfg.num_seeds:
        raise UsageError(f"--seed must be in 0 .. {cfg.num_seeds - 1}, got {args.seed}")
    trainer, state, meta = _restore_for_inference(args.run_dir, args.step, cfg)
    ext = ".html" if isinstance(trainer.env.raw, BraxEnv) else ".gif"
    out = args.out or os.path.join(args.run_dir, "render" + ext)
    _check_out(out, [args.run_dir])
    try:
        path, ret = render_state(trainer, state, out, seed=args.seed)
    except ValueError as error:
        raise UsageError(str(error)) from None
    print(f"rendered a deterministic episode of agent {args.seed} (seed {cfg.seed + args.seed}) "
          f"at env step {int(meta['env_steps']):,} (return {ret:.1f}) to {path}")
    return 0


def _sweep_command(argv: Sequence[str]) -> int:
    from jaxsac.sweep import main as sweep_main

    return sweep_main(list(argv))


COMMANDS = {
    "train": _train_command,
    "sweep": _sweep_command,
    "eval": _eval_command,
    "plot": _plot_command,
    "render": _render_command,
}


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the `jaxsac` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE, end="", file=sys.stdout if argv else sys.stderr)
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    try:
        if command not in COMMANDS:
            raise UsageError(f"unknown command {command!r}; choose one of {', '.join(COMMANDS)}")
        return COMMANDS[command](rest)
    except (UsageError, ConfigError) as error:
        print(f"jaxsac: error: {error}", file=sys.stderr)
        return 2
    except NonFiniteError as error:
        print(f"jaxsac: error: {error}", file=sys.stderr)
        return 1
    except Aborted as error:
        print(f"jaxsac: {error}", file=sys.stderr)
        return 130
    except SystemExit as exit_:  # tyro ends --help and its own parse errors this way
        code = exit_.code
        return code if isinstance(code, int) else (0 if code is None else 2)
    except KeyboardInterrupt:  # before a run installed its own handler, e.g. while importing
        print("jaxsac: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into e.g. `head`, which stopped reading
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except OSError as error:  # e.g. an --out that is read-only, or a file where a directory must be
        where = f" ({error.filename})" if error.filename else ""
        print(f"jaxsac: error: {error.strerror or error}{where}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    # `python -m jaxsac.cli` runs this file as __main__; the importable module is the one whose
    # dataclasses tyro resolves annotations against.
    from jaxsac.cli import main as _main

    sys.exit(_main())
