"""The `jaxsac` command: train, sweep, eval, plot and render, each a tyro dataclass whose field
docstrings are its --help. Bad input: one line `jaxsac: error: ...`, exit 2; NaN/inf: exit 1; a
file that cannot be written (no space, read-only, permission denied): exit 74."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import os
import re
import signal
import sys
import threading
import time
import warnings
from typing import Annotated, Optional, Sequence

import tyro

from jaxsac import presets
from jaxsac.agents import registry
from jaxsac.config import ConfigError, TrainConfig
from jaxsac.envs.pendulum import NAMES as PENDULUM_NAMES

USAGE = """\
usage: jaxsac {{train,sweep,eval,plot,render}} ... [--plugin MODULE]

Soft Actor-Critic in JAX; agents (--algo): {algos}.

commands:
  train    train agents into a run directory; jaxsac train --help lists every flag
  sweep    a hyperparameter grid x seeds in one program: jaxsac sweep --grid lr=1e-4,3e-4
  eval     evaluate a run's checkpoint: jaxsac eval RUN_DIR [--episodes N] [--member M --seed K]
  plot     learning curves of runs (a curve per sweep member): jaxsac plot RUN_DIR... --out FILE.png
  render   a deterministic episode: jaxsac render RUN_DIR [--out FILE.html|FILE.gif]

