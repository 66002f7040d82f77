"""CLI contract: errors are one line on stderr, exit 2, no traceback, nothing overwritten."""

import dataclasses
import json

import pytest
from conftest import assert_one_line_error, run_cli


@pytest.mark.parametrize("argv, needle", [
    (["train", "--algo", "nope"], "unknown algorithm"),
    (["train", "--dataset", "nope"], "unknown dataset"),
    (["train", "--risk", "cvar:0"], "eta must lie in (0, 1]"),
    (["train", "--risk", "cvar:1.5"], "eta must lie in (0, 1]"),
    (["train", "--risk", "banana"], "unknown risk measure"),
    (["train", "--steps", "0"], "--steps must be positive"),
    (["train", "--steps", "-5"], "--steps must be positive"),
    (["train", "--preset", "nope"], "unknown preset"),
    (["train", "--anchor", "middle"], "--anchor 'middle' is not one of"),
    (["frobnicate"], "unknown command"),
    # what tyro parses: its boxed panels become one line too
    (["train", "--steps", "abc"], "Error parsing --steps: invalid literal"),
    (["train", "--bogus-flag"], "Unrecognized options: --bogus-flag"),
    (["train", "--seeds", "1", "abc"], "['1', 'abc']"),
])
def test_bad_arguments_exit_2_with_one_line(argv, needle, capsys):
    code, _, err = run_cli(argv, capsys)
    assert code == 2
    assert "Traceback" not in err and "│" not in err
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert needle in err


def test_non_empty_output_directory_is_refused_and_untouched(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    precious = out / "summary.json"
    precious.write_text('{"keep": true}')
    code, _, err = run_cli(["train", "--steps", "10", "--out", str(out)], capsys)
    assert code == 2
    assert "not empty" in err and "Traceback" not in err
    assert json.loads(precious.read_text()) == {"keep": True}
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]


def test_presets_lists_released_and_paper_tasks(capsys):
    code, out, _ = run_cli(["presets"], capsys)
    assert code == 0
    names = {line.split()[0] for line in out.splitlines()}
    assert {"released", "released-code"} <= names
    for env in ("halfcheetah", "hopper", "walker2d"):
        for level in ("random", "medium", "medium-replay", "medium-expert", "expert"):
            assert {f"{env}-{level}-neutral", f"{env}-{level}-cvar0.1"} <= names


def test_bench_rejects_unknown_case(capsys):
    code, _, err = run_cli(["bench", "--cases", "nope"], capsys)
    assert code == 2 and "unknown bench case" in err and "Traceback" not in err


def test_bench_refuses_a_case_needing_more_devices_than_jax_has(capsys, monkeypatch):
    import jax

    from mqncqr import bench

    have = len(jax.devices())  # JAX started: its device count is fixed from here on
    wide = dataclasses.replace(bench.CASES["sac"], batch_devices=2 * have)
    monkeypatch.setitem(bench.CASES, "sac-wide", wide)
    code, _, err = run_cli(["bench", "--cases", "sac", "sac-wide"], capsys)
    assert_one_line_error(code, err, "['sac-wide']", f"{have} cpu device(s)")


