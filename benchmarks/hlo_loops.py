"""The loop structure of compiled XLA programs: what each run of a program executes, from its HLO.

On a GPU, XLA runs a `while` loop from the host: each iteration launches the body (as one or
more command buffers) and copies the loop's predicate back to decide on the next one, so a
program's host round trips grow with the loop-body executions, not with its arithmetic. This
reads the HLO text XLA dumps (`XLA_FLAGS=--xla_dump_to=DIR --xla_dump_hlo_as_text`) and counts,
per run of a module's entry computation, the while-loop iterations (by loop, with their nesting
and trip counts) and the instructions executed (fusions, matrix products, custom calls, copies),
so two programs (jaxsac's chunk, Brax's training epoch) can be compared per env step without a
GPU. A conditional counts its larger branch, an upper bound where that branch is rarely taken
(an env reset, say). The pass pipeline differs between backends: compare dumps of the same backend.

    python benchmarks/hlo_loops.py DIR                     # every module's totals
    python benchmarks/hlo_loops.py DIR --module chunk --per 1600 --tree
    python benchmarks/hlo_loops.py --pair DIR_A MODULE_A PER_A DIR_B MODULE_B PER_B --out loops.json
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import os
import re
import sys

sys.path.insert(0, __file__.rsplit("/benchmarks/", 1)[0])

from benchmarks.common import environment, write_json  # noqa: E402

# Instructions that do no work at run time (views, tuples, parameters, constants folded in).
FREE = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all", "partition-id",
        "replica-id", "opt-barrier", "add-dependency", "get-dimension-size", "domain"}
CONTROL = {"while", "conditional", "call"}
_COMPUTATION = re.compile(r"^(ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*.*?\s([a-z][\w\-]*)\(")
_TRIP = re.compile(r'"known_trip_count"\s*:\s*\{\s*"n"\s*:\s*"(\d+)"')


@dataclasses.dataclass
class Op:
    name: str
    opcode: str
    line: str

    def attr(self, key: str) -> list[str]:
        """The computations an attribute names: `body=%b`, `branch_computations={%a, %b}`."""
        m = re.search(rf"\b{key}=\{{([^}}]*)\}}", self.line) or re.search(rf"\b{key}=%?([\w.\-]+)", self.line)
        return [c.strip().lstrip("%") for c in m.group(1).split(",")] if m else []


@dataclasses.dataclass
class Module:
    name: str
    path: str
    entry: str
    computations: dict[str, list[Op]]


def parse(path: str) -> Module:
    computations: dict[str, list[Op]] = {}
    entry, current, name = None, None, os.path.basename(path)
    with open(path) as f:
        for line in f:
            if line.startswith("HloModule "):
                name = line.split()[1].rstrip(",")
                continue
            if current is None:
                m = _COMPUTATION.match(line)
                if m:
                    current = computations.setdefault(m.group(2), [])
                    entry = m.group(2) if m.group(1) else entry
                continue
            if line.strip() == "}":
                current = None
                continue
            m = _INSTRUCTION.match(line)
            if m:
                current.append(Op(m.group(1), m.group(2), line))
    if entry is None:
        raise ValueError(f"{path}: no ENTRY computation (is it HLO text?)")
    return Module(name, path, entry, computations)


def source(op: Op) -> str:
    m = re.search(r'op_name="([^"]*)"', op.line)
    return m.group(1) if m else ""


_RNG_STATE = re.compile(r"=\s*\(s32\[\](?:\{[^}]*\})?(?:,\s*(?:/\*index=\d+\*/)?u32\[[\d,]*\](?:\{[^}]*\})?)+\)\s*while\(")


def is_rng_loop(op: Op) -> bool:
    """JAX lowers threefry's 5 rounds of 4 as a rolled loop on the CPU only (unrolled on GPUs): a
    trip-5 loop over a counter and uint32 words. Left out of the counts by default."""
    return trip_count(op) == 5 and bool(_RNG_STATE.search(op.line))


def trip_count(op: Op) -> int | None:
    m = _TRIP.search(op.line)
    return int(m.group(1)) if m else None


@dataclasses.dataclass
class Count:
    """What one run of a computation executes."""
    iterations: float = 0.0   # while-loop body executions, nested loops included
    instructions: float = 0.0  # instructions other than FREE and control flow
    by_opcode: dict = dataclasses.field(default_factory=dict)
    unknown_trips: int = 0     # loops without a known trip count (counted once per run)
    rng_iterations: float = 0.0  # iterations of CPU-only threefry loops (not in `iterations`)

    def add(self, other: "Count", times: float) -> None:
        self.iterations += times * other.iterations
        self.instructions += times * other.instructions
        self.unknown_trips += other.unknown_trips
        self.rng_iterations += times * other.rng_iterations
        for k, v in other.by_opcode.items():
            self.by_opcode[k] = self.by_opcode.get(k, 0) + times * v


def count(module: Module, computation: str | None = None, memo=None, tree=None, depth=0, keep_rng=False) -> Count:
    """`computation`'s executions per run; `tree` collects (depth, loop, trip, iterations of its body,
    source). `keep_rng`: count threefry's rolled loops as loops too."""
    memo = {} if memo is None else memo
    computation = computation or module.entry
    if computation in memo and tree is None:
        return memo[computation]
    total = Count()
    for op in module.computations.get(computation, []):
        if op.opcode == "while" and is_rng_loop(op) and not keep_rng:
            total.rng_iterations += trip_count(op)
            total.instructions += 1  # stands for the unrolled rounds' one fused kernel
        elif op.opcode == "while":
            trips = trip_count(op)
            body, cond = op.attr("body")[0], op.attr("condition")[0]
            if trips is None:
                total.unknown_trips += 1
            n = trips or 1
            slot = len(tree) if tree is not None else None
            inner = count(module, body, memo, tree, depth + 1, keep_rng)
            if tree is not None:
                tree.insert(slot, (depth, op.name, trips, inner.iterations, inner.instructions, source(op)))
            total.iterations += n
            total.add(inner, n)
            total.add(count(module, cond, memo, None, depth + 1, keep_rng), n + 1)
        elif op.opcode == "conditional":
            branches = op.attr("branch_computations") or op.attr("true_computation") + op.attr("false_computation")
            worst = max((count(module, b, memo, tree, depth + 1, keep_rng) for b in branches),
                        key=lambda c: c.instructions, default=Count())
            total.add(worst, 1)
            total.instructions += 1
        elif op.opcode == "call":
            for callee in op.attr("to_apply"):
                total.add(count(module, callee, memo, tree, depth, keep_rng), 1)
        elif op.opcode not in FREE:
            total.instructions += 1
            key = op.opcode
            if op.opcode == "custom-call":
                m = re.search(r'custom_call_target="([^"]+)"', op.line)
                key = f"custom-call:{m.group(1)}" if m else key
            total.by_opcode[key] = total.by_opcode.get(key, 0) + 1
    if tree is None:
        memo[computation] = total
    return total