Variants of other packages load by their entry points (group jaxsac.agents); modules not
installed load with --plugin MODULE (any command) or JAXSAC_PLUGINS=mod1,mod2.
"""


# JAX's persistent compilation cache: "off", or the directory (default: the user's cache directory).
CACHE_VARIABLE = "JAXSAC_COMPILATION_CACHE"


def compilation_cache() -> Optional[str]:
    """Turn on JAX's persistent compilation cache for the commands that compile (train, sweep, eval,
    render), so that a run of programs compiled before (a rerun, a resume, another seed or learning
    rate, eval, render) reads them back. Where it goes: JAXSAC_COMPILATION_CACHE (a directory, or
    "off"), else the directory JAX was given (JAX_COMPILATION_CACHE_DIR), else
    $XDG_CACHE_HOME/jaxsac/jax (~/.cache/jaxsac/jax). A directory that cannot be created leaves it
    off. Returns the directory, None where off."""
    import jax
    chosen = os.environ.get(CACHE_VARIABLE, "").strip()
    if chosen.lower() == "off":
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    if not chosen and jax.config.jax_compilation_cache_dir:
        _replace_damaged_entries()
        return jax.config.jax_compilation_cache_dir
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    path = chosen or os.path.join(xdg if os.path.isabs(xdg) else os.path.expanduser(os.path.join("~", ".cache")),
                                  "jaxsac", "jax")
    from jaxsac.run import rundir
    existing = rundir.missing_dirs(path)[1]
    if not (os.path.isdir(existing) and os.access(existing, os.W_OK | os.X_OK)):
        if chosen:
            print(f"jaxsac: warning: {CACHE_VARIABLE}={chosen} is not a directory that can be written: the "
                  "compilation cache is off", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        # Every program worth reading back: the small ones compile in well under a second.
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    _replace_damaged_entries()
    return path


def _replace_damaged_entries() -> None:
    """JAX reads a damaged cache entry (a file truncated by a full disk or a killed write, or
    corrupted) with a two-line warning, compiles the program anew and keeps the entry, so every
    later run would do the same: here the entry is removed, in one line, and the new compile takes
    its place. JAX has no hook for it: this wraps its reader, and does nothing where that is gone."""
    from jax._src import compilation_cache as cache
    read = getattr(cache, "get_executable_and_time", None)
    if read is None or getattr(read, "jaxsac", False):
        return

    def read_or_replace(cache_key, *args, **kwargs):
        try:
            return read(cache_key, *args, **kwargs)
        except Exception as error:
            import jax
            path = os.path.join(str(jax.config.jax_compilation_cache_dir), f"{cache_key}-cache")
            with contextlib.suppress(OSError):
                os.remove(path)
            print(f"jaxsac: warning: compilation cache entry {path} is damaged ({' '.join(str(error).split())[:120]}): "
                  "compiled anew", file=sys.stderr, flush=True)
            return None, None

    read_or_replace.jaxsac = True
    cache.get_executable_and_time = read_or_replace


class UsageError(Exception):
    """Bad input: one line, exit status 2."""


class Aborted(Exception):
    """A second interrupt: exit status 130."""


WRITE_FAILED = 74  # sysexits.h's EX_IOERR: a file of the run (or an output) could not be written
# Every command takes it; `main` imports them before the command parses anything else.
_Plugins = Annotated[tuple[str, ...], tyro.conf.UseAppendAction, tyro.conf.arg(metavar="MODULE")]


@dataclasses.dataclass(frozen=True)
class TrainArgs(TrainConfig):
    """Train SAC agents into a run directory: config.json, metrics.jsonl, tb/, checkpoints/,
    curves.png (and summary.md, ranking.png for a sweep). Ctrl-C finishes the current chunk,
    saves a checkpoint and exits; --resume continues."""

    log_std_param: str = "clip"
    """How the policy's std head becomes a std: clip (log-std = clamp(x)) or softplus (std = softplus(x) + exp(log_std_min), as Brax's SAC)."""
    plugin: _Plugins = ()
    """Import this module first: it registers variants with jaxsac.agents.register."""
    preset: Optional[str] = None
    """Hyperparameters by name; flags override it."""
    config: Optional[str] = None
    """Start from a run's saved config.json; flags override it."""
    out: Optional[str] = None
    """Run directory to create (default runs/<env>-<algo>-<date>-<time>)."""
    resume: Optional[str] = None
    """Continue the run (or sweep) in this directory from its newest intact checkpoint."""
    lr: Optional[float] = None
    """Set every learning rate at once; a specific --*-lr flag still wins."""
    grid: tuple[str, ...] = ()
    """Sweep: grid axes NAME=V1,V2,... (e.g. lr=1e-3,3e-4 tau=0.005,0.01); the members are their product."""
    members: Optional[str] = None
    """Sweep: explicit members instead of a grid, a JSON list of {name: value} objects or a .json file."""
    replicas: int = 1
    """Data-parallel replicas of every agent (over the devices): envs, batch and buffer are split among them."""
    devices: Optional[int] = None
    """Devices to run on (default: all of every process)."""
    cpu_devices: Optional[int] = None
    """Split the CPU into this many devices (to try sharding without accelerators)."""
    coordinator: Optional[str] = None
    """Multi-process: the coordinator HOST:PORT (or JAX_COORDINATOR_ADDRESS)."""
    num_processes: Optional[int] = None
    """Multi-process: the number of processes (or JAX_NUM_PROCESSES)."""
    process_id: Optional[int] = None
    """Multi-process: this process' index (or JAX_PROCESS_ID)."""

    def __post_init__(self) -> None:  # validated by `to_config`, once --lr has been applied
        pass

    def to_config(self, argv: Sequence[str]) -> TrainConfig:
        """The config of these flags, in the class of their algo (TrainConfig where it is unknown, which refuses it)."""
        cls = registry.config_class(self.algo) if self.algo in registry.names() else TrainConfig
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(cls) if hasattr(self, f.name)}
        if self.lr is not None:
            if not self.lr > 0:
                raise ConfigError(f"--lr must be > 0, got {self.lr}")
            values.update({n: self.lr for n in ("policy_lr", "q_lr", "v_lr", "alpha_lr") if not _given(argv, n)})
        return cls(**values)


def _train_args(algo: str) -> type:
    """TrainArgs with the flags of `algo`'s own settings, and help that names the loaded algos and presets."""
    cls = registry.config_class(algo) if algo in registry.names() else TrainConfig
    clash = sorted((set(cls.__dataclass_fields__) - set(TrainConfig.__dataclass_fields__)) & set(TrainArgs.__dataclass_fields__))
    if clash:
        raise UsageError(f"algo {algo} has a setting {clash[0]!r}, which is a flag of jaxsac train itself; rename it")
    # A loaded algo as the first line of its module's docstring; an installed one not loaded by name.
    about = {v.name: (getattr(sys.modules.get(v.module), "__doc__", None) or "").strip().split("\n")[0].rstrip(".")
             for v in registry.loaded()}
    algos = "; ".join(f"{n}: {about[n]}" if about.get(n) else n for n in registry.names())
    starts = {p: f"{p} (the default of {v.name} on {env})"
              for v in registry.loaded() for env, p in v.default_presets.items()}
    named = ", ".join(starts.get(p, p) for p in presets.names())
    preset_help = f"Hyperparameters by name: {named}; flags override it."
    fields = [("algo", Annotated[str, tyro.conf.arg(help=f"The agent: {algos}.")],
               dataclasses.field(default=cls.__dataclass_fields__["algo"].default)),
              ("preset", Annotated[Optional[str], tyro.conf.arg(help=preset_help)], dataclasses.field(default=None))]
    bases = (TrainArgs,) if cls is TrainConfig else (TrainArgs, cls)
    return dataclasses.make_dataclass("TrainArgs", fields, bases=bases, frozen=True,
                                      namespace={"__doc__": TrainArgs.__doc__, "__module__": __name__})


