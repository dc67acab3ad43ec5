"""Time to return: seconds until the deterministic eval return first reaches R, from bench_train files.

    python benchmarks/ttr.py benchmarks/results/ttr_halfcheetah_a_h100.json \
        benchmarks/results/ttr_halfcheetah_b_h100.json --out benchmarks/results/ttr_halfcheetah_h100.json

R is Brax's mean final eval return over its finished runs in the files (one seed each; the
files of one card and one session, since a run of several seeds may not fit one call). For
every run, its time to R is the `train_wall_s` of its first evaluation at or above R: the
wall-clock since the run started, compile included, minus the seconds of every evaluation so
far (see bench_train.py). No interpolation between evaluations; None when no evaluation
reached R. A jaxsac row's vmapped seeds share one wall-clock: its headline is the first
evaluation where the mean over its seeds reaches R, and each seed's own first crossing is
given beside it. Brax's headline is the mean over its seeds that reached R (how many did is
given beside it), so a seed that never did counts for nothing rather than for a time.

`train_<env>_sps_ratio_vs_brax` is jaxsac's training env steps/s per agent (its chunks past
warm-up) over Brax's (its epochs, the compile JAX reports inside them taken out), both from one
file, i.e. one call; with several such files, their mean.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

sys.path.insert(0, __file__.rsplit("/benchmarks/", 1)[0])

from benchmarks.common import write_json  # noqa: E402


class TTRError(ValueError):
    pass


def first_crossing(curve: list[dict], key, target: float) -> dict | None:
    """The first evaluation whose `key(point)` is at least `target`: its env steps, return and
    times; None when none is."""
    for point in curve:
        value = key(point)
        if value is not None and value == value and value >= target:
            return {"env_steps": point["env_steps"], "eval_return": value, "train_wall_s": point["train_wall_s"],
                    "wall_s": point["wall_s"]}
    return None


def load(paths: list[str]) -> list[dict]:
    files = []
    for path in paths:
        try:
            with open(path) as f:
                data = json.load(f)
        except (OSError, ValueError) as e:
            raise TTRError(f"cannot read {path}: {e}") from None
        if data.get("benchmark") != "train":
            raise TTRError(f"{path} is not a bench_train result")
        for row in data.get("rows", []):
            if row.get("impl") in ("jaxsac", "brax") and "eval_curve" not in row:
                raise TTRError(f"{path} has a {row['impl']} row without an eval_curve (written before time-to-return)")
        files.append({"path": path, **data})
    cards = {f["path"]: (f.get("environment") or {}).get("card") for f in files}
    envs = {f["path"]: (f.get("args") or {}).get("env") for f in files}
    for name, seen in (("card", cards), ("env", envs)):
        first = files[0]["path"]
        for path, value in seen.items():
            if value != seen[first]:
                raise TTRError(f"{path} ran on {name} {value}, not {seen[first]} as {first}")
    return files


def summarize(paths: list[str]) -> dict:
    files = load(paths)
    env = (files[0].get("args") or {}).get("env", "env")
    brax, jaxsac = [], []
    for f in files:
        for row in f.get("rows", []):
            entry = {"file": f["path"], "row": row, "partial": bool(row.get("partial"))}
            (brax if row.get("impl") == "brax" else jaxsac if row.get("impl") == "jaxsac" else []).append(entry)
    finished = [b for b in brax if not b["partial"] and b["row"]["eval_curve"]]
    if not finished:
        raise TTRError("no finished Brax run in the files: R is Brax's mean final return")
    seeds = [b["row"]["seed"] for b in finished]
    if len(set(seeds)) != len(seeds):
        raise TTRError(f"Brax seed {next(s for s in seeds if seeds.count(s) > 1)} was run twice in the files")
    finals = [float(b["row"]["eval_curve"][-1]["eval_return"]) for b in finished]
    target = float(np.mean(finals))

    brax_out = []
    for b in brax:
        row = b["row"]
        tt = first_crossing(row["eval_curve"], lambda p: p["eval_return"], target)
        brax_out.append({"file": b["file"], "seed": row["seed"], "num_evals": row.get("num_evals"),
                         "partial": b["partial"], "final_env_steps": row["eval_curve"][-1]["env_steps"]
                         if row["eval_curve"] else None,
                         "final_return": row["eval_curve"][-1]["eval_return"] if row["eval_curve"] else None,
                         "tt_return": tt})
    jax_out = []
    for j in jaxsac:
        row, curve = j["row"], j["row"]["eval_curve"]
        n = len(curve[0]["eval_returns"]) if curve else row.get("seeds", 0)
        args = next(f.get("args") or {} for f in files if f["path"] == j["file"])
        per_seed = [first_crossing(curve, lambda p, k=k: p["eval_returns"][k], target) for k in range(n)]
        jax_out.append({
            "file": j["file"], "seeds": row.get("seeds"), "partial": j["partial"],
            # The run's shape and rates, so that the rows of several candidates can be told apart.
            "config": {"num_envs": row.get("num_envs"), **{k: args.get(k) for k in (
                "batch_size", "updates_per_iteration", "lr", "q_layer_norm", "total_steps")}},
            "final_env_steps": curve[-1]["env_steps"] if curve else None,
            "final_returns": curve[-1]["eval_returns"] if curve else None,
            "final_return_mean": float(np.mean(curve[-1]["eval_returns"])) if curve else None,
            "tt_return": first_crossing(curve, lambda p: float(np.mean(p["eval_returns"])), target),
            "tt_return_per_seed": per_seed,
            # The mean of the seeds' own first crossings, when every seed crossed.
            "tt_return_seed_mean_s": float(np.mean([t["train_wall_s"] for t in per_seed]))
            if per_seed and all(per_seed) else None,
        })

    reached = [b["tt_return"]["train_wall_s"] for b in brax_out if not b["partial"] and b["tt_return"]]
    brax_s = float(np.mean(reached)) if reached else None
    candidates = [j for j in jax_out if (j["seeds"] or 0) >= 3 and j["tt_return"]]
    best = min(candidates, key=lambda j: j["tt_return"]["train_wall_s"]) if candidates else None
    jax_s = best["tt_return"]["train_wall_s"] if best else None

    ratios = []
    for f in files:
        rows = f.get("rows", [])
        ours = [r.get("train_env_steps_per_s_per_agent") for r in rows if r.get("impl") == "jaxsac"]
        theirs = [r.get("train_env_steps_per_s_per_agent") for r in rows if r.get("impl") == "brax"
                  and not r.get("partial")]
        ours, theirs = [x for x in ours if x], [x for x in theirs if x]
        if ours and theirs:
            ratios.append({"file": f["path"], "jaxsac_train_env_steps_per_s_per_agent": ours[0],
                           "brax_train_env_steps_per_s": float(np.mean(theirs)),
                           "ratio": ours[0] / float(np.mean(theirs))})
    dates = sorted((f.get("environment") or {}).get("date", "") for f in files)
    return {
        "benchmark": "ttr", "env": env, "card": (files[0].get("environment") or {}).get("card"),
        "date": dates[-1][:10] if dates and dates[-1] else None,
        "files": [{"path": f["path"], "date": (f.get("environment") or {}).get("date"),
                   "command": (f.get("environment") or {}).get("command"),
                   "versions": (f.get("environment") or {}).get("versions")} for f in files],
        "R": target, "r_seeds": seeds, "r_finals": finals,
        "brax": brax_out, "jaxsac": jax_out,
        f"tt_return_brax_{env}_s": brax_s,
        "brax_seeds_reaching_r": f"{len(reached)} of {len([b for b in brax_out if not b['partial']])}",
        f"tt_return_{env}_s": jax_s,
        "tt_return_best": {"file": best["file"], "config": best["config"]} if best else None,
        "tt_return_speedup_vs_brax": brax_s / jax_s if brax_s and jax_s else None,
        "sps": ratios,
        f"train_{env}_sps_ratio_vs_brax": float(np.mean([r["ratio"] for r in ratios])) if ratios else None,
    }


def _fmt(tt: dict | None) -> str:
    return "never" if tt is None else f"{tt['train_wall_s']:.1f} s at {tt['env_steps']:,} steps"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("files", nargs="+", help="bench_train results files of one card and session")
    p.add_argument("--out", default=None, help="write the summary JSON here")
    args = p.parse_args(argv)
    try:
        result = summarize(args.files)
    except TTRError as e:
        print(f"ttr: error: {e}", file=sys.stderr)
        return 2
    env = result["env"]
    finals = [round(x, 1) for x in result["r_finals"]]
    print(f"R = {result['R']:,.1f} (Brax seeds {result['r_seeds']}, finals {finals})")
    for b in result["brax"]:
        print(f"brax seed {b['seed']} ({b['num_evals']} evals{', partial' if b['partial'] else ''}): "
              f"{_fmt(b['tt_return'])}")
    for j in result["jaxsac"]:
        print(f"jaxsac {j['seeds']} seeds {j['config']}{' (partial)' if j['partial'] else ''}: mean {_fmt(j['tt_return'])}; "
              f"per seed {[_fmt(t) for t in j['tt_return_per_seed']]}")
    for key in (f"tt_return_brax_{env}_s", f"tt_return_{env}_s", "tt_return_speedup_vs_brax",
                f"train_{env}_sps_ratio_vs_brax"):
        print(f"{key}: {result[key]}")
    write_json(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