def test_bench_measures_the_bf16_ceiling_only_for_bf16_cases(capsys, monkeypatch, tmp_path):
    """The CLI's plumbing, with the timings faked (speed is the benchmark's, not a test's):
    a bf16 case gets its fraction of the bf16 ceiling, measured only when one is named."""
    from mqncqr import bench

    real_ceiling, measured = bench.matmul_ceiling, []

    def ceiling(dtype="float32", **_):
        measured.append(dtype)
        return 100.0 if dtype == "float32" else 400.0

    monkeypatch.setattr(bench, "matmul_ceiling", ceiling)
    monkeypatch.setattr(bench, "memory_bandwidth", lambda megabytes: 10.0)
    monkeypatch.setattr(bench, "bench_case", lambda name, case, *a: {
        "name": name, "updates_per_s": 2.0, "gflop_per_update": 20.0, "achieved_gflops": 40.0,
        "peak_memory_mb": 1.0, "call_updates_per_s": [2.0]})
    out = tmp_path / "b.json"
    assert run_cli(["bench", "--cases", "sac", "--json", str(out)], capsys)[0] == 0
    assert measured == ["float32"]
    assert json.loads(out.read_text())["machine"]["ceiling_bf16_gflops"] is None
    measured.clear()
    code, printed, _ = run_cli(["bench", "--cases", "mqn-cqr-paper", "mqn-cqr-paper-bf16",
                                "--json", str(out)], capsys)
    assert code == 0 and measured == ["float32", "bfloat16"]
    assert "bf16 matmul ceiling (fp32 result): 400.0 GFLOP/s" in printed
    assert "= 40% of ceiling (10% of the bf16 one)" in printed
    saved = json.loads(out.read_text())
    assert saved["machine"]["ceiling_bf16_gflops"] == 400.0
    fp32, bf16 = saved["results"]
    assert fp32["fraction_of_ceiling"] == bf16["fraction_of_ceiling"] == 0.4
    assert "fraction_of_bf16_ceiling" not in fp32 and bf16["fraction_of_bf16_ceiling"] == 0.1
    assert real_ceiling(size=64, repeats=1, rounds=1, dtype="bfloat16") > 0  # it runs


@pytest.mark.parametrize("presets, risk", [
    ([], "cvar:0.1"),  # the front door is risk-averse
    (["--preset", "released"], "cvar:0.1"),  # a preset that says nothing of the risk
    (["--preset", "hopper-medium-neutral"], "neutral"),  # one that does
])
def test_train_risk_default_is_cvar_unless_a_flag_or_preset_chooses(presets, risk, capsys):
    code, out, _ = run_cli(["train", *presets, "--help"], capsys)
    assert code == 0
    flat = "".join(ch for ch in out if not ch.isspace() and ch not in "│")  # the help's box
    after = flat.split("--riskSTR", 1)[1]
    assert after[: after.index(")") + 1].endswith(f"(default:{risk})"), after[:200]


TINY = ["--hidden", "16", "--embed-dim", "8", "--actor-hidden", "16", "--n-quantiles", "8",
        "--batch-size", "16", "--no-progress"]


def test_a_diverging_run_stops_with_one_line_that_says_what_is_kept(tmp_path, capsys):
    out = tmp_path / "div"
    # behaviour cloning: the cheapest update to compile, driven to inf by its learning rate
    code, _, err = run_cli(["train", "--algo", "bc", "--steps", "20", "--scan-steps", "10",
                            "--eval-every", "0", "--actor-lr", "1e30", "--actor-hidden", "16",
                            "--batch-size", "16", "--no-progress", "--out", str(out)], capsys)
    assert_one_line_error(code, err, "training diverged")
    assert "no checkpoint had been saved yet" in err
    assert (out / "progress.csv").read_text().count("\n") == 2  # header + the diverged row
    code, _, err = run_cli(["train", "--resume", "--out", str(out)], capsys)
    assert_one_line_error(code, err, "has no checkpoint to resume from")