_RunDir = Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR")]


@dataclasses.dataclass(frozen=True)
class EvalArgs:
    """Evaluate a run's checkpoint deterministically (actions tanh(mean)); writes JSON (default RUN_DIR/eval.json)."""

    run_dir: _RunDir
    """The run directory (of one run or a sweep)."""
    episodes: int = 10
    """Evaluation episodes per agent."""
    step: Optional[int] = None
    """Env step of the checkpoint to evaluate (default: the latest)."""
    out: Optional[str] = None
    """Where to write the JSON result (default RUN_DIR/eval.json)."""
    plugin: _Plugins = ()
    """Import this module first (where the run's variant is not installed)."""


@dataclasses.dataclass(frozen=True)
class PlotArgs:
    """Eval return against env steps and wall-clock (compile included), mean over seeds with the min-max band."""

    runs: Annotated[tuple[str, ...], tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR...")]
    """Run directories (a sweep's gives a curve per member)."""
    out: str = "curves.png"
    """PNG file to write."""
    labels: Optional[tuple[str, ...]] = None
    """Legend names, one per run (default: the directory names)."""
    title: Optional[str] = None
    """Figure title (default: the env and algorithm)."""
    plugin: _Plugins = ()
    """Import this module first (it registers variants)."""


@dataclasses.dataclass(frozen=True)
class RenderArgs:
    """Render one deterministic episode: an HTML viewer for Brax envs (it loads three.js from the internet when opened), a GIF for Pendulum."""

    run_dir: _RunDir
    """The run directory."""
    out: Optional[str] = None
    """File to write (default RUN_DIR/render.html or .gif)."""
    member: int = 0
    """Which member of a sweep, 0 .. members - 1."""
    seed: int = 0
    """Which seed of that member, 0 .. num_seeds - 1 (the agent trained with the run's --seed + K)."""
    step: Optional[int] = None
    """Env step of the checkpoint to render (default: the latest)."""
    plugin: _Plugins = ()
    """Import this module first (where the run's variant is not installed)."""


_BOX = "╭╮╰╯│─ "


def parse_flags(cls, args: Sequence[str], prog: str, **kwargs):
    """`tyro.cli` with its framed errors as one UsageError line (--help still prints, exit 0)."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return tyro.cli(cls, args=list(args), prog=prog, **kwargs)
    except SystemExit as exit_:
        if not exit_.code:
            sys.stderr.write(err.getvalue())
            raise
        words, title = [], ""
        for line in err.getvalue().splitlines():
            body = line.strip(_BOX)
            if line.lstrip().startswith("╭"):
                title = body
            elif body and not set(line.strip()) <= set(_BOX):
                words.append(body)
            elif words:
                break
        raise UsageError(" ".join(" ".join(words).split()) or title or "bad arguments; see --help") from None


def _given(argv: Sequence[str], name: str) -> bool:
    flags = {"--" + name.replace("_", "-"), "--" + name}
    return any(t.split("=", 1)[0] in flags for t in argv if t.startswith("--"))


def _preparse(argv: Sequence[str]) -> argparse.Namespace:
    class Parser(argparse.ArgumentParser):
        def error(self, message):
            raise UsageError(message)

    parser = Parser(add_help=False, allow_abbrev=False)
    for flag in ("--preset", "--config", "--env", "--algo", "--resume"):
        parser.add_argument(flag)
    parser.add_argument("--plugin", action="append", default=[])
    return parser.parse_known_args(list(argv))[0]


def _fields() -> list[str]:
    """Every config field of the loaded algos, longest first (so that a name is not a prefix match)."""
    names = {f.name for v in registry.loaded() for f in dataclasses.fields(v.config)}
    return sorted(names, key=len, reverse=True)


def _flag(name: str, argv: Sequence[str]) -> str:
    """A config field as the flag the user typed: --lr where that set it."""
    lr = name.endswith("_lr") and _given(argv, "lr") and not _given(argv, name)
    return "--lr" if lr else "--" + name.replace("_", "-")


def _as_flags(message: str, argv: Sequence[str]) -> str:
    """A config's error in the words the user typed: its fields as flags."""
    fields = _fields()
    if not any(message.startswith(name + " ") for name in fields):
        return message
    return re.sub(r"\b(" + "|".join(fields) + r")\b", lambda match: _flag(match.group(0), argv), message)


def _args_for(algo: str, values: dict, argv: Sequence[str], source: str) -> type:
    """The flags' dataclass of `algo`, after refusing what belongs to another algo: a setting given
    as a flag, or one in the starting `values` (of `source`, a preset or a config.json)."""
    cls = _train_args(algo)
    own = set(cls.__dataclass_fields__)
    for v in registry.loaded():
        for name in sorted(set(v.config.__dataclass_fields__) - own):
            if _given(argv, name):
                raise UsageError(f"{_flag(name, argv)} is a setting of algo {v.name}, not of {algo}")
    foreign = sorted(set(values) - own)
    if foreign:
        raise UsageError(f"{source} sets {foreign[0]}, which algo {algo} does not take")
    return cls


def _config_values(path: str) -> dict:
    from jaxsac.run import driver, rundir
    run_dir = os.path.dirname(os.path.abspath(path))
    if os.path.basename(path) != "config.json" or not os.path.isdir(run_dir):
        raise UsageError(f"--config takes a run directory's config.json, got {path}")
    return dataclasses.asdict(driver.load_config(rundir.read_record(run_dir)))


def _default_out(cfg: TrainConfig) -> str:
    base = os.path.join("runs", f"{cfg.env}-{cfg.algo}-{time.strftime('%Y%m%d-%H%M%S')}")
    path, n = base, 1
    while os.path.exists(path):
        n += 1
        path = f"{base}-{n}"
    return path


@contextlib.contextmanager
def stop_on_interrupt():
    """A first Ctrl-C sets the flag (the run stops after its chunk); a second raises KeyboardInterrupt."""
    class Flag:
        requested = False

        def __call__(self, signum, frame):
            if self.requested:
                raise KeyboardInterrupt
            self.requested = True
            print("\njaxsac: interrupted: finishing the current chunk and saving a checkpoint (interrupt again to "
                  "quit without saving)", file=sys.stderr, flush=True)

    flag, main_thread = Flag(), threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, flag) if main_thread else None
    try:
        yield flag
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, previous)


