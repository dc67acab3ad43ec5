"""The benchmark scripts run end to end at toy sizes on the CPU (their numbers are not checked:
timings belong to benchmarks/, not to tests), and write what their results files promise."""

import argparse
import json
import logging
import re
import uuid

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import bench_playground, bench_train, bench_update, plot_results, profile_summary, ttr
from jaxsac.config import ConfigError
from jaxsac.envs import playground


def test_union_of_intervals_counts_overlaps_once():
    assert profile_summary._union_ns([(0, 10), (5, 15), (20, 30), (21, 22)]) == 25
    assert profile_summary._union_ns([]) == 0


def test_long_gaps_are_counted_between_the_union_pieces():
    # pieces [0, 15) and [20, 30) and [60, 70): gaps of 5 and 30; (21, 22) sits inside a piece
    intervals = [(0, 10), (5, 15), (20, 30), (21, 22), (60, 70)]
    assert profile_summary._gaps_ns(intervals, 10) == (1, 30)
    assert profile_summary._gaps_ns(intervals, 4) == (2, 35)
    assert profile_summary._gaps_ns([], 10) == (0, 0)


@pytest.mark.slow
def test_bench_update_rows_and_torch_ratio(tmp_path):
    out = tmp_path / "update.json"
    assert bench_update.main(["--algos", "v2", "--batches", "32", "--seeds", "2", "--hidden", "16", "16",
                              "--updates", "20", "--repeats", "2", "--unroll", "2", "--torch", "eager",
                              "--torch-updates", "5", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    jax_rows = [r for r in rows if r["impl"] == "jaxsac"]
    assert [(r["seeds"], r["unroll"]) for r in jax_rows] == [(2, 2)]  # one program: the loop unrolled twice
    assert all(r["updates_per_s"] > 0 and r["vs_torch_eager"] > 0 for r in jax_rows)
    assert [r["impl"] for r in rows if r["impl"] != "jaxsac"] == ["torch-eager"]


@pytest.mark.slow
def test_bench_update_profiles_kernels_per_update_and_writes_the_compiled_program(tmp_path):
    out = tmp_path / "update.json"
    assert bench_update.main(["--algos", "v1", "--batches", "16", "--seeds", "1", "--hidden", "8",
                              "--updates", "10", "--repeats", "1", "--torch", "none",
                              "--profile", str(tmp_path / "trace"), "--hlo", str(tmp_path / "hlo"),
                              "--out", str(out)]) == 0
    row = json.loads(out.read_text())["rows"][0]
    assert row["profile"]["per_iteration"]["iterations"] == 10  # totals divided per update
    assert any(t["events"] > 0 and t["top"] for t in row["profile"]["timelines"])  # host threads on a CPU
    text = (tmp_path / "hlo" / "update_v1_b16_s1_u1.hlo.txt").read_text()
    assert "ENTRY" in text and "while" in text  # the compiled scan over the updates
    traced = (tmp_path / "hlo" / "update_v1_b16_s1_u1.lowered.txt").read_text()
    # The program as traced: XLA's optimization merges matrix products and never adds any.
    assert traced.count("stablehlo.dot_general") >= text.count(" dot(") > 0


@pytest.mark.slow
def test_bench_train_runs_brax_sac_and_times_what_lies_outside_its_epochs(tmp_path):
    out = tmp_path / "brax.json"
    # --eval-every 1024 of 2048 steps: num_evals 3 (step 0, after each of two epochs).
    assert bench_train.main(["--impl", "brax", "--env", "fast", "--total-steps", "2048",
                             "--num-envs", "8", "--batch-size", "32", "--updates-per-iteration", "1",
                             "--learning-starts", "256", "--buffer-size", "4096", "--eval-episodes", "2",
                             "--eval-every", "1024", "--out", str(out)]) == 0
    row = json.loads(out.read_text())["rows"][0]
    assert row["impl"] == "brax" and row["env_steps"] == 2048 and row["num_evals"] == 3
    assert len(row["progress_s"]) == 3 == len(row["curve"])  # one progress call per evaluation
    assert row["progress_s"] == sorted(row["progress_s"]) and row["progress_s"][-1] <= row["total_s"]
    assert 0 < row["outside_training_s"] < row["total_s"]
    assert all(r == r for r in (c["eval_return"] for c in row["curve"]))  # finite, not NaN
    # The time-to-return curve: Brax's own times at each evaluation, and the same subtraction
    # of evaluation seconds as jaxsac's.
    curve = row["eval_curve"]
    assert [p["env_steps"] for p in curve] == [c["env_steps"] for c in row["curve"]] == [0, 1152, 2048]
    assert [p["eval_return"] for p in curve] == [c["eval_return"] for c in row["curve"]]
    assert curve[0]["training_walltime"] is None and 0 < curve[1]["training_walltime"] < curve[2]["training_walltime"]
    assert [p["wall_s"] for p in curve] == pytest.approx(row["progress_s"])
    assert all(p["eval_s"] > 0 and 0 <= p["eval_compile_s"] <= p["eval_s"] + 1e-6 for p in curve)
    evaluated = 0.0
    for p in curve:
        evaluated += p["eval_s"]
        assert p["train_wall_s"] == pytest.approx(p["wall_s"] - evaluated)
    assert row["evals"] == 3 and row["eval_s"] == pytest.approx(evaluated)
    # JAX's own compile events: the first epoch compiles, the second finds it compiled.
    assert 0 < row["compile_measured_s"] <= row["total_s"]
    first, second = row["epoch_compile_measured_s"]
    assert first > 0 and second < first
    assert row["train_env_steps_per_s_per_agent"] > 0 and row["compile_s"] is not None


def test_brax_evaluations_default_to_every_eval_every_steps_and_may_differ_per_seed():
    def evals(*argv):
        return bench_train.brax_num_evals(bench_train.parser().parse_args(list(argv)))

    assert evals() == [11]  # 1M steps, every 100k, and step 0
    assert evals("--eval-every", "250000", "--brax-seeds", "0", "1") == [5, 5]
    assert evals("--eval-every", "2000000") == [1]  # only at the end
    assert evals("--brax-seeds", "2", "1", "--brax-evals", "1", "11") == [1, 11]
    for argv, message in [(("--brax-seeds", "0", "1", "2", "--brax-evals", "1", "11"), "one per --brax-seeds"),
                          (("--brax-evals", "0"), ">= 1")]:
        with pytest.raises(ConfigError, match=message):
            evals(*argv)


def test_compile_clock_counts_overlapping_compile_events_once():
    clock = bench_train.CompileClock()
    clock.intervals = [(0.0, 10.0), (5.0, 15.0), (20.0, 30.0), (21.0, 22.0)]
    assert clock.within() == 25.0
    assert clock.within(8.0, 25.0) == pytest.approx(12.0)  # 8-15 and 20-25
    assert clock.within(15.0, 20.0) == 0.0
    clock(bench_train.COMPILE_EVENTS[2], 2.0)
    clock("/jax/some/other/event", 5.0)  # not a compile
    assert len(clock.intervals) == 5


@pytest.mark.slow
def test_bench_train_records_jaxsac_eval_returns_against_wall_clock(tmp_path):
    out = tmp_path / "train.json"
    # 500-step chunks (125 iterations of 4 envs), an evaluation every 1,000 steps: 3 of them.
    assert bench_train.main(["--impl", "jaxsac", "--env", "Pendulum-v1", "--backend", "none", "--num-envs", "4",
                             "--num-seeds", "2", "--total-steps", "3000", "--chunk-steps", "500", "--eval-every", "1000",
                             "--learning-starts", "500", "--batch-size", "32", "--buffer-size", "4000",
                             "--updates-per-iteration", "1", "--eval-episodes", "2", "--hidden", "16", "16",
                             "--out", str(out)]) == 0
    (row,) = json.loads(out.read_text())["rows"]
    curve = row["eval_curve"]
    assert row["eval_every"] == 1000 and [p["env_steps"] for p in curve] == [1000, 2000, 3000]
    evaluated = 0.0
    for p in curve:
        assert len(p["eval_returns"]) == 2 and p["eval_return_mean"] == pytest.approx(sum(p["eval_returns"]) / 2)
        assert p["eval_s"] > 0
        evaluated += p["eval_s"]
        assert p["train_wall_s"] == pytest.approx(p["wall_s"] - evaluated)
    assert [p["wall_s"] for p in curve] == sorted(p["wall_s"] for p in curve)
    assert row["compile_s"] < curve[0]["train_wall_s"] and curve[-1]["wall_s"] <= row["total_s"]
    assert row["evals"] == 3 and row["eval_s"] == pytest.approx(evaluated)
    assert curve[-1]["eval_returns"] == row["eval_returns"]  # the last evaluation is the final one
    # Chunks past warm-up only (the first holds the 500 warm-up steps): per agent and of both.
    assert row["train_env_steps_per_s_per_agent"] > 0
    assert row["train_env_steps_per_s"] == pytest.approx(2 * row["train_env_steps_per_s_per_agent"])


def test_training_rate_leaves_out_the_chunks_that_hold_warm_up():
    rate = bench_train.training_rate([9.0, 2.0, 2.0], steps_per_chunk=100, learning_starts=100, seeds=3)
    assert rate == {"train_env_steps_per_s_per_agent": 50.0, "train_env_steps_per_s": 150.0}  # chunk 0 left out
    assert bench_train.training_rate([9.0], 100, 150, 1)["train_env_steps_per_s_per_agent"] is None


@pytest.mark.slow
def test_bench_train_profiles_the_first_chunk_past_warm_up(tmp_path):
    out = tmp_path / "train.json"
    assert bench_train.main(["--impl", "jaxsac", "--env", "Pendulum-v1", "--backend", "none", "--num-envs", "4",
                             "--total-steps", "3000", "--chunk-steps", "1000", "--learning-starts", "1000",
                             "--batch-size", "32", "--buffer-size", "4000", "--updates-per-iteration", "2",
                             "--eval-episodes", "2", "--hidden", "16", "16", "--profile", str(tmp_path / "trace"),
                             "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["args"]["profile"] == str(tmp_path / "trace")  # the file records how it was run
    (row,) = result["rows"]
    assert row["env_steps"] == 3000 and len(row["chunk_times_s"]) == 3
    assert row["profiled_chunk"] == 1  # chunk 0 holds the 1,000 warm-up steps
    assert row["buffer_overhead"] == 0.0
    assert result["complete"] is True
    assert set(row["program_compile_s"]) == {"init", "chunk", "eval"}
    assert 0 < sum(row["program_compile_s"].values()) <= row["compile_s"] + 1e-6  # compiled one after another
    profile = row["profile"]
    assert profile["per_iteration"]["iterations"] == 250
    assert profile["per_iteration"]["device_gaps_over_10us"] >= 0
    assert any(t["events"] > 0 and t["top"] for t in profile["timelines"])


@pytest.mark.slow
def test_bench_train_saves_a_partial_row_after_every_chunk(tmp_path, monkeypatch):
    saved = []
    monkeypatch.setattr(bench_train, "write_json", lambda path, payload: saved.append(json.loads(json.dumps(
        payload, default=str))))
    assert bench_train.main(["--impl", "jaxsac", "--env", "Pendulum-v1", "--backend", "none", "--num-envs", "2",
                             "--total-steps", "300", "--chunk-steps", "100", "--learning-starts", "50",
                             "--batch-size", "16", "--buffer-size", "300", "--updates-per-iteration", "1",
                             "--eval-episodes", "2", "--out", str(tmp_path / "train.json")]) == 0
    partial = [s["rows"][-1] for s in saved if s["rows"][-1].get("partial")]
    assert [(r["chunks_done"], r["chunks"], len(r["chunk_times_s"])) for r in partial] == [(1, 3, 1), (2, 3, 2), (3, 3, 3)]
    assert all(not s["complete"] for s in saved[:-1]) and saved[-1]["complete"]
    (row,) = saved[-1]["rows"]  # the finished row replaced the partial one
    assert "partial" not in row and row["chunk_times_s"] == partial[-1]["chunk_times_s"]


def test_divergence_counts_agents_whose_critic_loss_passed_the_threshold_after_warm_up():
    curve = [  # three agents; the first chunk ends in warm-up, where the loss means nothing
        {"env_steps": [100, 100, 100], "q_loss": [5e4, 0.0, 0.0]},
        {"env_steps": [200, 200, 200], "q_loss": [3.0, 2e3, 1.0]},
        {"env_steps": [300, 300, 300], "q_loss": [4.0, 9.0, float("nan")]},
    ]
    d = bench_train.divergence(curve, learning_starts=150)
    assert d["peak_q_loss"][:2] == [4.0, 2e3] and d["peak_q_loss"][2] == float("inf")
    assert d["diverged_seeds"] == 2
    # One agent's scalar losses, and a run that never left warm-up.
    assert bench_train.divergence([{"env_steps": 300, "q_loss": 7.0}], 150) == {"peak_q_loss": [7.0], "diverged_seeds": 0}
    assert bench_train.divergence(curve[:1], 150) == {"peak_q_loss": [], "diverged_seeds": 0}


def test_bench_train_runs_the_brax_preset_with_brax_temperature_unless_told_otherwise():
    from jaxsac import presets
    from jaxsac.config import TrainConfig

    args = bench_train.parser().parse_args([])
    cfg = bench_train.jaxsac_config(argparse.Namespace(**{**vars(args), "num_envs": 128}), seeds=1)
    assert cfg == TrainConfig(**{**presets.resolve("brax-halfcheetah"), "episode_length": 1000, "log_every": 50_000,
                                 "eval_every": 100_000, "eval_episodes": 128})
    assert (cfg.target_entropy_for(6), cfg.alpha_lr, cfg.log_std_param) == (-3.0, 3e-4, "softplus")
    args = bench_train.parser().parse_args(["--target-entropy", "-6", "--alpha-lr", "6e-4", "--log-std-min", "-20",
                                             "--log-std-param", "clip", "--lr", "1e-3"])
    cfg = bench_train.jaxsac_config(argparse.Namespace(**{**vars(args), "num_envs": 128}), seeds=2)
    assert (cfg.target_entropy, cfg.alpha_lr, cfg.log_std_min, cfg.log_std_param) == (-6.0, 6e-4, -20.0, "clip")
    assert (cfg.policy_lr, cfg.q_lr, cfg.num_seeds) == (1e-3, 1e-3, 2)


def test_bad_benchmark_input_is_one_line(capsys):
    assert bench_train.main(["--impl", "jaxsac", "--env", "Pendulum-v1", "--backend", "none",
                             "--num-envs", "0"]) == 2
    assert capsys.readouterr().err.strip().count("\n") == 0
    assert bench_train.main(["--impl", "floor", "--env", "pendulum", "--backend", "none"]) == 2
    assert capsys.readouterr().err.strip() == "error: --impl brax and floor need a Brax env; Brax has no 'pendulum'"
    assert bench_train.main(["--impl", "floor", "--floor-steps", "0"]) == 2
    assert "--floor-steps" in capsys.readouterr().err
    assert profile_summary.main(["/nonexistent/trace"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: no *.xplane.pb") and "\n" not in err


@pytest.mark.parametrize("argv", [["--unroll", "0"], ["--updates", "0"]])
def test_bench_update_refuses_bad_sizes(argv, capsys):
    assert bench_update.main(["--torch", "none", *argv]) == 2
    assert "error:" in capsys.readouterr().err


def test_suite_stages_are_valid_benchmark_commands(capsys):
    from benchmarks import suite

    from benchmarks import bench_reset, bench_setup, hlo_loops, pg_pick
    parsers = {"bench_train": bench_train.parser(), "bench_update": bench_update.parser(),
               "bench_playground": bench_playground.parser(), "bench_reset": bench_reset.parser(),
               "pg_pick": pg_pick.parser(), "bench_setup": bench_setup.parser(),
               "hlo_loops": hlo_loops.parser()}
    runs = [run for runs in suite.stages().values() for run in runs]
    for run in runs:
        args = parsers[run.script].parse_args(suite.command(run, "h100")[2:])
        assert args.out == f"benchmarks/results/{run.name}_h100.json"
    assert len({run.name for run in runs}) == len(runs)  # no two runs write the same file
    assert suite.main(["all", "--dry-run", "--tag", "h100"]) == 0
    printed = capsys.readouterr().out
    assert printed.count("== ") == len(runs) and "XLA_FLAGS=" in printed and "autotune_level=0" in printed
    assert suite.main(["fast_a:2", "--dry-run", "--tag", "h100"]) == 0  # a stage's second run alone
    printed = capsys.readouterr().out
    assert printed.count("== ") == 1 and suite.describe(suite.stages()["fast_a"][1], "h100") in printed
    # A same-session row: the fast preset's seeds 0-2 one per process with one cache, then Brax's seed 0 timed.
    same = suite.stages()["pg_warp_same_walkerrun"]
    parsed = [parsers["bench_playground"].parse_args(suite.command(run, "h100")[2:]) for run in same]
    assert [(a.arm, a.env, a.seed if a.arm == ["jaxsac"] else a.brax_seeds) for a in parsed] == [
        (["jaxsac"], "WalkerRun", 0), (["jaxsac"], "WalkerRun", 1), (["jaxsac"], "WalkerRun", 2),
        (["brax"], "WalkerRun", [0])]
    assert len({run.env for run in same[:3]}) == 1 and parsed[3].eval_every == 100_000 and not parsed[3].concurrent


@pytest.mark.parametrize("argv", [["nope"], [], ["ab", "--timeout", "0"], ["ab", "--tag", "a/b"], ["fast_a:0"],
                                  ["fast_a:9"], ["fast_a:x"]])
def test_suite_refuses_bad_input_in_one_line(argv, capsys):
    from benchmarks import suite

    assert suite.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err


def test_suite_stops_a_run_past_its_timeout_and_says_so(capsys):
    from benchmarks import suite

    assert suite.main(["profile", "--timeout", "2", "--tag", "test-timeout"]) == 1
    assert "failed: profile_halfcheetah (timeout)" in capsys.readouterr().err


def _jaxsac_row(num_envs, seeds, **extra):
    return {"impl": "jaxsac", "num_envs": num_envs, "seeds": seeds, "total_s": 10.0 * seeds, "without_compile_s": 5.0,
            "env_steps_per_s": 1000.0 * num_envs, "curve": [], **extra}


def _floor_row(num_envs):
    rate = {"env_steps_per_s": 500.0 * num_envs}
    return {"impl": "floor", "num_envs": num_envs, "brax_raw": rate, "jaxsac_env": rate}


@pytest.mark.parametrize(
    "rows, scaling",
    [
        ([_floor_row(128), _jaxsac_row(128, 1), _floor_row(512), _jaxsac_row(512, 1)], True),
        ([_jaxsac_row(128, 1), _jaxsac_row(128, 8), _jaxsac_row(128, 32)], True),
        # One finished run and a partial one: no sweep to plot.
        ([_jaxsac_row(128, 1), _jaxsac_row(128, 32, partial=True)], False),
    ],
)
def test_plot_results_draws_a_scaling_plot_only_for_sweeps(tmp_path, rows, scaling):
    path = tmp_path / "sweep.json"
    path.write_text(json.dumps({"benchmark": "train", "rows": rows, "args": {"env": "halfcheetah"}}))
    assert plot_results.main([str(path)]) == 0
    assert (tmp_path / "sweep.png").exists()
    assert (tmp_path / "sweep_scaling.png").exists() == scaling


def test_plot_results_draws_one_sweep_from_several_files_and_refuses_what_does_not_combine(tmp_path, capsys):
    def write(name, rows, card="H200", benchmark="train"):
        path = tmp_path / name
        path.write_text(json.dumps({"benchmark": benchmark, "rows": rows, "environment": {"card": card}}))
        return str(path)

    # The second file's 64-agent row finishes the first file's partial one.
    first = write("a.json", [_jaxsac_row(128, 1), _jaxsac_row(128, 8), _jaxsac_row(128, 64, partial=True)])
    second = write("b.json", [_jaxsac_row(128, 64)])
    data, axis = plot_results.combined_sweep([first, second])
    assert axis == "seeds" and [r["seeds"] for r in data["rows"]] == [1, 8, 64]
    out = tmp_path / "sweep_scaling.png"
    assert plot_results.main(["--sweep", str(out), first, second]) == 0 and out.exists()
    for files, message in [
        ([first, first], "a.json and .*a.json both have a finished run at num_envs 128, seeds 1"),
        ([first, write("c.json", [_jaxsac_row(128, 32)], card="H100")], "c.json ran on H100, not H200"),
        ([first, write("d.json", [], benchmark="update")], "d.json is not a train result"),
        ([second], "do not differ in num_envs or seeds"),
        ([str(tmp_path / "missing.json")], "cannot read .*missing.json"),
    ]:
        assert plot_results.main(["--sweep", str(tmp_path / "x.png"), *files]) == 2
        err = capsys.readouterr().err.strip()
        assert re.fullmatch(f"plot_results: error: .*{message}.*", err) and "\n" not in err


def test_plot_results_labels_update_rows_by_optimizer_and_unroll(tmp_path):
    rows = [{"impl": "jaxsac", "algo": "v1", "batch": 256, "seeds": 1, "optimizer": opt, "unroll": unroll,
             "agent_updates_per_s": 1000.0} for opt, unroll in (("per-array", 1), ("flat", 1), ("per-array", 8))]
    assert [plot_results.variant(r) for r in rows] == ["", "\nopt flat", "\nunroll 8"]
    path = tmp_path / "update.json"
    path.write_text(json.dumps({"benchmark": "update", "rows": rows, "environment": {"xla_flags": "--x=1"}}))
    assert plot_results.main([str(path)]) == 0
    assert (tmp_path / "update.png").exists()


def _point(steps, train_wall_s, **returns):
    return {"env_steps": steps, "wall_s": train_wall_s + 1.0, "eval_s": 0.5, "train_wall_s": train_wall_s, **returns}


def _brax_row(seed, returns, partial=False, sps=1000.0):
    curve = [_point(100 * (i + 1), 10.0 * (i + 1), eval_return=r) for i, r in enumerate(returns)]
    return {"impl": "brax", "seed": seed, "num_evals": len(returns), "eval_curve": curve, "partial": partial,
            "train_env_steps_per_s_per_agent": sps}


def _ttr_file(tmp_path, name, rows, card="H100", env="halfcheetah", date="2026-12-18T10:00:00+00:00"):
    path = tmp_path / name
    path.write_text(json.dumps({"benchmark": "train", "args": {"env": env}, "rows": rows,
                                "environment": {"card": card, "date": date, "command": "bench_train.py"}}))
    return str(path)


def test_ttr_takes_r_from_brax_finals_and_the_first_evaluation_at_or_above_it(tmp_path):
    # Brax finals 100, 200, 300: R = 200.
    jax_curve = [_point(100, 5.0, eval_returns=[150.0, 100.0, 50.0]),  # mean 100
                 _point(200, 9.0, eval_returns=[250.0, 199.0, 150.0]),  # mean 199.67: below R, no interpolation
                 _point(300, 12.0, eval_returns=[260.0, 240.0, 160.0])]  # mean 220: the first at or above R
    jax_row = {"impl": "jaxsac", "seeds": 3, "eval_curve": jax_curve, "train_env_steps_per_s_per_agent": 500.0}
    a = _ttr_file(tmp_path, "a.json", [jax_row, _brax_row(0, [50.0, 150.0, 100.0], sps=1000.0)])
    b = _ttr_file(tmp_path, "b.json", [_brax_row(2, [250.0, 300.0]), _brax_row(1, [50.0, 199.9, 200.0]),
                                       _brax_row(3, [900.0], partial=True)], date="2026-12-18T10:20:00+00:00")
    out = tmp_path / "ttr.json"
    assert ttr.main([a, b, "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["R"] == 200.0 and sorted(result["r_seeds"]) == [0, 1, 2]  # the partial seed 3 is not in R
    assert (result["card"], result["date"]) == ("H100", "2026-12-18")
    by_seed = {b["seed"]: b["tt_return"] for b in result["brax"]}
    assert by_seed[0] is None  # 150 at most: never
    assert (by_seed[1]["env_steps"], by_seed[1]["train_wall_s"]) == (300, 30.0)  # 200.0 == R counts, 199.9 does not
    assert (by_seed[2]["env_steps"], by_seed[2]["train_wall_s"]) == (100, 10.0)
    assert by_seed[3]["train_wall_s"] == 10.0  # listed, but neither in R nor in Brax's mean
    assert result["tt_return_brax_halfcheetah_s"] == 20.0 and result["brax_seeds_reaching_r"] == "2 of 3"
    (ours,) = result["jaxsac"]
    assert (ours["tt_return"]["env_steps"], ours["tt_return"]["train_wall_s"]) == (300, 12.0)
    per_seed = [t and t["env_steps"] for t in ours["tt_return_per_seed"]]
    assert per_seed == [200, 300, None]
    assert result["tt_return_halfcheetah_s"] == 12.0
    assert result["tt_return_speedup_vs_brax"] == pytest.approx(20.0 / 12.0)
    # jaxsac's rate per agent over Brax's, from the one file (call) that holds both.
    assert [r["file"] for r in result["sps"]] == [a] and result["train_halfcheetah_sps_ratio_vs_brax"] == 0.5


def test_ttr_gives_none_where_jaxsac_never_reaches_r(tmp_path):
    jax_row = {"impl": "jaxsac", "seeds": 3, "eval_curve": [_point(100, 5.0, eval_returns=[10.0, 20.0, 30.0])]}
    path = _ttr_file(tmp_path, "a.json", [jax_row, _brax_row(0, [100.0])])
    result = ttr.summarize([path])
    assert result["R"] == 100.0 and result["jaxsac"][0]["tt_return"] is None
    assert result["jaxsac"][0]["tt_return_per_seed"] == [None, None, None]
    assert result["tt_return_halfcheetah_s"] is None and result["tt_return_speedup_vs_brax"] is None
    assert result["tt_return_brax_halfcheetah_s"] == 10.0
    assert result["train_halfcheetah_sps_ratio_vs_brax"] is None  # this jaxsac row has no rate


def test_ttr_picks_the_fastest_candidate_of_three_seeds_or_more_and_names_its_config(tmp_path):
    brax = _ttr_file(tmp_path, "brax.json", [_brax_row(0, [100.0])])
    slow = {"impl": "jaxsac", "seeds": 3, "num_envs": 128,
            "eval_curve": [_point(100, 30.0, eval_returns=[120.0, 110.0, 100.0])]}
    fast = {"impl": "jaxsac", "seeds": 3, "num_envs": 1024,
            "eval_curve": [_point(100, 8.0, eval_returns=[120.0, 50.0, 90.0]),
                           _point(200, 12.0, eval_returns=[130.0, 140.0, 150.0])]}
    one_seed = {"impl": "jaxsac", "seeds": 1, "num_envs": 4096, "eval_curve": [_point(100, 1.0, eval_returns=[500.0])]}
    files = [brax]
    for name, row, batch in (("slow.json", slow, 512), ("fast.json", fast, 2048), ("one.json", one_seed, 4096)):
        files.append(_ttr_file(tmp_path, name, [row]))
        data = json.loads(open(files[-1]).read())
        data["args"].update(batch_size=batch, updates_per_iteration=8, lr=1e-3, q_layer_norm=True)
        open(files[-1], "w").write(json.dumps(data))
    result = ttr.summarize(files)
    assert result["tt_return_halfcheetah_s"] == 12.0  # one seed's 1.0 s does not count
    assert result["tt_return_best"]["file"] == files[2]
    assert result["tt_return_best"]["config"]["num_envs"] == 1024 and result["tt_return_best"]["config"]["batch_size"] == 2048
    by_file = {j["file"]: j for j in result["jaxsac"]}
    assert by_file[files[2]]["tt_return_seed_mean_s"] == pytest.approx((8.0 + 12.0 + 12.0) / 3)
    assert by_file[files[1]]["tt_return_seed_mean_s"] == 30.0


def test_ttr_refuses_files_that_do_not_combine_in_one_line(tmp_path, capsys):
    brax = _ttr_file(tmp_path, "a.json", [_brax_row(0, [100.0])])
    old = _ttr_file(tmp_path, "old.json", [{"impl": "brax", "seed": 1, "curve": []}])
    for files, message in [
        ([brax, _ttr_file(tmp_path, "h200.json", [_brax_row(1, [1.0])], card="H200")], "ran on card H200, not H100"),
        ([brax, _ttr_file(tmp_path, "hopper.json", [_brax_row(1, [1.0])], env="hopper")], "ran on env hopper"),
        ([brax, brax], "Brax seed 0 was run twice"),
        ([_ttr_file(tmp_path, "p.json", [_brax_row(0, [1.0], partial=True)])], "no finished Brax run"),
        ([old], "without an eval_curve"),
        ([str(tmp_path / "missing.json")], "cannot read"),
    ]:
        assert ttr.main(files) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("ttr: error:") and message in err and "\n" not in err


def test_suite_ttr_stages_run_every_brax_seed_of_r_once():
    from benchmarks import suite

    for second, evals in (("ttr_b", [(0, 1), (1, 11), (2, 1)]), ("ttr_b_once", [(0, 1), (1, 1), (2, 1)])):
        seeds = []
        for stage in ("ttr_a", second):
            (run,) = suite.stages()[stage]
            args = bench_train.parser().parse_args(suite.command(run, "h100")[2:])
            assert (args.eval_every, args.eval_episodes, args.total_steps) == (100_000, 128, 1_000_000)
            seeds += list(zip(args.brax_seeds, bench_train.brax_num_evals(args)))
        assert sorted(seeds) == evals


def _profile(iterations, device, host):
    """A profile summary as `summarize` writes it: `device` and `host` map event names to
    (count, total ms) over the whole trace, one timeline each."""
    def timeline(events, is_device):
        top = [{"name": n, "count": c, "total_ms": ms, "mean_us": 1e3 * ms / c} for n, (c, ms) in events.items()]
        return {"plane": "/device:GPU:0" if is_device else "/host:CPU", "line": "Stream #1" if is_device else "python3",
                "device": is_device, "events": sum(c for c, _ in events.values()), "busy_ms": 1.0, "span_ms": 2.0,
                "top": sorted(top, key=lambda e: -e["total_ms"])}
    events = sum(c for c, _ in device.values())
    return {"xplane": "x.xplane.pb", "timelines": [timeline(device, True), timeline(host, False)],
            "device_events": events, "per_iteration": {"iterations": iterations, "device_events": events / iterations,
                                                       "device_busy_ms": 3.0, "device_span_ms": 4.0,
                                                       "device_gaps_over_10us": 0.0}}


def test_profile_comparison_counts_kernels_launches_and_copies_per_iteration_on_each_side():
    # jaxsac: 10 iterations; Brax: 4. Per iteration jaxsac runs 3 + 2 fusion kernels and a
    # predicate copy, Brax 3 + 1 and no copy.
    a = _profile(10, {"loop_add_fusion_11": (30, 3.0), "loop_add_fusion_2": (20, 1.0), "MemcpyD2H": (10, 0.1)},
                 {"command_buffer::execute": (50, 5.0), "while.63": (50, 4.0), "while.122": (150, 2.0),
                  "cond.320": (10, 8.0), "cuMemcpyDtoHAsync": (10, 0.2), "conditional_x": (99, 0.1)})
    b = _profile(4, {"loop_add_fusion_7": (12, 1.2), "gemm_fusion_dot_3": (4, 0.8)},
                 {"command_buffer::execute": (8, 1.0), "while.9": (20, 3.0)})
    c = profile_summary.compare(a, b, labels=("jaxsac", "brax"), top=10)
    per = c["per_iteration"]
    assert c["labels"] == ["jaxsac", "brax"] and c["iterations"] == {"jaxsac": 10, "brax": 4}
    assert per["device_events"] == {"jaxsac": 6.0, "brax": 4.0, "difference": 2.0}
    assert per["device_kernels"] == {"jaxsac": 5.0, "brax": 4.0, "difference": 1.0}
    assert per["device_d2h"] == {"jaxsac": 1.0, "brax": 0.0, "difference": 1.0}
    assert per["device_busy_ms"]["difference"] == 0.0
    assert per["device_kernel_ms"]["jaxsac"] == pytest.approx(0.4) and per["device_kernel_ms"]["brax"] == pytest.approx(0.5)
    host = per["host"]
    assert host["command_buffer::execute"] == {"jaxsac": 5.0, "brax": 2.0, "difference": 3.0}
    assert host["while.*"] == {"jaxsac": 20.0, "brax": 5.0, "difference": 15.0}
    assert host["cond.*"] == {"jaxsac": 1.0, "brax": 0.0, "difference": 1.0}  # conditional_x is no cond thunk
    assert host["memcpy_d2h"]["jaxsac"] == 1.0 and host["memcpy"]["brax"] == 0.0
    assert c["host_while"] == {"jaxsac": {"while.122": 15.0, "while.63": 5.0}, "brax": {"while.9": 5.0}}
    kernels = {k["name"]: k for k in c["kernels"]}
    assert kernels["loop_add_fusion_11"]["jaxsac"] == 3.0 and kernels["loop_add_fusion_11"]["brax"] == 0.0
    assert kernels["gemm_fusion_dot_3"]["difference"] == -1.0
    # Families merge XLA's numbered fusions: 5 add fusions per iteration against 3.
    families = {f["name"]: f for f in c["kernel_families"]}
    assert (families["loop_add_fusion"]["jaxsac"], families["loop_add_fusion"]["brax"]) == (5.0, 3.0)
    assert families["loop_add_fusion"]["difference"] == 2.0 and families["gemm_fusion_dot"]["brax"] == 1.0
    assert profile_summary.family("input_reduce_fusion") == "input_reduce_fusion"
    assert c["truncated"] == {"jaxsac": [], "brax": []}
    # A top list that left events out is named.
    a["timelines"][0]["events"] += 7
    assert profile_summary.compare(a, b)["truncated"]["jaxsac"] == ["/device:GPU:0 | Stream #1"]


def test_profile_summary_compares_two_files_or_one_results_file_with_two_profiled_rows(tmp_path, capsys):
    a = _profile(10, {"k_1": (10, 1.0)}, {"while.1": (20, 1.0)})
    b = _profile(5, {"k_2": (10, 1.0)}, {"while.2": (5, 1.0)})
    (tmp_path / "a.json").write_text(json.dumps(a))
    (tmp_path / "b.json").write_text(json.dumps(b))
    results = tmp_path / "train.json"
    results.write_text(json.dumps({"rows": [{"impl": "jaxsac", "profile": a}, {"impl": "floor"},
                                            {"impl": "brax", "profile": b}]}))
    out = tmp_path / "cmp.json"
    for files in ([str(tmp_path / "a.json"), str(tmp_path / "b.json")], [str(results)]):
        assert profile_summary.main(["--compare", *files, "--out", str(out)]) == 0
        c = json.loads(out.read_text())
        assert c["per_iteration"]["host"]["while.*"]["difference"] == 1.0  # 2 per iteration against 1
        assert c["per_iteration"]["device_kernels"]["difference"] == -1.0
    assert c["labels"] == ["jaxsac", "brax"] and "host while.*" in capsys.readouterr().out
    lone = tmp_path / "lone.json"
    lone.write_text(json.dumps({"rows": [{"impl": "jaxsac", "profile": a}]}))
    for argv in (["--compare", str(lone)], ["--compare", str(tmp_path / "missing.json"), str(lone)],
                 [str(tmp_path), "--compare", str(lone)], []):
        assert profile_summary.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error:") and "\n" not in err


def test_bench_train_refuses_a_brax_profile_without_an_epoch_past_the_compiled_one(capsys):
    assert bench_train.main(["--impl", "brax", "--profile", "/tmp/unused-trace", "--brax-evals", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--brax-evals must be >= 3" in err and "\n" not in err


def test_brax_epoch_iterations_follow_brax_sac_and_the_suite_pair_traces_past_warm_up():
    from benchmarks import suite

    # Brax's halfcheetah notebook run: 1M steps, 8,192 prefill, 11 evaluations.
    assert bench_train.brax_epoch_iterations(1_000_000, 128, 8192, 11) == 775
    assert bench_train.brax_epoch_iterations(1024, 16, 256, 3) == 24
    (run,) = suite.stages()["profile_pair"]
    args = bench_train.parser().parse_args(suite.command(run, "h100")[2:])
    assert set(args.impl) == {"jaxsac", "brax"} and args.profile and bench_train.brax_num_evals(args) == [3]
    (num_envs,) = args.num_envs
    iterations = bench_train.brax_epoch_iterations(args.total_steps, num_envs, args.learning_starts, 3)
    # Brax's two epochs end exactly at total steps; jaxsac's traced chunk starts past warm-up.
    assert iterations == 68 and 8192 + 2 * iterations * num_envs == args.total_steps
    chunks = args.total_steps // args.chunk_steps
    traced = -(-args.learning_starts // args.chunk_steps)
    assert traced < chunks and traced * args.chunk_steps >= args.learning_starts


@pytest.mark.slow
def test_bench_train_profiles_brax_second_epoch_beside_jaxsac_and_compares_them(tmp_path):
    out, trace = tmp_path / "pair.json", tmp_path / "trace"
    # Brax's `fast` env (both arms have it): 1,024 steps of 16 envs, 256 of prefill, 3 evaluations:
    # two Brax epochs of 24 iterations; jaxsac's chunks of 16 iterations, the second traced.
    assert bench_train.main(["--impl", "jaxsac", "brax", "--env", "fast", "--total-steps", "1024", "--num-envs", "16",
                             "--batch-size", "32", "--updates-per-iteration", "1", "--learning-starts", "256",
                             "--buffer-size", "2048", "--eval-episodes", "2", "--eval-every", "100000",
                             "--brax-evals", "3", "--chunk-steps", "256", "--hidden", "8", "8",
                             "--profile", str(trace), "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    jax_row, brax_row = result["rows"]
    assert jax_row["profile"]["xplane"].startswith(str(trace / "jaxsac"))
    assert brax_row["profile"]["xplane"].startswith(str(trace / "brax"))
    assert jax_row["profiled_chunk"] == 1 and brax_row["profiled_epoch"] == 1
    profile = brax_row["profile"]
    assert profile["per_iteration"]["iterations"] == 24
    assert set(profile["per_iteration"]) >= {"device_events", "device_busy_ms", "device_span_ms"}
    host = [t for t in profile["timelines"] if not t["device"]]
    assert host and all(t["top"] for t in host)
    names = {e["name"] for t in host for e in t["top"]}
    # The second epoch's program and no evaluation: the trace stops as Brax calls its evaluator.
    assert any("training_epoch_with_timing" in n for n in names)
    assert not any(n.startswith("$acting.py") for n in names)
    comparison = result["profile_comparison"]
    assert comparison["iterations"] == {"jaxsac": 16, "brax": 24}
    while_loops = comparison["per_iteration"]["host"]["while.*"]
    assert while_loops["jaxsac"] > 0 and while_loops["brax"] > 0  # XLA's CPU thunks name them too


_NESTED = """
import jax, jax.numpy as jnp
def f(x, key):
    def outer(c, _):
        inner = lambda d, _: (jnp.sin(d) * 2 + 1, None)
        c, _ = jax.lax.scan(inner, c, None, length=7)
        return c + jnp.cos(c) + jax.random.normal(key, c.shape), None
    x, _ = jax.lax.scan(outer, x, None, length=5)
    return jax.lax.cond(x.sum() > 0, lambda y: y * 3, lambda y: jnp.exp(jnp.tanh(y) + 1) * y, x)
jax.jit(f).lower(jnp.ones(1000), jax.random.key(0)).compile()
"""


def test_hlo_loops_counts_nested_loop_iterations_and_leaves_out_threefry(tmp_path, capsys):
    import os
    import subprocess
    import sys
    from benchmarks import hlo_loops
    env = {**os.environ, "XLA_FLAGS": f"--xla_dump_to={tmp_path} --xla_dump_hlo_as_text", "JAX_PLATFORMS": "cpu"}
    subprocess.run([sys.executable, "-c", _NESTED], env=env, check=True)
    row = hlo_loops.summary(hlo_loops.pick(str(tmp_path), "jit_f"), per=5)
    # 5 outer iterations, each with 7 inner ones: 40 per run, 8 per outer iteration.
    assert row["loop_iterations"] == 8 and row["loops_without_known_trip_count"] == 0
    assert [(loop["depth"], loop["trip_count"]) for loop in row["loops"]] == [(0, 5), (1, 7)]
    assert row["loops"][0]["body_iterations"] == 7
    # The CPU's rolled threefry rounds (5 per random draw) are not counted as the program's loops,
    # unless asked (per outer iteration here: 1, the draw of a loop-invariant key is hoisted).
    assert row["rng_loop_iterations_left_out"] * 5 >= 5
    kept = hlo_loops.summary(hlo_loops.pick(str(tmp_path), "jit_f"), per=5, keep_rng=True)
    assert kept["loop_iterations"] == 8 + row["rng_loop_iterations_left_out"]
    # Instructions were read (the conditional counts its larger branch once).
    assert row["instructions"] > 0
    assert hlo_loops.main([str(tmp_path), "--module", "nothing-like-this"]) == 2
    assert capsys.readouterr().err.startswith("error: ")


@pytest.mark.slow
def test_bench_reset_times_the_shared_and_the_per_agent_reset_decision(tmp_path, capsys):
    from benchmarks import bench_reset
    out = tmp_path / "reset.json"
    assert bench_reset.main(["--env", "Pendulum-v1", "--agents", "2", "--num-envs", "2", "--iterations", "3",
                             "--repeats", "1", "--out", str(out)]) == 0
    shared, per_agent = json.loads(out.read_text())["rows"]
    # Shared: the reset stays a conditional; per agent it is a select (no conditional left).
    assert (shared["conditionals"], per_agent["conditionals"]) == (1, 0)
    assert per_agent["vs_shared"] > 0 and len(shared["chunk_times_s"]) == 2
    from jaxsac.run import population
    assert population.make_loop.__module__ == "jaxsac.loop"  # the library's own loop is back
    assert bench_reset.main(["--agents", "1"]) == 2 and capsys.readouterr().err.startswith("error: --agents")


def _pg_file(path, rows, concurrent=False, card="GPU"):
    path.write_text(json.dumps({"benchmark": "playground", "environment": {"card": card, "date": "2026-12-22T10:00:00"},
                                "args": {"concurrent": concurrent, "set": ["num_envs=1024", "batch_size=2048"]},
                                "rows": rows}))
    return str(path)


def _pg_brax_row(env, final, curve=None, seed=0):
    curve = curve or [(0, 0.0, 5.0), (1_000_000, final, 50.0)]
    return {"arm": "brax", "label": "brax", "env": env, "impl": "warp", "seed": seed, "seeds": 1, "env_steps": curve[-1][0],
            "eval_return_mean": final, "startup_s": 4.0, "setup_s": 1.0, "compile_s": 9.0, "train_wall_s": curve[-1][2],
            "eval_curve": [{"env_steps": s, "eval_return": r, "train_wall_s": w, "wall_s": w + 1.0} for s, r, w in curve]}


def _pg_jaxsac_row(env, label, curve, seeds=2, members=None):
    return {"arm": "jaxsac", "label": label, "env": env, "impl": "warp", "seeds": seeds, "members": members,
            "agents": seeds * len(members or [{}]), "env_steps": curve[-1][0], "startup_s": 3.0, "setup_s": 2.0,
            "compile_s": 10.0, "train_wall_s": curve[-1][2], "eval_return_mean": float(np.mean(curve[-1][1])),
            "eval_curve": [{"env_steps": s, "eval_returns": r, "eval_return_mean": float(np.mean(r)), "train_wall_s": w,
                            "wall_s": w + 1.0} for s, r, w in curve]}


def test_time_to_return_table_takes_r_from_brax_and_counts_from_the_process_start(tmp_path):
    timed = _pg_brax_row("CheetahRun", 600.0, [(0, 1.0, 9.0), (500_000, 590.0, 30.0), (1_000_000, 600.0, 45.0)])
    r_only = [_pg_brax_row("CheetahRun", f, seed=s) for s, f in ((1, 660.0), (2, 690.0))]
    fast = _pg_jaxsac_row("CheetahRun", "fast", [(262_144, [100.0, 300.0], 15.0), (524_288, [640.0, 660.0], 17.5),
                                              (786_432, [700.0, 720.0], 20.0)])
    files = [_pg_file(tmp_path / "a.json", [timed, fast]), _pg_file(tmp_path / "b.json", r_only, concurrent=True)]
    table = bench_playground.ttr_table(files)
    entry = table["envs"]["CheetahRun/warp"]
    assert entry["R"] == pytest.approx(650.0) and entry["brax_timed_seeds"] == 1
    rows = {o["label"]: o for o in entry["rows"] if o["timed"]}
    # Brax's timed seed never reached 650: its whole run from the process start bounds its time from below.
    assert rows["brax"]["ttr_s"] is None and rows["brax"]["ttr_lower_bound_s"] == pytest.approx(49.0)
    assert entry["brax_ttr_s"] is None and "speedup_vs_brax" not in rows["fast"]
    assert rows["fast"]["speedup_vs_brax_lower_bound"] == pytest.approx(49.0 / (3.0 + 17.5))
    # The mean over the seeds first reaches R (650 >= 650) at 524k steps; seed 1 alone there too, seed 0 at 786k.
    assert rows["fast"]["ttr_s"] == pytest.approx(3.0 + 17.5) and rows["fast"]["ttr_env_steps"] == 524_288
    assert rows["fast"]["seed_ttr_s"] == [pytest.approx(23.0), pytest.approx(20.5)]
    assert [o["timed"] for o in entry["rows"] if o["arm"] == "brax"].count(False) == 2  # side by side: R only
    markdown = bench_playground.ttr_markdown(table)
    assert "CheetahRun/warp" in markdown and "> 49.0" in markdown and "> 2.39" in markdown
    # No Brax seed reached R: no mean speed-up and no median, only their lower bounds.
    assert entry["labels"]["fast"] == {"rows": 1, "mean_ttr_s": pytest.approx(20.5), "speedup_vs_brax": None,
                                       "speedup_vs_brax_lower_bound": pytest.approx(49.0 / 20.5)}
    assert table["median_speedup_vs_brax"] == {}
    assert table["median_speedup_vs_brax_lower_bound"] == {
        "fast": {"lower_bound": pytest.approx(49.0 / 20.5), "envs": ["CheetahRun/warp"],
                 "bounded_envs": ["CheetahRun/warp"]}}
    assert "with lower bounds for CheetahRun/warp: > 2.39" in markdown
    timed["eval_curve"][-1]["eval_return"] = 700.0
    table = bench_playground.ttr_table([_pg_file(tmp_path / "c.json", [timed, fast]), files[1]])
    entry = table["envs"]["CheetahRun/warp"]
    assert entry["R"] == pytest.approx((600.0 + 660.0 + 690.0) / 3)  # R: the final returns as the rows give them
    fast_row = next(o for o in entry["rows"] if o["label"] == "fast")
    assert fast_row["speedup_vs_brax"] == pytest.approx((4.0 + 45.0) / (3.0 + 17.5))
    assert "speedup_vs_brax_lower_bound" not in fast_row
    # Separate processes of one seed each (seeds 0 and 1, one slower): their mean time to R against Brax's.
    slow = _pg_jaxsac_row("CheetahRun", "fast", [(131_072, [90.0], 20.0), (262_144, [600.0], 25.0),
                                                 (524_288, [700.0], 28.5)], seeds=1)
    fast_one = _pg_jaxsac_row("CheetahRun", "fast", [(131_072, [90.0], 12.0), (262_144, [700.0], 16.0),
                                                     (393_216, [720.0], 18.0)], seeds=1)
    one_seed = [_pg_file(tmp_path / f"s{k}.json", [row]) for k, row in enumerate((fast_one, slow))]
    for k, path in enumerate(one_seed):
        payload = json.loads(open(path).read())
        payload["args"]["seed"] = k
        open(path, "w").write(json.dumps(payload))
    table = bench_playground.ttr_table([_pg_file(tmp_path / "c.json", [timed]), files[1], *one_seed])
    entry = table["envs"]["CheetahRun/warp"]
    assert sorted(o["seed"] for o in entry["rows"] if o["arm"] == "jaxsac") == [0, 1]
    mean = ((3.0 + 16.0) + (3.0 + 28.5)) / 2
    assert entry["labels"]["fast"] == {"rows": 2, "mean_ttr_s": pytest.approx(mean),
                                       "speedup_vs_brax": pytest.approx(49.0 / mean)}
    assert table["median_speedup_vs_brax"]["fast"] == {"median": pytest.approx(49.0 / mean), "envs": ["CheetahRun/warp"]}
    assert f"Median speed-up of fast over 1 envs: {49.0 / mean:.2f}" in bench_playground.ttr_markdown(table)
    # A run that never reached R leaves its label without a mean.
    never = _pg_jaxsac_row("CheetahRun", "fast", [(131_072, [90.0], 12.0), (262_144, [100.0], 16.0),
                                                  (524_288, [200.0], 20.0)], seeds=1)
    table = bench_playground.ttr_table([_pg_file(tmp_path / "c.json", [timed]), files[1], one_seed[0],
                                        _pg_file(tmp_path / "n.json", [never])])
    assert table["envs"]["CheetahRun/warp"]["labels"]["fast"]["mean_ttr_s"] is None
    assert table["median_speedup_vs_brax"] == {}
    # Times compare on one card; R, a return, may come from another card's runs.
    with pytest.raises(ConfigError, match="files with timed runs come from different cards"):
        bench_playground.ttr_table([files[0], _pg_file(tmp_path / "d.json", [fast], card="other")])
    table = bench_playground.ttr_table([files[0], _pg_file(tmp_path / "d.json", r_only, concurrent=True, card="other")])
    assert table["card"] == "GPU" and table["r_cards"] == ["other"]
    assert table["envs"]["CheetahRun/warp"]["R"] == pytest.approx(650.0)
    assert bench_playground.ttr_markdown(table).startswith("Card: GPU (R also from: other)")
    for bad, why in (("x.json", "No such file"), ("y.json", "is not a bench_playground result")):
        if bad == "y.json":
            (tmp_path / bad).write_text("[1, 2]")
        with pytest.raises(ConfigError, match=why):
            bench_playground.ttr_table([str(tmp_path / bad)])


def test_time_to_return_table_times_a_stopped_brax_run_but_takes_no_r_from_it(tmp_path):
    r_only = [_pg_brax_row("WalkerRun", f, seed=s) for s, f in ((1, 570.0), (2, 550.0))]  # R = 560
    # Brax's timed seed 0 stopped (a time limit) at 600k steps, below R: a lower bound of 4 + 80 s.
    stopped = _pg_brax_row("WalkerRun", 0.0, [(0, 27.0, 19.0), (300_000, 60.0, 62.0), (600_000, 428.0, 80.0)])
    stopped.update(partial=True, eval_return_mean=None, env_steps=None, train_wall_s=None, warp_messages="quiet")
    fast = _pg_jaxsac_row("WalkerRun", "fast", [(262_144, [100.0], 15.0), (524_288, [600.0], 36.0),
                                                (786_432, [620.0], 40.0)], seeds=1)
    other = _pg_brax_row("CheetahRun", 600.0, [(0, 1.0, 9.0), (500_000, 650.0, 30.0), (1_000_000, 600.0, 45.0)])
    other_fast = _pg_jaxsac_row("CheetahRun", "fast", [(262_144, [100.0], 10.0), (524_288, [700.0], 12.0),
                                                       (786_432, [720.0], 14.0)], seeds=1)
    files = [_pg_file(tmp_path / "r.json", r_only, concurrent=True), _pg_file(tmp_path / "t.json", [stopped, fast]),
             _pg_file(tmp_path / "c.json", [other, other_fast])]
    table = bench_playground.ttr_table(files)
    entry = table["envs"]["WalkerRun/warp"]
    assert entry["R"] == pytest.approx(560.0) and entry["brax_final_returns"] == [570.0, 550.0]
    brax = next(o for o in entry["rows"] if o["arm"] == "brax" and o["timed"])
    assert brax["partial"] and brax["final_return"] is None and brax["env_steps"] == 600_000
    assert brax["ttr_s"] is None and brax["ttr_lower_bound_s"] == pytest.approx(84.0)
    assert entry["labels"]["fast"]["speedup_vs_brax_lower_bound"] == pytest.approx(84.0 / 39.0)
    # CheetahRun: R = 600 (its one Brax row), Brax there at 4 + 30 s, jaxsac at 3 + 12 s.
    cheetah = table["envs"]["CheetahRun/warp"]["labels"]["fast"]["speedup_vs_brax"]
    assert cheetah == pytest.approx(34.0 / 15.0)
    # The exact median leaves WalkerRun out; the lower bound takes its bound in its place.
    assert table["median_speedup_vs_brax"]["fast"] == {"median": pytest.approx(cheetah), "envs": ["CheetahRun/warp"]}
    bound = table["median_speedup_vs_brax_lower_bound"]["fast"]
    assert bound["lower_bound"] == pytest.approx(np.median([cheetah, 84.0 / 39.0]))
    assert bound["bounded_envs"] == ["WalkerRun/warp"]
    markdown = bench_playground.ttr_markdown(table)
    assert "| WalkerRun/warp | 560.0 (2) | brax | 0 (stopped) | > 84.0 |" in markdown
    # A Brax row from before --brax-warp-messages printed Warp's messages, and says so.
    assert "| CheetahRun/warp | 600.0 (1) | brax, Warp printing | 0 |" in markdown
    assert table["envs"]["WalkerRun/warp"]["brax_warp_messages"] == "quiet"
    assert table["envs"]["CheetahRun/warp"]["brax_warp_messages"] == "printed"
    assert "| WalkerRun/warp | fast | 1 | 39.0 | > 84.0 | > 2.15 |" in markdown
    # Timed Brax runs that printed Warp's messages do not mix with runs that did not.
    printed = _pg_brax_row("WalkerRun", 560.0, [(0, 27.0, 19.0), (500_000, 565.0, 95.0), (1_000_000, 560.0, 150.0)])
    with pytest.raises(ConfigError, match="WalkerRun/warp: Brax's timed runs differ in Warp's messages"):
        bench_playground.ttr_table([*files, _pg_file(tmp_path / "p.json", [printed])])
    # Where the stopped run got to R, its time counts as a whole run's.
    stopped["eval_curve"][-1]["eval_return"] = 565.0
    table = bench_playground.ttr_table([files[0], _pg_file(tmp_path / "t.json", [stopped, fast])])
    assert table["envs"]["WalkerRun/warp"]["brax_ttr_s"] == pytest.approx(84.0)
    assert table["median_speedup_vs_brax"]["fast"]["median"] == pytest.approx(84.0 / 39.0)
    assert table["median_speedup_vs_brax_lower_bound"] == {}


@pytest.mark.slow
@pytest.mark.skipif(not playground.warp_installed(), reason="warp-lang is not installed")
def test_brax_env_on_warp_stops_warps_messages_as_jaxsacs_env_does_unless_asked_to_print():
    from mujoco.mjx.third_party.mujoco_warp import OverflowType

    args = bench_playground.parser().parse_args(["--env", "ReacherHard", "--physics", "warp", "--allow-warp-on-cpu"])
    env, messages = bench_playground.brax_env(args, "warp")
    assert messages == "quiet" and env.unwrapped._mjx_model.opt._impl.warn_overflow == 0
    args.brax_warp_messages = "printed"
    env, messages = bench_playground.brax_env(args, "warp")
    warn = env.unwrapped._mjx_model.opt._impl.warn_overflow
    assert messages == "printed" and warn & OverflowType.NEFC and warn & OverflowType.ITERATIONS  # Playground's own
    assert bench_playground.brax_env(args, "jax")[1] is None  # MJX-JAX prints nothing


def test_pick_fast_takes_the_member_first_at_r_and_fourth_env_passes_over_a_random_level(tmp_path):
    from benchmarks import pg_pick

    members = [{"q_lr": 0.001}, {"q_lr": 0.002}]
    # Agents member-major: member 0's two seeds, then member 1's.
    tune = _pg_jaxsac_row("CheetahRun", "fast", [(262_144, [100, 120, 640, 700], 12.0), (524_288, [640, 700, 650, 700], 14.0)],
                       members=members)
    brax = [_pg_brax_row("CheetahRun", 650.0), _pg_brax_row("HopperHop", 3.0), _pg_brax_row("ReacherHard", 400.0)]
    choice = pg_pick.pick_fast([_pg_file(tmp_path / "t.json", [tune])], [_pg_file(tmp_path / "b.json", brax)])
    assert choice["R"] == 650.0 and choice["fields"] == {"num_envs": 1024, "batch_size": 2048, "q_lr": 0.002}
    assert [(e["member"], e["ttr_train_wall_s"]) for e in choice["ranking"]] == [(members[1], 12.0), (members[0], 14.0)]
    floors = [{"arm": "floor", "env": e, "random_return": {"mean": m}} for e, m in (("HopperHop", 0.5), ("ReacherHard", 20.0))]
    env, passed = pg_pick.fourth_env([_pg_file(tmp_path / "f.json", floors)], [_pg_file(tmp_path / "b2.json", brax)])
    assert env == "ReacherHard" and passed and passed[0].startswith("HopperHop")


def test_bench_setup_times_each_phase_and_each_programs_stages(tmp_path, capsys):
    from benchmarks import bench_setup

    out = tmp_path / "setup.json"
    toy = ["--env", "PendulumSwingup", "--impl", "jax", "--set", "hidden_sizes=[8]", "num_envs=2", "batch_size=8",
           "buffer_size=64", "learning_starts=8", "eval_episodes=2", "episode_length=20"]
    assert bench_setup.main([*toy, "--stages", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert list(result["phases_s"]) == ["import_jax", "import_playground", "backend_wait", "env", "program",
                                        "abstract_state", "memory_check", "compile"]
    stages = result["program_stages_s"]
    assert set(stages) == {"chunk", "eval", "init"}
    # Playground's reset traced once in setup, its step once in the chunk; reused everywhere else.
    assert result["setup_env_traces"] == {"reset": 1, "step": 0}
    assert result["program_env_traces"] == {"chunk": {"reset": 0, "step": 1}, "eval": {"reset": 0, "step": 0},
                                            "init": {"reset": 0, "step": 0}}
    for name, times in stages.items():
        assert list(times) == ["trace", "lower", "compile"] and min(times.values()) >= 0
        assert result["program_compile_s"][name] == pytest.approx(sum(times.values()))
    # The tests' JAX cache is on: each program compiled is named with its key there.
    modules = {p["module"] for p in result["compile_cache"]}
    assert {"jit_run_chunk", "jit_eval_agent", "jit_init_agent"} <= modules
    assert all(p["key"].startswith(p["module"] + "-") for p in result["compile_cache"])
    assert result["setup_s"] == pytest.approx(sum(result["phases_s"][k] for k in ("backend_wait", "env", "program",
                                                                                   "abstract_state", "memory_check")))
    capsys.readouterr()
    for bad, message in ((["--set", "no_such=1"], "error: --set: "), (["--set", "num_envs=0"], "error: num_envs"),
                         (["--env", "NoSuchEnv"], "error: impl is for MuJoCo Playground envs")):
        assert bench_setup.main([*toy, *bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith(message) and err.count("\n") == 1


def test_cache_log_names_each_program_with_its_cache_hit_and_key(tmp_path):
    from benchmarks.bench_train import CacheLog

    before = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    try:
        constant = float(uuid.uuid4().int % 1000)  # a program no earlier run has cached

        def cached_twice(x):
            return x * constant + 1.0

        with CacheLog() as cache:
            for _ in range(2):
                jax.jit(cached_twice).lower(jnp.ones(3)).compile()
                jax.clear_caches()  # the second compile finds it on disk, not in memory
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before)
    mine = [p for p in cache.programs if p["module"] == "jit_cached_twice"]
    assert [p["hit"] for p in mine] == [False, True]
    assert mine[0]["key"] == mine[1]["key"] and mine[0]["key"].startswith("jit_cached_twice-")
    # Closed, it records nothing more, and the logger is as it was.
    seen = len(cache.programs)
    jax.jit(cached_twice).lower(jnp.ones(4)).compile()
    assert len(cache.programs) == seen
    assert logging.getLogger("jax._src.compiler").propagate
