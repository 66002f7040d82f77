"""Study files and `mqncqr compare --study`: parsing, one-line errors naming the file and the
entry, presets per dataset, the seeds of a cell in one vmapped program, and a study directory
made with other settings refused."""

from __future__ import annotations

import json

import pytest
from hypothesis import given
from hypothesis import strategies as st

from mqncqr.algos.mqn_cqr import MQNCQRConfig
from mqncqr.algos.presets import apply_presets
from mqncqr.cli import main
from mqncqr.compare import plan_study, run_study
from mqncqr.study import StudyError, cli_study, coerce_field, load_study, parse_assignment
from mqncqr.train import RunArgs

GOOD = """
seeds = [0, 1]
steps = 60
risk = "cvar:0.1"
[run]
eval_every = 30
final_episodes = 20
[[datasets]]
name = "tp"
path = "two-paths"
paper = { bc = [1.0, 2.0] }
[[algos]]
algo = "bc"
[[algos]]
algo = "mqn-cqr"
label = "mqn-released"
preset = ["released"]
set = { hidden = 16, n_quantiles = 8, penalty = "none" }
"""


def write(tmp_path, text: str, name: str = "study.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_a_toml_and_a_json_study_are_the_same_study(tmp_path):
    toml = load_study(write(tmp_path, GOOD))
    import tomllib

    as_json = load_study(write(tmp_path, json.dumps(tomllib.loads(GOOD)), "study.json"))
    assert toml.datasets == as_json.datasets and toml.entries == as_json.entries
    assert toml.seeds == (0, 1) and toml.steps == 60 and dict(toml.run) == {
        "eval_every": 30, "final_episodes": 20}
    released = toml.entries[1]
    assert released.label == "mqn-released" and released.preset == ("released",)
    assert dict(released.overrides) == {"hidden": 16, "n_quantiles": 8, "penalty": "none"}
    assert toml.datasets[0].paper == (("bc", (1.0, 2.0)),)


@pytest.mark.parametrize("edit,needle", [
    (("algo = \"bc\"", "algo = \"nope\""), "algos[0] (nope): unknown algorithm"),
    (("hidden = 16", "hiden = 16"), "algos[1] (mqn-released): MQNCQRConfig has no field 'hiden'"),
    (("hidden = 16", "hidden = \"wide\""), "hidden = \"wide\" is not of type int"),
    (("n_quantiles = 8", "n_quantiles = 0"), "n_quantiles=0 must be at least 1"),
    (("preset = [\"released\"]", "preset = [\"nope\"]"), "unknown preset 'nope'"),
    (("label = \"mqn-released\"", "label = \"bc\""), "repeats ['bc']"),
    (("label = \"mqn-released\"", "label = \"a/b\""), "not a usable folder name"),
    (("name = \"tp\"", "nam = \"tp\""), "datasets[0]: unknown key(s) ['nam']"),
    (("paper = { bc = [1.0, 2.0] }", "paper = { bc = [1.0] }"), "paper.bc must be"),
    (("seeds = [0, 1]", "seeds = [0, 0]"), "repeats ['0']"),
    (("steps = 60", "steps = -1"), "steps must be a positive integer"),
    (("risk = \"cvar:0.1\"", "risk = \"cvar:2\""), "eta"),
    (("eval_every = 30", "eval_every = \"often\""), "[run] eval_every"),
    (("eval_every = 30", "seed = 3"), "set by the study itself"),
    (("[run]", "[runs]"), "unknown key(s) ['runs']"),
    (("seeds = [0, 1]", "seeds = [0, 1"), "not valid TOML"),
    (("algo = \"bc\"", "algo = \"bc\"\ndatasets = [\"tq\"]"),
     "algos[0] (bc): datasets ['tq'] are not among the study's ['tp']"),
    (("algo = \"bc\"", "algo = \"bc\"\ndatasets = []"), "datasets is empty"),
])
def test_a_bad_study_file_gets_one_line_naming_the_file_and_the_entry(tmp_path, edit, needle):
    path = write(tmp_path, GOOD.replace(*edit))
    with pytest.raises(StudyError) as err:
        load_study(path)
    message = str(err.value)
    assert needle in message and str(path) in message and "\n" not in message


def test_compare_cli_reports_a_bad_study_in_one_line_and_writes_nothing(tmp_path, capsys):
    path = write(tmp_path, GOOD.replace("hidden = 16", "hiden = 16"))
    assert main(["compare", "--study", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "hiden" in err and str(path) in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()
    assert main(["compare", "--study", str(path), "--algos", "bc", "--out", "x"]) == 2
    assert "--algos cannot be given with it" in capsys.readouterr().err


@given(st.integers(-10**6, 10**6), st.floats(-1e6, 1e6, allow_nan=False))
def test_coerce_field_keeps_values_of_the_field_type_and_widens_ints_to_floats(i, x):
    assert coerce_field(MQNCQRConfig, "hidden", i, "w") == i
    assert coerce_field(MQNCQRConfig, "critic_lr", i, "w") == float(i)
    assert isinstance(coerce_field(MQNCQRConfig, "critic_lr", i, "w"), float)
    assert coerce_field(MQNCQRConfig, "critic_lr", x, "w") == x
    assert coerce_field(MQNCQRConfig, "target_entropy", None, "w") is None
    for bad_field, bad in (("hidden", x + 0.5 if x == int(x) else x), ("hidden", True),
                           ("learn_alpha", i), ("critic_lr", "fast")):
        with pytest.raises(StudyError, match=f"{bad_field} = "):
            coerce_field(MQNCQRConfig, bad_field, bad, "w")
    assert coerce_field(RunArgs, "batch_devices", "auto", "w") == "auto"
    assert coerce_field(RunArgs, "seeds", [i % 7, 9], "w") == (i % 7, 9)


def test_set_flags_reach_the_algorithms_that_have_the_field():
    scope, field, value = parse_assignment("mqn-cqr.min-z-weight=5", "--set")
    assert (scope, field, value) == ("mqn-cqr", "min_z_weight", 5)
    assert parse_assignment("penalty=paper", "--set") == ("", "penalty", "paper")
    study = cli_study(["mqn-cqr", "cql", "bc"], "two-paths", "cvar:0.1", [0], 10,
                      presets=["mqn-cqr=released"],
                      assignments=["min_z_weight=3", "bc.actor_hidden=32",
                                   "run.eval_episodes=7"])
    entries = {e.label: dict(e.overrides) for e in study.entries}
    assert entries == {"mqn-cqr": {"min_z_weight": 3.0}, "cql": {"min_z_weight": 3.0},
                       "bc": {"actor_hidden": 32}}
    assert study.entries[0].preset == ("released",) and study.entries[1].preset == ()
    assert dict(study.run) == {"eval_episodes": 7}
    with pytest.raises(StudyError, match="none of"):
        cli_study(["bc"], "two-paths", "cvar:0.1", [0], 10, assignments=["n_quantiles=4"])


def test_plan_applies_the_dataset_presets_and_the_protocol_in_order(tmp_path):
    path = write(tmp_path, GOOD.replace('name = "tp"', 'name = "hopper-medium"').replace(
        'preset = ["released"]', 'preset = ["{dataset}-cvar0.1", "mujoco-cpu", "released"]'))
    study = load_study(path)
    runs = plan_study(study, tmp_path / "out", progress=False, only=("hopper-medium/mqn-released",))
    assert [r.seed for r in runs] == [0, 1] and {r.label for r in runs} == {"mqn-released"}
    config = runs[0].config
    expected = apply_presets(runs[0].task.configure(MQNCQRConfig()),
                             ["hopper-medium-cvar0.1", "mujoco-cpu", "released"])
    import dataclasses

    expected = dataclasses.replace(expected, hidden=16, n_quantiles=8, penalty="none")
    assert config == expected and config.actor_lr == 1e-4 and config.min_z_weight == 10.0
    assert runs[0].run.steps == 60 and runs[0].run.eval_every == 30  # the study's, not the
    assert runs[0].run.eval_episodes == 50  # ... protocol's; the protocol's where unset
    assert runs[0].path == tmp_path / "out" / "runs" / "hopper-medium" / "mqn-released-seed0"
    with pytest.raises(StudyError, match="matches no dataset"):
        plan_study(study, tmp_path / "out", only=("nowhere",))


def test_an_entry_runs_only_on_the_datasets_it_lists(tmp_path):
    """An entry whose per-task preset exists for some datasets only (O-RAAC's) names them."""
    two = GOOD.replace('[[algos]]\nalgo = "bc"', '[[datasets]]\nname = "hopper-medium"\n'
                       'path = "two-paths"\n[[algos]]\nalgo = "bc"')
    study = load_study(write(tmp_path, two.replace(
        'algo = "bc"', 'algo = "bc"\ndatasets = ["hopper-medium"]')))
    cells = {(r.dataset, r.label) for r in plan_study(study, tmp_path / "out", progress=False)}
    assert cells == {("hopper-medium", "bc"), ("tp", "mqn-released"),
                     ("hopper-medium", "mqn-released")}
    with pytest.raises(StudyError, match="matches no dataset"):
        plan_study(study, tmp_path / "out", only=("tp/bc",))
    oraac = two.replace('algo = "bc"', 'algo = "oraac"\npreset = ["oraac-{dataset}"]')
    with pytest.raises(StudyError, match="unknown preset 'oraac-tp'"):
        plan_study(load_study(write(tmp_path, oraac)), tmp_path / "out")
    study = load_study(write(tmp_path, oraac.replace(
        'algo = "oraac"', 'algo = "oraac"\ndatasets = ["hopper-medium"]')))
    runs = plan_study(study, tmp_path / "out", progress=False, only=("hopper-medium/oraac",))
    assert runs and runs[0].config.gamma == 0.9  # O-RAAC's hopper-medium setting


@pytest.fixture(scope="module")
def finished_study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("study")
    path = write(tmp, GOOD)
    log = []
    results = run_study(load_study(path), tmp / "out", progress=False, log=log.append)
    return tmp, path, results, log


def test_a_study_trains_the_seeds_of_a_cell_together_and_tabulates_every_cell(finished_study):
    tmp, path, results, log = finished_study
    assert len(log) == 4 and all("(seeds 0 1 in one program)" in line for line in log)
    for seed in (0, 1):
        summary = json.loads((tmp / "out" / "runs" / "tp" / f"mqn-released-seed{seed}" /
                              "summary.json").read_text())
        assert summary["vmapped_with_seeds"] == [0, 1] and summary["steps"] == 60
    assert [(r["dataset"], r["label"]) for r in results["rows"]] == [
        ("tp", "bc"), ("tp", "mqn-released")]
    assert results["rows"][0]["paper"] == {"normalized_mean": 1.0, "normalized_worst_0.1": 2.0}
    assert "paper" not in results["rows"][1]
    md = (tmp / "out" / "results.md").read_text()
    assert "## tp" in md and "| 1.0 / 2.0 |" in md
    for figure in ("learning_curves.png", "z_tails.png", "q_data_vs_random.png"):
        assert (tmp / "out" / "tp" / figure).stat().st_size > 1000
    assert len(results["figures"]) == 4  # and the crossing ratio


def test_a_rerun_skips_and_a_study_with_other_settings_is_refused(finished_study, tmp_path):
    tmp, path, results, _ = finished_study
    log = []
    again = run_study(load_study(path), tmp / "out", progress=False, log=log.append)
    assert all("skipped" in line for line in log) and again["rows"] == results["rows"]
    other = write(tmp_path, GOOD.replace("final_episodes = 20", "final_episodes = 30"))
    before = (tmp / "out" / "study.json").read_text()
    with pytest.raises(ValueError, match="final_episodes"):
        run_study(load_study(other), tmp / "out", progress=False, log=log.append)
    assert (tmp / "out" / "study.json").read_text() == before


def test_a_run_made_before_a_config_field_existed_matches_at_the_field_s_default(
        finished_study, tmp_path):
    """A run directory whose config.json lacks a field (added to the code since) is the
    plan's run while the plan holds the field's default, and refused once it does not."""
    import shutil

    from mqncqr.compare import status

    tmp, path, _, _ = finished_study
    out = tmp_path / "out"
    shutil.copytree(tmp / "out", out)
    planned = [r for r in plan_study(load_study(path), out, progress=False)
               if r.label == "mqn-released"][0]
    record = planned.path / "config.json"
    saved = json.loads(record.read_text())
    assert saved["config"].pop("alpha_init") is None  # as if written before the field
    record.write_text(json.dumps(saved))
    assert status(planned) == "done"
    import dataclasses

    changed = dataclasses.replace(planned, config=dataclasses.replace(planned.config,
                                                                      alpha_init=1.0))
    with pytest.raises(ValueError, match=r"hyperparameters \(alpha_init\)"):
        status(changed)
    # a field the code retired (it changed memory only) is read past; an unknown one is not
    saved["config"]["penalty_chunks"] = 3
    record.write_text(json.dumps(saved))
    assert status(planned) == "done"
    saved["config"]["penalty_chunkz"] = 3
    record.write_text(json.dumps(saved))
    with pytest.raises(ValueError, match="malformed.*penalty_chunkz"):
        status(planned)


def test_a_diverged_cell_is_reported_kept_and_not_retried_while_the_others_finish(
        tmp_path, monkeypatch):
    import mqncqr.compare as compare_module
    from mqncqr.train import TrainingDiverged, train_seeds

    def diverging(algo, config, runs, *args, **kwargs):
        if algo.name == "mqn-cqr":
            raise TrainingDiverged("training diverged, non-finite critic_loss at step 30")
        return train_seeds(algo, config, runs, *args, **kwargs)

    monkeypatch.setattr(compare_module, "train_seeds", diverging)
    path = write(tmp_path, GOOD.replace("steps = 60", "steps = 30"))
    log = []
    results = run_study(load_study(path), tmp_path / "out", progress=False, log=log.append)
    assert [r["label"] for r in results["rows"]] == ["bc"]
    assert [(d["label"], d["seed"]) for d in results["diverged"]] == [
        ("mqn-released", 0), ("mqn-released", 1)]
    assert "**Diverged**: tp mqn-released seed 0" in (tmp_path / "out" / "results.md").read_text()
    log.clear()
    run_study(load_study(path), tmp_path / "out", progress=False, log=log.append)
    assert sum("diverged earlier" in line for line in log) == 2
    assert sum("finished earlier" in line for line in log) == 2


def test_only_trains_the_chosen_cells_and_the_table_keeps_the_cells_finished_before(tmp_path):
    path = write(tmp_path, GOOD.replace("steps = 60", "steps = 20"))
    study = load_study(path)
    log = []
    first = run_study(study, tmp_path / "out", progress=False, log=log.append,
                      only=("tp/bc",))
    assert [r["label"] for r in first["rows"]] == ["bc"] and len(log) == 2
    log.clear()
    second = run_study(study, tmp_path / "out", progress=False, log=log.append,
                       only=("tp/mqn-released",))
    assert len(log) == 2 and all("mqn-released" in line for line in log)
    assert [r["label"] for r in second["rows"]] == ["bc", "mqn-released"]
    assert second["rows"][0] == first["rows"][0]


def test_dataset_paths_expand_the_data_folder_and_other_variables(tmp_path, monkeypatch):
    from mqncqr.data.formats import project_root

    text = GOOD.replace('path = "two-paths"', 'path = "${MQNCQR_DATA_DIR}/a.hdf5"')
    monkeypatch.delenv("MQNCQR_DATA_DIR", raising=False)
    assert load_study(write(tmp_path, text)).datasets[0].path == str(project_root() / "a.hdf5")
    monkeypatch.setenv("MQNCQR_DATA_DIR", str(tmp_path / "data"))
    assert load_study(write(tmp_path, text)).datasets[0].path == str(tmp_path / "data" / "a.hdf5")