def _setup_devices(args: TrainArgs) -> None:
    import jax

    if args.cpu_devices is not None:
        if args.cpu_devices < 1:
            raise ConfigError(f"--cpu-devices must be >= 1, got {args.cpu_devices}")
        jax.config.update("jax_num_cpu_devices", args.cpu_devices)
    from jaxsac.run import population
    population.initialize(args.coordinator, args.num_processes, args.process_id)
    if args.replicas < 1:
        raise ConfigError(f"--replicas must be >= 1, got {args.replicas}")
    population.start_backend()  # meanwhile the run's modules and its env's suite import


def _train_command(argv: Sequence[str], sweep: bool = False) -> int:
    from jaxsac import agents
    from jaxsac import sweep as sweeps
    pre = _preparse(argv)
    if pre.resume is not None:
        return _resume(argv, pre)
    if pre.preset is not None and pre.config is not None:
        raise UsageError("--preset and --config cannot be combined")
    if pre.config is not None:
        values, source = _config_values(pre.config), pre.config
    else:
        values, source = presets.start(pre.preset, pre.env, pre.algo), f"preset {pre.preset}"
    if "-h" in argv or "--help" in argv:
        registry.load_installed()  # the help lists every algo and preset
    cls = _args_for(pre.algo or values.get("algo", "v1"), values, argv, source)
    args = parse_flags(cls, argv, default=cls(**values), prog=f"jaxsac {'sweep' if sweep else 'train'}")
    cfg = args.to_config(argv)
    sweepable = agents.make(cfg, 1, 1).sweepable
    members = sweeps.expand(cfg, sweepable, sweeps.parse_grid(args.grid), sweeps.parse_members(args.members))
    if sweep and not (args.grid or args.members):
        raise UsageError("jaxsac sweep needs --grid NAME=V1,V2,... or --members")
    if cfg.env in PENDULUM_NAMES and cfg.backend is not None:
        raise UsageError(f"--backend is for Brax envs; {cfg.env} has none (got {cfg.backend!r})")
    _setup_devices(args)
    # Said once the run is checked whole (an unknown env is one error line, not a warning and an error).
    notes = []
    for name in ("policy_lr", "q_lr", "v_lr", "alpha_lr", "target_entropy", "target_entropy_per_action", "alpha"):
        if _given(argv, name) and name not in sweepable:
            why = " without a learned temperature" if cfg.algo == "v2" and name != "v_lr" else ""
            notes.append(f"jaxsac: warning: --{name.replace('_', '-')} is ignored: algo {cfg.algo}{why} does not use it")
    if cfg.learning_starts >= cfg.total_steps:
        notes.append(f"jaxsac: warning: learning_starts ({cfg.learning_starts:,}) is not below the run's "
                        f"{cfg.total_steps:,} env steps: it takes no gradient step")
    return _run(cfg, members if (args.grid or args.members) else None, args.out or _default_out(cfg), False, args,
                notes)


