"""CLI contract: errors are one line on stderr, exit 2, no traceback, nothing overwritten."""

import json

import pytest

from mqncqr.cli import main


def run_cli(argv, capsys):
    try:
        code = main(argv)
    except SystemExit as exit_:  # tyro's own argument errors
        code = exit_.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize("argv, needle", [
    (["train", "--algo", "nope"], "unknown algorithm"),
    (["train", "--dataset", "nope"], "unknown dataset"),
    (["train", "--risk", "cvar:0"], "eta must lie in (0, 1]"),
    (["train", "--risk", "cvar:1.5"], "eta must lie in (0, 1]"),
    (["train", "--risk", "banana"], "unknown risk measure"),
    (["train", "--steps", "0"], "--steps must be positive"),
    (["train", "--steps", "-5"], "--steps must be positive"),
    (["train", "--preset", "nope"], "unknown preset"),
    (["train", "--anchor", "middle"], "anchor"),
    (["frobnicate"], "unknown command"),
])
def test_bad_arguments_exit_2_with_one_line(argv, needle, capsys):
    code, _, err = run_cli(argv, capsys)
    assert code == 2
    assert "Traceback" not in err
    if needle != "anchor":  # tyro words its own choice errors
        lines = [line for line in err.strip().splitlines() if line.strip()]
        assert len(lines) == 1, err
        assert needle in err
    else:
        assert "middle" in err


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
