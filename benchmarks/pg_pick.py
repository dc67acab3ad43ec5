"""Choices between the GPU stages of the time-to-return table, made from the files of earlier stages.

    python benchmarks/pg_pick.py fast TUNE_FILES... --brax BRAX_FILES... --out choice.json
    python benchmarks/pg_pick.py fourth-env --floors FLOOR_FILES... --brax BRAX_FILES...

`fast`: the tuning runs (bench_playground rows with `--members`: one program per candidate
shape, the members its traced hyperparameters, each with its seeds) against R, the mean final
return of the Brax rows. A member's curve is the mean over its seeds; its time to R is the
`train_wall_s` of the first evaluation at or above R, of the program it ran in (all candidates
run the same number of agents, so their times compare). The fastest member wins; where none
reaches R, the highest final return. Its shape's `--set` fields and its hyperparameters are
written as a JSON object of config fields (`bench_playground.py --set-file`), with the ranking.

`fourth-env`: HopperHop, unless Brax's mean final return there is within 10% of the DM Control
Suite's return range (1,000 per episode) of the random policy's (the floors' `random_return`);
then the first of ReacherHard and AcrobotSwingup that is not, or that has no Brax rows yet.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

sys.path.insert(0, __file__.rsplit("/benchmarks/", 1)[0])

from benchmarks.common import write_json  # noqa: E402

DMC_RETURN_RANGE = 1000.0
FOURTH = ("HopperHop", "ReacherHard", "AcrobotSwingup")


class PickError(ValueError):
    pass


def _rows(paths: list[str]) -> list[dict]:
    rows = []
    for path in paths:
        try:
            with open(path) as f:
                payload = json.load(f)
        except (OSError, ValueError) as e:
            raise PickError(f"cannot read {path}: {e}") from None
        rows += [dict(r, args=payload.get("args") or {}) for r in payload.get("rows", []) if not r.get("partial")]
    return rows


def brax_final(rows: list[dict], env: str) -> list[float]:
    return [r["eval_return_mean"] for r in rows if r["arm"] == "brax" and r["env"] == env]


def pick_fast(tune_paths: list[str], brax_paths: list[str]) -> dict:
    tune = [r for r in _rows(tune_paths) if r["arm"] == "jaxsac" and len(r.get("members") or []) > 1]
    if not tune:
        raise PickError("no tuning rows (jaxsac rows with members) in the files")
    env = tune[0]["env"]
    finals = brax_final(_rows(brax_paths), env)
    if not finals:
        raise PickError(f"no Brax rows of {env} in the files")
    target = float(np.mean(finals))
    ranking = []
    for row in tune:
        seeds = row["seeds"]
        for m, member in enumerate(row["members"]):
            curve = [(p["env_steps"], p["train_wall_s"], float(np.mean(p["eval_returns"][m * seeds:(m + 1) * seeds])))
                     for p in row["eval_curve"]]
            hit = next(((steps, wall) for steps, wall, ret in curve if ret >= target), None)
            ranking.append({"shape": row["args"].get("set", []), "member": member, "final_return": curve[-1][2],
                            "ttr_train_wall_s": None if hit is None else hit[1],
                            "ttr_env_steps": None if hit is None else hit[0],
                            "agents": row["agents"], "curve": curve})
    ranking.sort(key=lambda e: (e["ttr_train_wall_s"] is None, e["ttr_train_wall_s"] or 0.0, -e["final_return"]))
    best = ranking[0]
    fields = {}
    for entry in best["shape"]:
        name, _, text = entry.partition("=")
        fields[name.replace("-", "_")] = json.loads(text)
    fields.update(best["member"])
    return {"env": env, "R": target, "brax_finals": finals, "fields": fields, "ranking": ranking}


def fourth_env(floor_paths: list[str], brax_paths: list[str]) -> tuple[str, list[str]]:
    """The fourth env of the table and the reasons for the ones passed over."""
    random = {r["env"]: r["random_return"]["mean"] for r in _rows(floor_paths) if r["arm"] == "floor" and "random_return" in r}
    brax = _rows(brax_paths)
    passed = []
    for env in FOURTH:
        finals = brax_final(brax, env)
        if not finals or env not in random:
            return env, passed
        gap = float(np.mean(finals)) - random[env]
        if gap > 0.1 * DMC_RETURN_RANGE:
            return env, passed
        passed.append(f"{env}: Brax {np.mean(finals):.1f} against a random policy's {random[env]:.1f}")
    raise PickError("no env of " + ", ".join(FOURTH) + " is more than 10% above a random policy: " + "; ".join(passed))


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=["fast", "fourth-env"])
    p.add_argument("files", nargs="*", help="fast: the tuning files")
    p.add_argument("--brax", nargs="+", default=[], help="files with Brax rows (R)")
    p.add_argument("--floors", nargs="+", default=[], help="fourth-env: floor files with random_return")
    p.add_argument("--out", default=None)
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        if args.what == "fast":
            choice = pick_fast(args.files, args.brax)
            write_json(args.out, choice["fields"])
            if args.out:
                write_json(args.out.removesuffix(".json") + "_ranking.json", choice)
            for e in choice["ranking"]:
                print(" ".join(e["shape"]), e["member"], "final", round(e["final_return"], 1), "ttr",
                      e["ttr_train_wall_s"] and round(e["ttr_train_wall_s"], 1), file=sys.stderr)
            print(json.dumps(choice["fields"]))
        else:
            env, passed = fourth_env(args.floors, args.brax)
            for line in passed:
                print(f"passed over {line}", file=sys.stderr)
            print(env)
    except PickError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