@pytest.mark.parametrize("argv, needle", [
    (["train", "--seed", "99999999999999999999"], "seeds must lie in [0, 2**32)"),
    (["train", "--seeds", "0", "-1"], "seeds must lie in [0, 2**32)"),
    (["train", "--penalty", "location", "--critic", "iqn"], "needs critic='mqn'"),
    (["train", "--resume", "--out", "x", "--steps", "0"], "--steps must be positive"),
    (["bench", "--cases"], "at least one case"),
    (["bench", "--all", "--cases", "sac"], "--all and --cases"),
    (["bench", "--cases", "sac", "--json", "/nonexistent/dir/b.json"], "not a writable"),
    (["train", "--dataset"], "argument --dataset: expected one argument"),  # first pass too
    (["train", "--dataset", "two-paths-03"], "dataset 'two-paths-03': write it 'two-paths-3'"),
    (["train", "--dataset", "two-paths-0"], "write it 'two-paths'"),
    (["train", "--resume", "--out", "x", "--st", "5"], "not ['--st', '5']"),  # no abbreviations
    # a config's refusal names the flag, not the field
    (["train", "--critic-lr", "inf"], "--critic-lr inf must be a finite number"),
    (["train", "--kappa", "nan"], "--kappa nan must be a finite number"),
    (["train", "--penalty", "cql", "--min-z-weight", "-5"], "--min-z-weight -5.0 must be >= 0"),
    (["train", "--hidden", "0"], "--hidden 0 must be at least 1"),
    (["train", "--algo", "oraac", "--kl-weight", "-1"], "--kl-weight -1.0 must be >= 0"),
    (["train", "--num-penalty-actions", "0"], "--num-penalty-actions 0 must be at least 1"),
    (["collect", "--env", "Hopper-v5", "--level", "medium", "--out", "c.hdf5",
      "--sac-steps", "0"], "--sac-steps 0 must be at least 1"),
    (["collect", "--env", "Hopper-v5", "--level", "medium", "--out", "c.hdf5",
      "--start-steps", "-3"], "--start-steps -3 must lie in [0, --sac-steps)"),
    (["train", "--dataset-seed", "-1"], "--dataset-seed must lie in [0, 2**32)"),
    (["evaluate", "x", "--seed", "-1"], "argument --seed: must be an integer in [0, 2**32)"),
    (["relabel", "x.hdf5", "--task", "hopper", "--seed", "-3", "--out", "y.hdf5"],
     "argument --seed: must be an integer in [0, 2**32), got '-3'"),
])
def test_more_bad_arguments_exit_2_with_one_line_before_any_work(argv, needle, tmp_path,
                                                                 capsys):
    out = tmp_path / "never"
    extra = ["--out", str(out)] if argv[0] == "train" and "--resume" not in argv else []
    code, _, err = run_cli(argv + extra, capsys)
    assert_one_line_error(code, err, needle)
    assert not out.exists()  # refused before anything was created


def test_seeds_are_all_checked_before_any_directory_is_made(tmp_path, capsys):
    """--seeds' OUT is refused when not empty, as a single run's (not into a finished run,
    nor beside other seeds' runs), and the library checks every seed's directory first."""
    root = tmp_path / "five"
    (root / "seed6").mkdir(parents=True)
    (root / "seed6" / "keep.txt").write_text("keep")
    code, _, err = run_cli(["train", "--seeds", "5", "6", "--steps", "10", "--out", str(root),
                            *TINY], capsys)
    assert_one_line_error(code, err, f"{root} exists and is not empty")
    assert sorted(p.name for p in root.iterdir()) == ["seed6"]  # no seed5/ left behind
    assert (root / "seed6" / "keep.txt").read_text() == "keep"
    from mqncqr.algos import get_algorithm
    from mqncqr.tasks import get_task
    from mqncqr.train import RunArgs, train_seeds

    algo, task = get_algorithm("bc"), get_task("two-paths")
    runs = [RunArgs(algo="bc", dataset="two-paths", seed=s) for s in (5, 6)]
    with pytest.raises(ValueError, match="seed6 exists and is not empty"):
        train_seeds(algo, algo.default_config(), runs, task.make_dataset(100, 0), task,
                    [root / "seed5", root / "seed6"])
    assert sorted(p.name for p in root.iterdir()) == ["seed6"]


