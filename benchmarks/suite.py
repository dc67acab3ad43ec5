"""The GPU measurements of benchmarks/results/ as named stages, each a list of benchmark runs.

    python benchmarks/suite.py --list                      # the stages and their commands
    python benchmarks/suite.py profile ab seeds --tag h100 # run stages in order
    python benchmarks/suite.py all --dry-run               # print every command, run none
    python benchmarks/suite.py fast_a:2 --tag h100         # a stage's second run alone

Every run is its own process (XLA flags are read once per process), writes its JSON to
benchmarks/results/<name>_<tag>.json, and is stopped after --timeout seconds if it runs
longer (bench_train keeps the rows finished by then, and the compile and chunk times of a run
cut part-way, as a row marked `partial`). The stages:

- profile: a jax.profiler trace of one training chunk, summarized (where the iteration goes).
- profile_pair: jaxsac's chunk past warm-up (50 iterations) and Brax's SAC's second epoch (68
  iterations) traced in one process, each summarized per iteration, and compared
  (`profile_comparison`: kernels, command buffers, while/cond thunks, memcpys per iteration;
  estimated 2.5-3.5 min on an H100, not measured).
- ab: short halfcheetah runs (100k steps) that differ in one setting each: the default,
  CUDA-graph command buffers over loops and conditionals, the same in concurrent scheduling,
  autotuning off.
- seeds: the full run with 1 and with 32 agents vmapped, one process each.
- divergence: 300k steps of the run with 32 agents vmapped, at the v2 paper's temperature
  settings (target entropy -|A|, temperature learning rate 6e-4, log-std clamped to [-20, 2];
  the benchmark's defaults until 2026-12-17, hence the arm's name), at Brax's (target entropy
  -|A|/2, temperature learning rate 3e-4) with the log-std clamped at log 0.001, and at
  Brax's with its softplus std (at least 0.001; the default now): how many agents' critics
  diverge under each.
- update: updates/s of v1 and v2 at batch 256 and 512 with 1, 8 and 32 agents, with PyTorch.
- update_profile: a trace of v1 updates at batch 256 (1 and 32 agents): kernels per update.
- compile_init: a run's compile with init beside the chunk and evaluation, and after them (`--init-after`).
- hlo_pair: jaxsac's and Brax's programs as the GPU compiles them, dumped, and `hlo_loops.py`'s
  census of both per iteration (loop-body executions, instructions by kind; about 3 min).
- update_large: one agent's v2 and v1 updates at batch 256, 8,192 and 32,768 (samples/s), float32 and
  bfloat16 matrix products, with eager PyTorch; update_large_v2 is its v2 rows alone.
- update_ab: updates/s with XLA's Triton matrix products off (cuBLAS), at 1 and 32 agents.
- floor: the env alone at 128 and 4,096 envs (one and 32 agents' worth), 200-step rollouts.
- side: jaxsac (3 vmapped seeds) and Brax's SAC (seeds 0, 1, 2), full run, side by side, each
  evaluating once at the end (Brax's default five evaluations are work jaxsac's run skips).
- sps_pair: jaxsac and Brax's SAC at Brax's configuration, 300k steps each in one process, for
  the training env steps/s ratio (compile and evaluation taken out of both; about 200 s).
- num_envs: the env alone and jaxsac at 4096 down to 128 envs, 1M steps (the shortest runs
  first, so a run stopped part-way keeps the most rows).
- seed_sweep: jaxsac with 1, 8 and 32 agents, then 64 in a process of its own, 100k-step runs
  (on an H200 the four took about 6 minutes in all; the full run with 64 agents would take
  about 20).
- ttr_a, ttr_b: time to return, the full run, every run evaluated on 128 episodes: ttr_a is
  jaxsac's `brax-halfcheetah` run with 3 agents vmapped, evaluated every 100k env steps, and
  Brax's seed 0, evaluated once at the end; ttr_b is Brax's seeds 2 (once at the end) and 1
  (every 100k steps, 11 evaluations). Each stage is meant to fit one process of under 10
  minutes (about 530 and 550 s on an H100): three Brax runs at 11 evaluations (about 320 s
  each) and jaxsac's (about 300 s) need 1,260 s, so two of the three Brax seeds evaluate only
  at the end, which is what R, their mean final return, needs. `benchmarks/ttr.py` reads both
  files.
- ttr_b_once: ttr_b's seeds 1 and 2 both evaluated once, at the end (about 380 s on an H100),
  for a call with too little time left for ttr_b; Brax's times to R are then upper bounds.
- ttr_brax_1, ttr_brax_02: the Brax side split for short calls: seed 1 evaluated every 100k steps
  (about 320 s on an H100), then seeds 0 and 2 once at the end (about 380 s); with a fast_a run
  in the first call, that call alone is a side-by-side time to return (R from one seed until
  the second call gives the other two).
- population_64: Brax's seed 0 (one evaluation), then jaxsac's 64 agents of the same full run in
  a process of its own; with `--timeout 380` Brax finishes (about 190 s on an H100) and jaxsac
  leaves a partial row of about 8 chunks, whose steady chunk time projects its 1M-step
  wall-clock for the per-agent ratio against Brax's (item 4 of the time-to-return issue).
- fast_a: the fast recipe's candidates (FAST_CANDIDATES), each 3 agents vmapped, 1M steps,
  evaluated as in ttr_a; `benchmarks/ttr.py` with the ttr files picks the fastest to R.
  Estimated on an H100 from the floors and update rates: 150-210 s each, about 560 s in all.
- pg_jax_floor: MuJoCo Playground's CheetahRun on MJX-JAX (bench_playground.py), the env alone: raw
  at 128, 1,024, 4,096 envs, Brax's training wrapper and jaxsac's env at 128 (2 processes; ~6 min).
- pg_jax_a: CheetahRun, MJX-JAX, `playground-dmc` config, 1M steps, evaluated every 100k on 128
  episodes: jaxsac's 3 vmapped seeds, then Brax's SAC seed 0, in one process (~5-7.5 min).
- pg_jax_b: the same, Brax's SAC seeds 1 and 2 (~5-7 min).
- pg_warp_floor: the floor on MuJoCo Warp (CUDA GPU only); first, as it fills Warp's kernel cache.
- pg_warp_a: pg_jax_a on Warp (~ as MJX-JAX, less XLA compile, plus any cold Warp kernel compile).
- pg_warp_b: pg_jax_b on Warp. (Estimates: H100, not measured; compile as on the 2-core CPU, about
  1.5 min per Brax run, and 2-4 ms per step of 128 envs; run with --timeout 540.)
- pg_reset: a 2-agent population of CheetahRun (128 envs each) with the agents' shared reset
  decision against one per agent (bench_reset.py), MJX-JAX then Warp (~4 compiles, ~6 min).
- pg_warp_prep, pg_warp_tune, pg_warp_pick, pg_warp_tune2, pg_warp_pick2, pg_warp_tune3,
  pg_warp_env_<env>, pg_warp_pop, pg_warp_single[_<env>], pg_warp_single_choice2[_<env>],
  pg_warp_single_d1[_<env>], pg_warp_same_<env>, pg_warp_brax_printed_<env>, pg_warp_cached,
  pg_jax_fast, pg_setup_<physics>:
  the time-to-return table of the fast preset on MuJoCo Warp (`ttr_stages` says what each runs;
  `bench_playground.py --table` reads their files). On an H100: pg_warp_env_cheetahrun about
  5.5 min, WalkerRun's about 7 (its physics is 3x slower); the first Warp run of an env compiles
  Warp's kernels for it (over 60 s cold), so give pg_warp_prep --timeout 150 or more.
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
import tempfile
from typing import NamedTuple

ROOT = __file__.rsplit("/benchmarks/", 1)[0]
COMMAND_BUFFERS = "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
CONCURRENT = COMMAND_BUFFERS + " --xla_gpu_command_buffer_scheduling_mode=CONCURRENT"
SHORT = ["--impl", "jaxsac", "--total-steps", "100000", "--chunk-steps", "50000", "--eval-episodes", "16",
         ]
COMPILE_ONLY = ["--impl", "jaxsac", "--total-steps", "50000", "--chunk-steps", "50000", "--eval-episodes", "16"]
UPDATE_AB = ["--algos", "v1", "v2", "--batches", "256", "512", "--seeds", "1", "32", "--updates", "1000",
             "--torch", "none"]
DIVERGENCE = ["--impl", "jaxsac", "--num-seeds", "32", "--total-steps", "300000", "--chunk-steps", "50000",
              "--eval-episodes", "16", "--eval-every", "300000"]
# The stages written before time-to-return evaluate once, at the end, as their results did.
ONCE = ["--eval-every", "1000000"]
# The v2 paper's temperature and std for halfcheetah (|A| = 6), against the defaults (Brax's).
PAPER_TEMPERATURE = ["--target-entropy", "-6", "--alpha-lr", "6e-4", "--log-std-min", "-20", "--log-std-param", "clip"]
TTR = ["--eval-every", "100000", "--eval-episodes", "128"]
# Candidates of the fast recipe for halfcheetah (Brax's config but for these values), the most
# likely to cut the time first: 1,024 envs with 128 updates of 1,024 (half Brax's updates per env
# step, twice its batch), 1,024 envs with 64 of 2,048, and 512 envs with Brax's own ratio of
# updates to env steps (0.25) and batch.
FAST_CANDIDATES = [
    ("e1024_b1024_u128", ["--num-envs", "1024", "--batch-size", "1024", "--updates-per-iteration", "128",
                          "--q-layer-norm"]),
    ("e1024_b2048_u64", ["--num-envs", "1024", "--batch-size", "2048", "--updates-per-iteration", "64",
                         "--lr", "1e-3", "--q-layer-norm"]),
    ("e512_b512_u128", ["--num-envs", "512", "--batch-size", "512", "--updates-per-iteration", "128"]),
]


class Run(NamedTuple):
    name: str  # the results file is <name>_<tag>.json
    script: str  # bench_train or bench_update
    argv: list[str]
    xla_flags: str = ""
    # Runs of one stage that share a group run side by side, each on a share of the GPU's memory
    # (for results whose times do not count, such as Brax's seeds that only give R).
    group: str = ""
    # Environment variables set for this run alone, as (name, value) pairs.
    env: tuple = ()


# The time-to-return table on Playground's DM Control Suite (MuJoCo Warp): its envs (HopperHop or,
# where Brax's return there is a random policy's, ReacherHard: `pg_pick.py fourth-env`) and the fast
# recipe's candidate shapes (one program each, its learning rates a population inside it).
TTR_ENVS = ("CheetahRun", "WalkerRun", "FingerSpin", "HopperHop", "ReacherHard")
FAST_SHAPES = {
    "e1024_b2048_u8": ["num_envs=1024", "batch_size=2048", "updates_per_iteration=8"],
    "e1024_b2048_u16": ["num_envs=1024", "batch_size=2048", "updates_per_iteration=16"],
    "e1024_b4096_u8": ["num_envs=1024", "batch_size=4096", "updates_per_iteration=8"],
}
FAST_MEMBERS = '[{"policy_lr": 0.001, "q_lr": 0.001}, {"policy_lr": 0.002, "q_lr": 0.002}]'
# pg_warp_tune2: 4 agents vmapped at the fast preset's shape (4x one agent's arithmetic per
# update) took 1.84x one agent's time per chunk on an H100, so one agent's updates are partly
# bound by latency: a larger batch or network per update costs less than its arithmetic. Does it
# buy fewer env steps to R than it costs? The current preset first.
FAST_SHAPES_2 = {
    "e1024_b2048_u16": FAST_SHAPES["e1024_b2048_u16"],
    "e1024_b4096_u16": ["num_envs=1024", "batch_size=4096", "updates_per_iteration=16"],
    "e1024_b8192_u16": ["num_envs=1024", "batch_size=8192", "updates_per_iteration=16"],
    "e1024_b4096_u16_h512": ["num_envs=1024", "batch_size=4096", "updates_per_iteration=16", "hidden_sizes=[512, 512]"],
}
# pg_warp_tune3: the gradient steps to R hardly moved with the batch (pg_warp_tune2, H200,
# 2026-12-25); do more updates per env step, or fewer envs per update, buy fewer env steps to R?
FAST_SHAPES_3 = {
    "e1024_b2048_u32": ["num_envs=1024", "batch_size=2048", "updates_per_iteration=32"],
    "e512_b2048_u16": ["num_envs=512", "batch_size=2048", "updates_per_iteration=16"],
}
FAST_MEMBERS_3 = '[{"policy_lr": 0.001, "q_lr": 0.001}, {"policy_lr": 0.0005, "q_lr": 0.0005}]'
# The fast preset before its policy delay (every update steps the policy and the temperature, at
# Playground's learning rates): what the tuning stages above ran, and pg_warp_single_d1's label fast-d1.
FAST_D1 = ["policy_delay=1", "policy_lr=0.001", "alpha_lr=0.0003"]
FAST_CHUNK = ["--chunk-steps", "65536"]


def ttr_stages() -> dict[str, list[Run]]:
    """pg_warp_prep (floors and random-policy returns; Warp's kernels compiled for every env),
    pg_warp_tune (the fast recipe's shapes on CheetahRun), pg_warp_pick (their ranking against
    CheetahRun's R), pg_warp_tune2 and pg_warp_pick2 (larger batches and networks per update),
    pg_warp_env_<env> (one env's row of the table), pg_warp_same_<env> (the fast preset's seeds
    one per process, then Brax's timed seed 0: both sides' times from one session),
    pg_warp_brax_printed_<env> (Brax's timed seed 0 printing Warp's messages), pg_warp_pop
    (16 and 64 agents of playground-dmc, and one agent), pg_setup_<physics> (setup's phases)."""
    warp = ["--physics", "warp"]
    floor = ["--arm", "floor", *warp, "--floor-steps", "200", "--floor-variants", "raw", "jaxsac_env", "--random-return"]
    out = {"pg_warp_prep": [Run(f"pg_prep_{env.lower()}", "bench_playground",
                                [*floor, "--env", env, "--num-envs", *(["128", "1024", "4096"] if env == "CheetahRun" else ["1024"])])
                            for env in TTR_ENVS]}

    def tune(prefix: str, shapes: dict[str, list[str]], total_steps: int, members: str = FAST_MEMBERS) -> list[Run]:
        # 4 agents x 1,024 envs in one contact pool: twice CheetahRun's 100,000 (sized for 2,048 envs).
        return [Run(f"{prefix}_{name}", "bench_playground",
                    ["--arm", "jaxsac", *warp, "--env", "CheetahRun", "--preset", "fast", "--set", *FAST_D1, *sets,
                     "--members", members, "--num-seeds", "2", "--total-steps", str(total_steps),
                     "--eval-every", "262144", "--eval-episodes", "64", "--naconmax", "200000", *FAST_CHUNK])
                for name, sets in shapes.items()]

    out["pg_warp_tune"] = tune("pg_tune", FAST_SHAPES, 4_194_304)
    out["pg_warp_pick"] = [Run("pg_fast_choice", "pg_pick",
                               ["fast", *[f"benchmarks/results/pg_tune_{n}_{{tag}}.json" for n in FAST_SHAPES],
                                "--brax", *[f"benchmarks/results/pg_{kind}_{{tag}}.json" for kind in
                                            ("ttr_cheetahrun_brax0", "rseeds_cheetahrun_1", "rseeds_cheetahrun_2")]])]
    # The same for FAST_SHAPES_2, to 3.1M steps (the fast preset's budget); R from the H100's Brax
    # runs of CheetahRun already kept (pg_warp_pick2 reads them by name, not by tag).
    out["pg_warp_tune2"] = tune("pg_tune2", FAST_SHAPES_2, 3_145_728)
    out["pg_warp_pick2"] = [Run("pg_fast_choice2", "pg_pick",
                                ["fast", *[f"benchmarks/results/pg_tune2_{n}_{{tag}}.json" for n in FAST_SHAPES_2],
                                 "--brax", *[f"benchmarks/results/pg_{kind}.json" for kind in
                                             ("ttr_cheetahrun_brax0_h100", "rseeds_cheetahrun_2_h100",
                                              "ttr_cheetahrun_brax0_h100_dec25")]])]
    out["pg_warp_tune3"] = tune("pg_tune3", FAST_SHAPES_3, 2_097_152, FAST_MEMBERS_3)
    # One env's row of the table: Brax's seeds 1 and 2 side by side (R only; they also compile
    # Warp's kernels for the env before anything is timed; more than three side by side starved
    # each other past 160 s on an H100), Brax's seed 0 timed, the fast preset's and playground-dmc's
    # 3 seeds. CheetahRun's also runs HopperHop's Brax seed 0 beside them, for pg_pick's fourth env.
    for env in TTR_ENVS:
        low = env.lower()
        full = ["--physics", "warp", "--env", env, "--eval-episodes", "128"]
        beside = [(env, 1), (env, 2)] + ([("HopperHop", 0)] if env == "CheetahRun" else [])
        out[f"pg_warp_env_{low}"] = [
            *[Run(f"pg_rseeds_{e.lower()}_{seed}", "bench_playground",
                  ["--arm", "brax", *warp, "--env", e, "--brax-seeds", str(seed), "--total-steps", "1000000",
                   "--eval-every", "1000000", "--eval-episodes", "128", "--concurrent"], group="r")
              for e, seed in beside],
            Run(f"pg_ttr_{low}_brax0", "bench_playground",
                ["--arm", "brax", *full, "--brax-seeds", "0", "--total-steps", "1000000", "--eval-every", "100000"]),
            Run(f"pg_ttr_{low}_fast", "bench_playground",
                ["--arm", "jaxsac", *full, "--preset", "fast", "--num-seeds", "3",
                 "--total-steps", "3145728", "--eval-every", "262144", *FAST_CHUNK]),
            Run(f"pg_ttr_{low}_dmc", "bench_playground",
                ["--arm", "jaxsac", *full, "--num-seeds", "3", "--total-steps", "1000000", "--eval-every", "100000"])]
    # 64 agents x 128 envs hold 8,192 CheetahRun envs in one contact pool: 4x the env config's.
    once = ["--total-steps", "1000000", "--eval-every", "1000000", "--eval-episodes", "16"]
    out["pg_warp_pop"] = [*[Run(f"pg_pop_{n}", "bench_playground",
                                ["--arm", "jaxsac", *warp, "--env", "CheetahRun", "--num-seeds", str(n), *once,
                                 *(["--naconmax", "400000"] if n > 16 else [])]) for n in (16, 64)],
                          Run("pg_pop_brax0", "bench_playground",
                              ["--arm", "brax", *warp, "--env", "CheetahRun", "--brax-seeds", "0", *once]),
                          # One agent, last so that the stage's earlier runs keep their numbers (STAGE:K).
                          Run("pg_pop_1", "bench_playground",
                              ["--arm", "jaxsac", *warp, "--env", "CheetahRun", "--num-seeds", "1", *once])]
    # The fast preset's CheetahRun row twice with one JAX compilation cache, empty at the first
    # run (the suite's own directory): the second is what a repeated `jaxsac train`, whose cache
    # is on by default, pays to reach R.
    cache = os.path.join(tempfile.gettempdir(), f"jaxsac-suite-jax-cache-{os.getpid()}")
    fast = next(r for r in out["pg_warp_env_cheetahrun"] if r.name == "pg_ttr_cheetahrun_fast")
    out["pg_warp_cached"] = [fast._replace(name=f"pg_cached_cheetahrun_fast_{i}", env=(("JAX_COMPILATION_CACHE_DIR", cache),))
                             for i in (1, 2)]
    # The fast preset's CheetahRun seeds one per process, in turn, as Brax's are run: seed 0 finds
    # the cache empty, seeds 1 and 2 find its programs (a seed is a traced value, not a shape).
    # pg_warp_single_<env>: the same on another env of the table.
    single = os.path.join(tempfile.gettempdir(), f"jaxsac-suite-jax-cache-single-{os.getpid()}")
    same = os.path.join(tempfile.gettempdir(), f"jaxsac-suite-jax-cache-same-{os.getpid()}")
    for env in TTR_ENVS:
        stage = "pg_warp_single" + ("" if env == "CheetahRun" else f"_{env.lower()}")
        out[stage] = [fast._replace(name=f"pg_single_{env.lower()}_fast_{seed}",
                                    argv=["--arm", "jaxsac", "--physics", "warp", "--env", env, "--eval-episodes", "128",
                                          "--preset", "fast", "--num-seeds", "1", "--seed", str(seed),
                                          "--total-steps", "3145728", "--eval-every", "262144", *FAST_CHUNK],
                                    env=(("JAX_COMPILATION_CACHE_DIR", single),))
                      for seed in (0, 1, 2)]
        # The same with pg_warp_pick2's choice over the preset (its fields file; label choice2).
        out[stage.replace("pg_warp_single", "pg_warp_single_choice2")] = [
            run._replace(name=run.name.replace("_fast_", "_choice2_"),
                         argv=[*run.argv, "--set-file", "benchmarks/results/pg_fast_choice2_{tag}.json",
                               "--label", "choice2"])
            for run in out[stage]]
        # The same-session row of the table: these three seeds (a cache of their own, so that seed
        # 0 is a first run), then Brax's seed 0 timed (the env's Warp kernels built by then): one
        # card and one session for both sides' times.
        brax0 = next(r for r in out[f"pg_warp_env_{env.lower()}"] if r.name == f"pg_ttr_{env.lower()}_brax0")
        out[f"pg_warp_same_{env.lower()}"] = [
            *[run._replace(name=run.name.replace("pg_single_", "pg_same_"), env=(("JAX_COMPILATION_CACHE_DIR", same),))
              for run in out[stage]],
            brax0._replace(name=f"pg_same_{env.lower()}_brax0")]
        # Brax's seed 0 printing MuJoCo Warp's overflow messages, as Playground leaves them and as
        # Brax's rows before --brax-warp-messages ran, for 400k steps: its epochs against the
        # quiet run's (pg_warp_same_<env>) say what the prints cost Brax.
        out[f"pg_warp_brax_printed_{env.lower()}"] = [
            Run(f"pg_printed_{env.lower()}_brax0", "bench_playground",
                ["--arm", "brax", "--physics", "warp", "--env", env, "--eval-episodes", "128", "--brax-seeds", "0",
                 "--total-steps", "400000", "--eval-every", "100000", "--brax-warp-messages", "printed"])]
        # The same with the preset as it was before its policy delay (label fast-d1).
        out[stage.replace("pg_warp_single", "pg_warp_single_d1")] = [
            run._replace(name=run.name.replace("_fast_", "_fastd1_"), argv=[*run.argv, "--set", *FAST_D1, "--label", "fast-d1"])
            for run in out[stage]]
    # CheetahRun on MJX-JAX: Brax's seed 2 timed (its seeds 0 and 1 ran on 2026-12-22 for R), then
    # the fast preset's 3 seeds.
    jax_full = ["--physics", "jax", "--env", "CheetahRun", "--eval-episodes", "128"]
    out["pg_jax_fast"] = [
        Run("pg_ttr_cheetahrun_jax_brax2", "bench_playground",
            ["--arm", "brax", *jax_full, "--brax-seeds", "2", "--total-steps", "1000000", "--eval-every", "100000"]),
        fast._replace(name="pg_ttr_cheetahrun_jax_fast", argv=["--arm", "jaxsac", *jax_full, "--preset", "fast",
                                                               "--num-seeds", "3", "--total-steps", "3145728",
                                                               "--eval-every", "262144", *FAST_CHUNK])]
    # Setup's phases (bench_setup.py), twice each: the second run finds Warp's kernels cached.
    for physics in ("jax", "warp"):
        out[f"pg_setup_{physics}"] = [Run(f"pg_setup_cheetahrun_{physics}_{i}", "bench_setup",
                                          ["--env", "CheetahRun", "--impl", physics, *(["--compile"] if i == 2 else [])])
                                      for i in (1, 2)]
    return out


def playground_stages(physics: str) -> dict[str, list[Run]]:
    """The pg_<physics>_* stages: Playground's CheetahRun on MJX-JAX ("jax") or MuJoCo Warp ("warp")."""
    env = ["--env", "CheetahRun", "--physics", physics]
    floor = ["--arm", "floor", *env, "--floor-steps", "200", "--floor-variants"]
    full = [*env, "--total-steps", "1000000", *TTR]
    return {
        f"pg_{physics}_floor": [
            Run(f"pg_floor_cheetahrun_{physics}", "bench_playground", [*floor, "raw", "--num-envs", "128", "1024", "4096"]),
            Run(f"pg_floor_wrapped_cheetahrun_{physics}", "bench_playground",
                [*floor, "brax_wrapped", "jaxsac_env", "--num-envs", "128"])],
        f"pg_{physics}_a": [Run(f"pg_cheetahrun_{physics}_a", "bench_playground",
                                ["--arm", "jaxsac", "brax", *full, "--num-seeds", "3", "--brax-seeds", "0"])],
        f"pg_{physics}_b": [Run(f"pg_cheetahrun_{physics}_b", "bench_playground",
                                ["--arm", "brax", *full, "--brax-seeds", "1", "2"])],
    }


HLO_DUMP = os.path.join(tempfile.gettempdir(), "jaxsac-hlo-dump")


def stages() -> dict[str, list[Run]]:
    trace = os.path.join(tempfile.gettempdir(), "jaxsac-trace")
    return {
        "profile": [Run("profile_halfcheetah", "bench_train",
                        ["--impl", "jaxsac", "--total-steps", "25600", "--chunk-steps", "6400", "--eval-episodes", "16",
                         "--profile", trace])],
        "profile_pair": [Run("profile_pair_halfcheetah", "bench_train",
                             ["--impl", "jaxsac", "brax", "--total-steps", "25600", "--chunk-steps", "6400",
                              "--brax-evals", "3", "--eval-every", "1000000", "--eval-episodes", "16",
                              "--profile", os.path.join(tempfile.gettempdir(), "jaxsac-brax-trace")])],
        # Init compiled beside the chunk and evaluation (the library's) against after them, one
        # chunk of one agent, each arm twice in alternation (compile time only differs).
        "compile_init": [Run(f"compile_init_{arm}_{i}", "bench_train", [*COMPILE_ONLY, *flags])
                         for i in (1, 2) for arm, flags in (("after", ["--init-after"]), ("beside", []))],
        # Both programs compiled for the GPU and dumped, then their loops and instructions per
        # iteration side by side (jaxsac: 6,400 / 128 = 50 iterations per chunk; Brax: its epoch's
        # ceil((25,600 - 8,192) / (2 x 128)) = 68).
        "hlo_pair": [Run("hlo_dump_pair", "bench_train",
                         ["--impl", "jaxsac", "brax", "--total-steps", "25600", "--chunk-steps", "6400",
                          "--brax-evals", "3", "--eval-every", "1000000", "--eval-episodes", "16"],
                         f"--xla_dump_to={HLO_DUMP} --xla_dump_hlo_as_text"),
                     Run("hlo_loops_pair", "hlo_loops", ["--pair", HLO_DUMP, "jit_run_chunk", "50", HLO_DUMP, "jit__fun", "68"])],
        "ab": [
            Run("ab_default", "bench_train", SHORT),
            Run("ab_command_buffers", "bench_train", SHORT, COMMAND_BUFFERS),
            Run("ab_concurrent", "bench_train", SHORT, CONCURRENT),
            Run("ab_autotune0", "bench_train", SHORT, "--xla_gpu_autotune_level=0"),
        ],
        "seeds": [Run(f"train_halfcheetah_{n}seed{'s' if n > 1 else ''}", "bench_train",
                      ["--impl", "jaxsac", "--num-seeds", str(n), *ONCE]) for n in (1, 32)],
        "divergence": [
            Run("divergence_default_32seeds", "bench_train", [*DIVERGENCE, *PAPER_TEMPERATURE]),
            Run("divergence_braxtemp_clip_32seeds", "bench_train", [*DIVERGENCE, "--log-std-param", "clip"]),
            Run("divergence_braxtemp_softplus_32seeds", "bench_train", DIVERGENCE),
        ],
        "update": [Run("update", "bench_update", [])],
        # Kernels per update and the longest of them, for one and 32 agents; the compiled
        # programs' text goes beside the trace.
        "update_profile": [Run("update_profile", "bench_update",
                               ["--algos", "v1", "--batches", "256", "--seeds", "1", "32", "--updates", "500",
                                "--torch", "none", "--profile", trace + "-update", "--hlo", trace + "-update"])],
        # Large batches, one agent (samples/s = batch x updates/s), against eager PyTorch.
        "update_large": [Run("update_large", "bench_update",
                             ["--algos", "v2", "v1", "--batches", "256", "8192", "32768", "--seeds", "1",
                              "--updates", "500", "--matmul-dtypes", "float32", "bfloat16",
                              "--torch", "eager", "--torch-updates", "100"])],
        # update_large's v2 rows alone (about a third of its compiles), for a call with little time.
        "update_large_v2": [Run("update_large_v2", "bench_update",
                                ["--algos", "v2", "--batches", "256", "8192", "32768", "--seeds", "1",
                                 "--updates", "500", "--matmul-dtypes", "float32", "bfloat16",
                                 "--torch", "eager", "--torch-updates", "100"])],
        "update_ab": [
            Run("update_cublas", "bench_update", UPDATE_AB, "--xla_gpu_enable_triton_gemm=false"),
        ],
        "floor": [Run("floor_128_4096", "bench_train",
                      ["--impl", "floor", "--num-envs", "128", "4096", "--floor-steps", "200"])],
        "side": [Run("train_halfcheetah_side_by_side_3seeds", "bench_train",
                     ["--impl", "floor", "jaxsac", "brax", "--num-seeds", "3", "--brax-seeds", "0", "1", "2",
                      "--brax-evals", "1", *ONCE])],
        # Training env steps/s at Brax's configuration, ours against Brax's, one process: 300k
        # steps each (Brax's three epochs give its compile apart from its rate; about 200 s).
        "sps_pair": [Run("train_halfcheetah_sps_pair", "bench_train",
                         ["--impl", "jaxsac", "brax", "--total-steps", "300000", "--chunk-steps", "50000",
                          "--brax-evals", "3", "--eval-episodes", "16", *ONCE])],
        "num_envs": [Run("train_halfcheetah_num_envs", "bench_train",
                         ["--impl", "floor", "jaxsac", "--num-envs", "4096", "2048", "512", "128", "--floor-steps", "200",
                          *ONCE])],
        "seed_sweep": [Run("train_halfcheetah_seed_sweep", "bench_train", [*SHORT, "--num-seeds", "1", "8", "32"]),
                       Run("train_halfcheetah_seed_sweep_64", "bench_train", [*SHORT, "--num-seeds", "64"])],
        "ttr_a": [Run("ttr_halfcheetah_a", "bench_train",
                      ["--impl", "jaxsac", "brax", "--num-seeds", "3", "--brax-seeds", "0", "--brax-evals", "1", *TTR])],
        "ttr_b": [Run("ttr_halfcheetah_b", "bench_train",
                      ["--impl", "brax", "--brax-seeds", "2", "1", "--brax-evals", "1", "11", *TTR])],
        # ttr_b where a call has under ~450 s: R's two other seeds, each evaluated once at the end.
        "ttr_b_once": [Run("ttr_halfcheetah_b_once", "bench_train",
                           ["--impl", "brax", "--brax-seeds", "1", "2", "--brax-evals", "1", *TTR])],
        # ttr_b split for calls of little time: Brax's seed 1 evaluated every 100k (its curve, for
        # Brax's time to R), and seeds 0 and 2 once at the end (with seed 1, R's three seeds).
        "ttr_brax_1": [Run("ttr_halfcheetah_brax_1", "bench_train",
                           ["--impl", "brax", "--brax-seeds", "1", "--brax-evals", "11", *TTR])],
        "ttr_brax_02": [Run("ttr_halfcheetah_brax_02", "bench_train",
                            ["--impl", "brax", "--brax-seeds", "0", "2", "--brax-evals", "1", *TTR])],
        # 64 agents' full run does not fit one process of 10 minutes (about 890 s on an H200):
        # run with --timeout 380, its partial row's chunk times project the rest.
        "population_64": [Run("population_64_brax_seed0", "bench_train",
                              ["--impl", "brax", "--brax-seeds", "0", "--brax-evals", "1", *ONCE]),
                          Run("population_64_jaxsac", "bench_train",
                              ["--impl", "jaxsac", "--num-seeds", "64", "--eval-episodes", "16", *ONCE])],
        "fast_a": [Run(f"ttr_halfcheetah_fast_{name}", "bench_train",
                       ["--impl", "jaxsac", "--num-seeds", "3", *argv, *TTR]) for name, argv in FAST_CANDIDATES],
        **{name: runs for physics in ("jax", "warp") for name, runs in playground_stages(physics).items()},
        **ttr_stages(),
        "pg_reset": [Run(f"reset_cheetahrun_{physics}", "bench_reset",
                         ["--env", "CheetahRun", "--impl", physics, "--agents", "2", "--num-envs", "128",
                          "--iterations", "20"]) for physics in ("jax", "warp")],
    }


def command(run: Run, tag: str) -> list[str]:
    out = os.path.join("benchmarks", "results", f"{run.name}_{tag}.json")
    argv = [a.replace("{tag}", tag) for a in run.argv]
    return [sys.executable, os.path.join("benchmarks", f"{run.script}.py"), *argv, "--out", out]


def describe(run: Run, tag: str) -> str:
    flags = "".join(f"{k}={shlex.quote(v)} " for k, v in run.env)
    flags += f"XLA_FLAGS={shlex.quote(run.xla_flags)} " if run.xla_flags else ""
    return flags + " ".join(shlex.quote(a) for a in ["python", *command(run, tag)[1:]])


def batches(runs: list[Run]) -> list[list[Run]]:
    """The runs in order, consecutive runs of one group together."""
    out: list[list[Run]] = []
    for run in runs:
        if out and run.group and out[-1][0].group == run.group:
            out[-1].append(run)
        else:
            out.append([run])
    return out


def run_batch(batch: list[Run], tag: str, timeout) -> list[str]:
    """Runs `batch` side by side (one run: alone), each stopped after `timeout` seconds; the failed ones."""
    procs = []
    for run in batch:
        env = {**os.environ, **dict(run.env)}
        if run.xla_flags:
            env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + run.xla_flags).strip()
        if len(batch) > 1:  # each process takes the GPU memory it needs, not JAX's default 75%
            env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
        procs.append((run, subprocess.Popen(command(run, tag), cwd=ROOT, env=env)))
    failed = []
    for run, proc in procs:
        try:
            rc = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            rc = "timeout"
        if rc != 0:
            failed.append(f"{run.name} ({rc})")
    return failed


def main(argv=None) -> int:
    table = stages()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("stages", nargs="*", help=f"stages in order, or 'all': {', '.join(table)}")
    p.add_argument("--tag", default="gpu", help="suffix of the results files, e.g. the card: h100")
    p.add_argument("--timeout", type=float, default=None, help="seconds each run may take")
    p.add_argument("--dry-run", action="store_true", help="print the commands, run none")
    p.add_argument("--list", action="store_true", help="print every stage's commands")
    args = p.parse_args(argv)
    if args.list:
        for name, runs in table.items():
            print(f"{name}:")
            for run in runs:
                print("  " + describe(run, args.tag))
        return 0
    chosen = list(table) if args.stages == ["all"] else args.stages
    # STAGE:K names the stage's K-th run alone (from 1), so that one call can take part of a stage.
    for name in chosen:
        stage, _, k = name.partition(":")
        if stage in table and k.isdigit() and 1 <= int(k) <= len(table[stage]):
            table[name] = [table[stage][int(k) - 1]]
    unknown = [s for s in chosen if s not in table]
    if unknown or not chosen:
        print(f"error: unknown stage {unknown[0]!r} (STAGE or STAGE:K, K from 1); stages: {', '.join(stages())}, all"
              if unknown else f"error: name at least one stage: {', '.join(table)}, all", file=sys.stderr)
        return 2
    if args.timeout is not None and args.timeout <= 0:
        print(f"error: --timeout must be > 0, got {args.timeout}", file=sys.stderr)
        return 2
    if not args.tag or any(c in args.tag for c in "/\\ "):
        print(f"error: --tag must be a plain name, got {args.tag!r}", file=sys.stderr)
        return 2
    failed = []
    for stage in chosen:
        for batch in batches(table[stage]):
            for run in batch:
                print(f"== {stage}: {describe(run, args.tag)}" + (f" (side by side: {run.group})" if run.group else ""),
                      flush=True)
            if not args.dry_run:
                failed += run_batch(batch, args.tag, args.timeout)
    if failed:
        print("failed: " + ", ".join(failed), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