def _resume(argv: Sequence[str], pre: argparse.Namespace) -> int:
    from jaxsac.run import driver, rundir
    run_dir = pre.resume
    if pre.preset is not None or pre.config is not None:
        raise UsageError("--resume continues with the run's own config.json; drop --preset/--config")
    # Locked before anything of the run is read; a directory that is no run gets no lock file.
    is_run = os.path.isfile(os.path.join(run_dir, rundir.CONFIG_FILE))
    with rundir.locked(run_dir) if is_run else contextlib.nullcontext():
        record = rundir.read_record(run_dir)
        saved = driver.load_config(record)
        rest = [t for i, t in enumerate(argv) if not (t == "--resume" or t.startswith("--resume=")
                                                       or (i > 0 and argv[i - 1] == "--resume"))]
        cls = _args_for(saved.algo, {}, rest, run_dir)
        args = parse_flags(cls, rest, default=cls(**dataclasses.asdict(saved)), prog="jaxsac train")
        if args.out is not None and os.path.abspath(args.out) != os.path.abspath(run_dir):
            raise UsageError(f"--resume continues in {run_dir}; drop --out")
        if args.grid or args.members:
            raise UsageError("--resume continues the run's own members; drop --grid/--members")
        cfg = args.to_config(rest)
        driver.check_resumable(cfg, saved, run_dir, name=lambda field: _flag(field, rest))
        _setup_devices(args)
        members = record["members"] if record["members"] != [{}] else None
        return _run(cfg, members, run_dir, True, args.replace(replicas=record["replicas"]))


def _run(cfg: TrainConfig, members, out: str, resume: bool, args: TrainArgs, notes: Sequence[str] = ()) -> int:
    import numpy as np

    from jaxsac.run import driver
    from jaxsac.run.population import is_primary
    with stop_on_interrupt() as stop:
        try:
            result = driver.train(cfg, members, out=out, resume=resume, replicas=args.replicas, devices=args.devices,
                                  should_stop=lambda: stop.requested, warnings=notes)
        except KeyboardInterrupt:
            raise Aborted("interrupted again: quit without saving; --resume continues from the last checkpoint") from None
    if not is_primary():
        return 0
    step = int(result.history[-1]["env_steps"]) if result.history else 0
    if result.already_done:
        print(f"jaxsac: {out} is already at env step {step:,} of {result.program.total_steps:,}; extend it with "
              f"--resume {out} --total-steps N", file=sys.stderr)
        return 0
    if result.stopped:
        print(f"jaxsac: stopped at env step {step:,}; checkpoint saved. Resume with: jaxsac train --resume {out}",
              file=sys.stderr, flush=True)
        return 0
    summary = ""
    if result.final_eval is not None:
        means = np.asarray(result.final_eval, np.float64).reshape(-1)
        summary = f"; eval return {means.mean():.1f}" + (
            f" (mean over {means.size} agents, min {means.min():.1f}, max {means.max():.1f})" if means.size > 1 else "")
    if result.diverged:
        first = next(iter(result.diverged.values()))
        summary += f"; warning: {driver.agents_text(len(result.diverged))} diverged ({first})"
    if len(result.members) > 1:
        from jaxsac.sweep import SUMMARY_MD
        with open(os.path.join(out, SUMMARY_MD)) as f:
            print(f.read(), end="")
    print(f"jaxsac: done: {step:,} env steps{summary}; run directory {out}", flush=True)
    return 0