def test_a_corrupt_json_file_is_named_in_the_error(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text('{"algo": "mqn-cqr", "run": {}, "config": {}}')
    (run / "summary.json").write_text("{")
    code, _, err = run_cli(["plot", str(run)], capsys)
    assert_one_line_error(code, err, f"{run / 'summary.json'} is not valid JSON")
    (run / "summary.json").unlink()
    (run / "eval.csv").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    code, _, err = run_cli(["plot", str(run)], capsys)
    assert_one_line_error(code, err, f"{run / 'eval.csv'} cannot be read as CSV")
    (run / "eval.csv").write_text("step,mean_return\n10,nan\n20,nan\n")  # a diverged run
    (run / "progress.csv").write_text("step,critic_loss,z_low,z_mean,z_high,crossing_ratio\n"
                                      "10,nan,nan,nan,nan,nan\n")
    code, _, err = run_cli(["plot", str(run)], capsys)
    assert_one_line_error(code, err, "nothing to plot")
    assert not (run / "plots").exists()


def test_resume_answers_help(capsys):
    """Resume's own errors point at `mqncqr train --resume --help`: it must exist."""
    code, out, _ = run_cli(["train", "--resume", "--help"], capsys)
    assert code == 0 and out.startswith("usage: mqncqr train --resume")
    assert "--steps" in out and "--no-progress" in out


@pytest.mark.parametrize("command", ["presets", "datasets"])
def test_argument_free_commands_answer_help(command, capsys):
    code, out, _ = run_cli([command, "--help"], capsys)
    assert code == 0 and out.startswith(f"usage: mqncqr {command}")


def test_train_notes_when_its_steps_run_past_the_actors_decay():
    """The note `mqncqr train` prints when --steps runs past the actor's learning-rate
    decay, and none otherwise (no decay, or a run that ends within it)."""
    from mqncqr.algos.mqn_cqr import MQNCQRConfig
    from mqncqr.cli import actor_frozen_note

    decayed = MQNCQRConfig(actor_lr_decay_start=8000, actor_lr_decay_steps=4000)
    note = actor_frozen_note(decayed, 20_000)
    assert "at update 12000" in note and "the last 8000 of --steps 20000" in note
    assert actor_frozen_note(decayed, 12_000) is None
    assert actor_frozen_note(decayed, 3000) is None
    assert actor_frozen_note(MQNCQRConfig(), 10**6) is None


def test_train_config_starts_a_new_run_with_a_saved_configuration(tmp_path, capsys):
    first = tmp_path / "first"
    flags = ["--dataset", "two-paths", "--dataset-size", "300", "--steps", "20",
             "--scan-steps", "10", "--eval-every", "0", "--final-episodes", "5", *TINY,
             "--gamma", "0.9"]
    code, _, err = run_cli(["train", *flags, "--out", str(first)], capsys)
    assert code == 0, err
    second = tmp_path / "second"
    code, _, err = run_cli(["train", "--config", str(first / "config.json"), "--seed", "4",
                            "--steps", "30", "--no-progress", "--out", str(second)], capsys)
    assert code == 0, err
    a, b = (json.loads((d / "config.json").read_text()) for d in (first, second))
    assert a["config"] == b["config"] and b["config"]["gamma"] == 0.9
    assert b["run"]["seed"] == 4 and b["run"]["steps"] == 30
    assert {k: v for k, v in a["run"].items() if k not in ("seed", "steps", "out")} == {
        k: v for k, v in b["run"].items() if k not in ("seed", "steps", "out")}
    assert json.loads((first / "summary.json").read_text())["steps"] == 20  # left alone
    code, _, err = run_cli(["train", "--config", str(first), "--algo", "cql"], capsys)
    assert_one_line_error(code, err, "is a mqn-cqr configuration")
    (tmp_path / "bad.json").write_text('{"algo": "mqn-cqr", "config": {"hiden": 3}}')
    code, _, err = run_cli(["train", "--config", str(tmp_path / "bad.json")], capsys)
    assert_one_line_error(code, err, "bad.json is malformed")


def test_presets_show_prints_a_configuration_that_train_config_reads(tmp_path, capsys):
    from mqncqr.algos import get_algorithm
    from mqncqr.algos.presets import apply_presets

    code, out, err = run_cli(["presets", "--show", "mujoco-cpu", "--algo", "cql"], capsys)
    assert code == 0, err
    shown = json.loads(out)
    want = apply_presets(get_algorithm("cql").default_config(), ["mujoco-cpu"])
    assert shown["algo"] == "cql" and shown["config"] == json.loads(json.dumps(
        dataclasses.asdict(want)))
    assert shown["run"]["steps"] == 25_000 and shown["run"]["eval_episodes"] == 50
    path = tmp_path / "cql.json"
    path.write_text(out)
    run = tmp_path / "run"
    code, _, err = run_cli(["train", "--config", str(path), "--dataset", "two-paths",
                            "--dataset-size", "300", "--steps", "10", "--scan-steps", "10",
                            "--eval-every", "0", "--final-episodes", "5", "--no-progress",
                            "--out", str(run)], capsys)
    assert code == 0, err
    saved = json.loads((run / "config.json").read_text())
    assert saved["algo"] == "cql" and saved["config"]["hidden"] == 64
    code, _, err = run_cli(["presets", "--show", "nope"], capsys)
    assert_one_line_error(code, err, "unknown preset")