def modules(directory: str) -> list[str]:
    """The optimized HLO text files of a dump directory (the ones XLA runs)."""
    found = sorted(glob.glob(os.path.join(directory, "*after_optimizations.txt")))
    if not found:
        raise FileNotFoundError(f"{directory}: no *after_optimizations.txt (dump with "
                                "XLA_FLAGS='--xla_dump_to=DIR --xla_dump_hlo_as_text')")
    return found


def pick(directory: str, pattern: str) -> Module:
    """The largest module whose file name contains `pattern`."""
    files = [f for f in modules(directory) if pattern in os.path.basename(f)]
    if not files:
        raise FileNotFoundError(f"{directory}: no optimized module matching {pattern!r}")
    return parse(max(files, key=os.path.getsize))


def summary(module: Module, per: float = 1.0, top: int = 12, keep_rng: bool = False) -> dict:
    tree: list = []
    c = count(module, tree=tree, keep_rng=keep_rng)
    return {
        "module": module.name, "file": os.path.basename(module.path), "per": per,
        "loop_iterations": c.iterations / per, "instructions": c.instructions / per,
        "loops_without_known_trip_count": c.unknown_trips, "rng_loop_iterations_left_out": c.rng_iterations / per,
        "top_opcodes": dict(sorted(((k, v / per) for k, v in c.by_opcode.items()), key=lambda kv: -kv[1])[:top]),
        "loops": [{"depth": d, "while": n, "trip_count": t, "body_iterations": i, "body_instructions": k, "source": src}
                  for d, n, t, i, k, src in tree],
    }


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dump", nargs="?", help="an XLA dump directory")
    p.add_argument("--module", default="", help="the largest module whose file name contains this")
    p.add_argument("--per", type=float, default=1.0, help="divide the counts by this (e.g. env steps per run)")
    p.add_argument("--tree", action="store_true", help="print the loop nest")
    p.add_argument("--keep-rng", action="store_true", help="count threefry's rolled loops (CPU only) as loops")
    p.add_argument("--pair", nargs=6, metavar=("DIR_A", "MODULE_A", "PER_A", "DIR_B", "MODULE_B", "PER_B"),
                   help="two modules side by side, each per its own divisor")
    p.add_argument("--out", default=None)
    return p


def main(argv=None) -> int:
    p = parser()
    args = p.parse_args(argv)
    try:
        if args.pair:
            a_dir, a_mod, a_per, b_dir, b_mod, b_per = args.pair
            rows = [summary(pick(a_dir, a_mod), float(a_per), keep_rng=args.keep_rng),
                    summary(pick(b_dir, b_mod), float(b_per), keep_rng=args.keep_rng)]
        elif args.dump:
            files = [pick(args.dump, args.module)] if args.module else [parse(f) for f in modules(args.dump)]
            rows = [summary(m, args.per, keep_rng=args.keep_rng) for m in files]
        else:
            p.error("give a dump directory or --pair")
    except (OSError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for row in rows:
        print(f"{row['file']}: {row['loop_iterations']:,.1f} loop iterations and {row['instructions']:,.1f} "
              f"instructions per 1/{row['per']:g} of a run; loops without a known trip count: "
              f"{row['loops_without_known_trip_count']}; threefry loop iterations left out: "
              f"{row['rng_loop_iterations_left_out']:,.1f}")
        print("  " + ", ".join(f"{k} {v:,.1f}" for k, v in row["top_opcodes"].items()))
        if args.tree or args.pair:
            for loop in row["loops"]:
                where = re.sub(r"jit\(one\)/|closed_call/|/body|while/", "", loop["source"])[-90:]
                print(f"  {'  ' * loop['depth']}{loop['while']}: trip {loop['trip_count']}, "
                      f"{loop['body_iterations']:,.0f} nested iterations and {loop['body_instructions']:,.0f} "
                      f"instructions per trip  [{where}]")
    if len(rows) == 2 and args.pair:
        a, b = rows
        print(f"per unit: loop iterations {a['loop_iterations']:,.1f} vs {b['loop_iterations']:,.1f}, "
              f"instructions {a['instructions']:,.1f} vs {b['instructions']:,.1f}")
    write_json(args.out, {"benchmark": "hlo_loops", "environment": environment(), "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