def _check_out(out: str, run_dirs: Sequence[str]) -> None:
    """An output may not be a directory, nor replace what a run keeps."""
    from jaxsac.run import rundir
    if os.path.isdir(out):
        raise UsageError(f"--out {out} is a directory; give a file path")
    target = os.path.realpath(out)
    for run_dir in run_dirs:
        for name in (rundir.CONFIG_FILE, rundir.METRICS_FILE, rundir.CHECKPOINT_DIR, rundir.TB_DIR, rundir.LOCK_FILE):
            kept = os.path.realpath(os.path.join(run_dir, name))
            if target == kept or target.startswith(kept + os.sep):
                raise UsageError(f"--out {out} would overwrite the {name} of {run_dir}; choose another path")


def _restore(run_dir: str, step: Optional[int], episodes: Optional[int] = None):
    from jaxsac.run import checkpoint, driver
    try:
        return driver.restore_run(run_dir, step, eval_episodes=episodes)
    except checkpoint.DamagedCheckpoint as error:
        older = [s for s, _ in checkpoint.list_steps(os.path.join(run_dir, "checkpoints"))][:-1]
        hint = f"; older checkpoints: {', '.join(map(str, older))} (choose one with --step)" if older and step is None else ""
        raise UsageError(f"{error}{hint}") from None


def _eval_command(argv: Sequence[str]) -> int:
    import jax
    import numpy as np

    from jaxsac.run import driver, memory, rundir
    args = parse_flags(EvalArgs, argv, prog="jaxsac eval")
    if args.episodes < 1:
        raise UsageError(f"--episodes must be > 0, got {args.episodes}")
    out = args.out or os.path.join(args.run_dir, rundir.EVAL_FILE)
    _check_out(out, [args.run_dir])
    program, state, meta, record, cfg = _restore(args.run_dir, args.step, args.episodes)
    evaluate = program.evaluate.lower(state).compile()
    extra = memory.beyond_arguments(evaluate)
    if extra is not None:
        memory.require(extra, f"evaluating {args.episodes:,} episodes at once x {driver.agents_text(program.size)} "
                       "needs {needed} beside the run's parameters", "lower --episodes")
    labels = [f"member {m}, seed {cfg.seed + k}" if len(record["members"]) > 1 else f"seed {cfg.seed + k}"
              for m in range(len(record["members"])) for k in range(cfg.num_seeds)]
    result = {k: np.asarray(v, np.float64)[:len(labels)] for k, v in jax.device_get(evaluate(state)).items()}
    means, stds = result["eval_return_mean"], result["eval_return_std"]
    report = {"env_steps": int(meta["env_steps"]), "episodes_per_agent": args.episodes, "agents": labels,
              "eval_return_mean": means.tolist(), "eval_return_std": stds.tolist(),
              "eval_returns": result["eval_returns"].tolist(), "mean_over_agents": float(means.mean())}
    with rundir.writing("writing", out):
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        rundir.write_json(out, report)
    per = ", ".join(f"{label}: {m:.1f} ± {s:.1f}" for label, m, s in zip(labels, means, stds))
    print(f"eval at env step {report['env_steps']:,} over {args.episodes} episodes per agent: mean {means.mean():.1f} "
          f"({per}); written to {out}")
    return 0


def _plot_command(argv: Sequence[str]) -> int:
    from jaxsac.plotting import plot_runs
    from jaxsac.run import rundir
    args = parse_flags(PlotArgs, argv, prog="jaxsac plot")
    _check_out(args.out, args.runs)
    try:
        with rundir.writing("writing", args.out):
            out = plot_runs(list(args.runs), args.out, labels=args.labels, title=args.title)
    except ValueError as error:
        raise UsageError(str(error)) from None
    print(f"plot of {len(args.runs)} run{'s' * (len(args.runs) > 1)} written to {out}")
    return 0


def _render_command(argv: Sequence[str]) -> int:
    # MuJoCo picks its GL backend when first imported: headless EGL unless the user chose one.
    os.environ.setdefault("MUJOCO_GL", "egl")
    from jaxsac.envs import BraxEnv
    from jaxsac.render import render_state
    from jaxsac.run import rundir
    args = parse_flags(RenderArgs, argv, prog="jaxsac render")
    record = rundir.read_record(args.run_dir)
    members, seeds = len(record["members"]), int(record["config"]["num_seeds"])
    if not 0 <= args.member < members:
        raise UsageError(f"--member must be in 0 .. {members - 1}, got {args.member}")
    if not 0 <= args.seed < seeds:
        raise UsageError(f"--seed must be in 0 .. {seeds - 1}, got {args.seed}")
    program, state, meta, _, cfg = _restore(args.run_dir, args.step)
    out = args.out or os.path.join(args.run_dir, "render" + (".html" if isinstance(program.loop.env.raw, BraxEnv) else ".gif"))
    _check_out(out, [args.run_dir])
    try:
        with rundir.writing("writing", out):
            path, ret = render_state(program.loop, state, out, args.member * seeds + args.seed)
    except ValueError as error:
        raise UsageError(str(error)) from None
    who = f"member {args.member}, " if members > 1 else ""
    print(f"rendered a deterministic episode of {who}seed {cfg.seed + args.seed} at env step {int(meta['env_steps']):,} "
          f"(return {ret:.1f}) to {path}")
    return 0


COMMANDS = {"train": _train_command, "sweep": lambda argv: _train_command(argv, sweep=True), "eval": _eval_command,
            "plot": _plot_command, "render": _render_command}


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the `jaxsac` console script; returns the exit status."""
    from jaxsac.run.checkpoint import CheckpointError
    from jaxsac.run.driver import RunStopped
    from jaxsac.run.rundir import RunDirError, WriteFailed
    argv = list(sys.argv[1:] if argv is None else argv)
    # Brax and its dependencies warn that they are unmaintained (the README says so): not ours.
    # Brax itself is imported only by a run on one of its envs, quietly (`jaxsac.envs`).
    warnings.filterwarnings("ignore", message=".*(no longer|not actively) (being )?maintained.*")
    try:
        registry.load_named(_preparse(argv[1:]).plugin)
        if not argv or argv[0] in ("-h", "--help"):
            print(USAGE.format(algos=", ".join(registry.names())), end="", file=sys.stdout if argv else sys.stderr)
            return 0 if argv else 2
        if argv[0] not in COMMANDS:
            raise UsageError(f"unknown command {argv[0]!r}; choose one of {', '.join(COMMANDS)}")
        if argv[0] != "plot" and not {"-h", "--help"} & set(argv):
            compilation_cache()
        return COMMANDS[argv[0]](argv[1:])
    except (UsageError, ConfigError, RunDirError, CheckpointError) as error:
        what = "cannot resume: " if isinstance(error, CheckpointError) and "--resume" in argv else ""
        print(f"jaxsac: error: {what}{_as_flags(str(error), argv)}", file=sys.stderr)
        return 2
    except RunStopped as error:
        print(f"jaxsac: error: {error}", file=sys.stderr)
        return 1
    except WriteFailed as error:
        print(f"jaxsac: error: {error}", file=sys.stderr)
        return WRITE_FAILED
    except Aborted as error:
        print(f"jaxsac: {error}", file=sys.stderr)
        return 130
    except SystemExit as exit_:  # --help
        return exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 2)
    except KeyboardInterrupt:
        print("jaxsac: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into e.g. `head`, which stopped reading
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as error:  # e.g. an --out on a read-only file system
        print(f"jaxsac: error: {error.strerror or error}{f' ({error.filename})' if error.filename else ''}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
