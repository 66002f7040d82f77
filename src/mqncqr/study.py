"""A study: datasets x algorithm entries x seeds, with presets and field overrides.

`mqncqr compare` runs one. It comes from the command line (`--algos`, `--dataset`, ...) or
from a study file, TOML or JSON (`--study FILE`, e.g. `studies/stochastic_mujoco.toml`):

    seeds = [0, 1, 2]
    steps = 30000
    risk = "cvar:0.1"           # for the algorithms that have a risk measure
    preset = ["mujoco-cpu"]     # applied to every entry, before the entry's own
    [run]                       # RunArgs fields for every run (eval_every, eval_episodes, ...)
    eval_episodes = 20
    [[datasets]]
    name = "hopper-medium"      # its folder under OUT/runs and its label in the tables
    path = "${MQNCQR_DATA_DIR}/hopper_medium-v5-official.hdf5"   # a file, minari:ID or built-in
    env = "Hopper-v5"           # optional, as `mqncqr train --env` / --stochastic
    paper = { mqn-cqr = [59.0, 37.3] }   # optional: numbers to print beside a label's row
    [[algos]]
    algo = "mqn-cqr"
    label = "mqn-cqr-released"  # default: the algorithm's name; must be unique
    preset = ["{dataset}-cvar0.1", "released"]   # {dataset}: the dataset's name
    set = { min_z_weight = 5.0 }
    datasets = ["hopper-medium"]   # optional: the datasets it runs on (default: all)

`${MQNCQR_DATA_DIR}` (and any other variable) is expanded; unset, it is the project's data
folder (`data.formats.project_root`, `~/.mqncqr/datasets`), where `scripts/make_datasets.py`
writes. Every problem is one line naming the file and the entry (`StudyError`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import tomllib
from pathlib import Path

from mqncqr.algos import get_algorithm
from mqncqr.algos.presets import apply_presets
from mqncqr.data.formats import project_root
from mqncqr.risk import RiskMeasure
from mqncqr.train import SEED_LIMIT, RunArgs

_TOP_KEYS = {"seeds", "steps", "risk", "preset", "run", "datasets", "algos", "vmap_seeds"}
_DATASET_KEYS = {"name", "path", "env", "stochastic", "paper"}
_ENTRY_KEYS = {"algo", "label", "preset", "set", "datasets"}
# RunArgs fields a study decides per run itself (or that belong to one `mqncqr train` call)
_RUN_FIELDS_NOT_SET = {"algo", "dataset", "env", "stochastic", "seed", "seeds", "out", "preset",
                       "steps", "progress"}


class StudyError(ValueError):
    """A bad study (file or flags): one line that names the file and the entry."""


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    name: str | None  # None: the command line's single dataset (no folder of its own)
    path: str
    env: str | None = None
    stochastic: str | None = None
    paper: tuple = ()  # (label, (mean, worst-0.1)) pairs: published numbers for the tables


@dataclasses.dataclass(frozen=True)
class Entry:
    algo: str
    label: str
    preset: tuple[str, ...] = ()
    overrides: tuple = ()  # (field, value) pairs of the algorithm's config
    datasets: tuple[str, ...] = ()  # the dataset names it runs on; empty: every one

    def runs_on(self, dataset: DatasetSpec) -> bool:
        return not self.datasets or dataset.name in self.datasets


@dataclasses.dataclass(frozen=True)
class Study:
    datasets: tuple[DatasetSpec, ...]
    entries: tuple[Entry, ...]
    seeds: tuple[int, ...]
    risk: str = "cvar:0.1"
    steps: int | None = None
    preset: tuple[str, ...] = ()  # before every entry's own presets
    run: tuple = ()  # (field, value) pairs of RunArgs for every run
    vmap_seeds: bool = True  # the seeds of one (dataset, entry) in one vmapped program
    source: str = "the command line"

    def settings(self) -> dict:
        """What a study directory records and a later run must share (JSON-ready)."""
        return {"risk": self.risk, "steps": self.steps, "preset": list(self.preset),
                "run": dict(self.run), "vmap_seeds": self.vmap_seeds}


def coerce_field(cls, name: str, value, where: str):
    """`value` as the type of dataclass `cls`'s field `name` (JSON and TOML give lists for
    tuples and ints for floats); StudyError naming `where` if it cannot be."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if name not in fields:
        close = [f for f in fields if name.replace("-", "_") == f]
        hint = f" (write it {close[0]!r})" if close else ""
        raise StudyError(f"{where}: {cls.__name__} has no field {name!r}{hint}")
    kind = str(fields[name].type)
    options = [k.strip() for k in kind.split("|")]
    if value is None and "None" in options:
        return None
    for option in options:
        if option == "bool" and isinstance(value, bool):
            return value
        if option == "int" and isinstance(value, int) and not isinstance(value, bool):
            return value
        if option == "float" and isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        if option == "str" and isinstance(value, str):
            return value
        if option.startswith("Literal[") and value in re.findall(r"'([^']*)'|\"([^\"]*)\"",
                                                                 option)[0]:
            return value
        if option.startswith("tuple[int") and isinstance(value, list | tuple) and all(
                isinstance(v, int) and not isinstance(v, bool) for v in value):
            return tuple(value)
        if option.startswith("tuple[str") and isinstance(value, list | tuple) and all(
                isinstance(v, str) for v in value):
            return tuple(value)
    raise StudyError(f"{where}: {name} = {json.dumps(value)} is not of type {kind}")


def parse_assignment(text: str, where: str) -> tuple[str, str, object]:
    """`[SCOPE.]FIELD=VALUE` of `--set` -> (scope or '', field, value); VALUE is read as JSON
    (numbers, true/false, null, lists), else kept as a string."""
    if "=" not in text:
        raise StudyError(f"{where} {text!r}: write [ALGO.]FIELD=VALUE, e.g. "
                         "mqn-cqr.min_z_weight=5 or run.eval_episodes=20")
    left, raw = text.split("=", 1)
    scope, _, field = left.rpartition(".")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return scope, field.replace("-", "_"), value


def _expand(path: str) -> str:
    env = dict(os.environ)
    env.setdefault("MQNCQR_DATA_DIR", str(project_root()))
    expanded = re.sub(r"\$\{(\w+)\}|\$(\w+)",
                      lambda m: env.get(m.group(1) or m.group(2), m.group(0)), path)
    return os.path.expanduser(expanded)


def _strings(value, where: str) -> tuple[str, ...]:
    if isinstance(value, str):
        return (value,)
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise StudyError(f"{where}: expected a name or a list of names, got {json.dumps(value)}")
    return tuple(value)


def _table(value, where: str) -> dict:
    if not isinstance(value, dict):
        raise StudyError(f"{where}: expected a table, got {json.dumps(value)}")
    return value


def _unknown(keys, allowed, where: str) -> None:
    extra = sorted(set(keys) - allowed)
    if extra:
        raise StudyError(f"{where}: unknown key(s) {extra}; allowed: {sorted(allowed)}")


def _items(raw: dict, key: str, allowed: set, src: str):
    """(where, table) of each table in the list `raw[key]` ([[key]] in TOML), checked."""
    items = raw.get(key, [])
    if not isinstance(items, list):
        raise StudyError(f"{src}: {key} must be a list of tables ([[{key}]])")
    for i, item in enumerate(items):
        where = f"{src}: {key}[{i}]"
        item = _table(item, where)
        _unknown(item, allowed, where)
        yield where, item


def build_entry(algo: str, label: str | None, preset, overrides: dict, where: str) -> Entry:
    """An entry with its config checked now (algorithm, presets, fields, values)."""
    try:
        algorithm = get_algorithm(algo)
    except ValueError as err:
        raise StudyError(f"{where}: {err}") from None
    pairs = tuple((k.replace("-", "_"), coerce_field(algorithm.config_cls, k.replace("-", "_"),
                                                     v, where))
                  for k, v in overrides.items())
    config = algorithm.default_config()
    try:  # presets naming {dataset} are checked per dataset, when the study is planned
        config = apply_presets(config, [p for p in preset if "{dataset}" not in p])
        config = dataclasses.replace(config, **dict(pairs))
        config.validate()
    except ValueError as err:
        raise StudyError(f"{where}: {err}") from None
    return Entry(algorithm.name, label or algorithm.name, tuple(preset), pairs)


def cli_study(algos, dataset: str, risk: str, seeds, steps: int | None, env=None,
              stochastic=None, presets=(), assignments=()) -> Study:
    """The study of `mqncqr compare`'s flags: one dataset, one entry per algorithm.

    presets: NAME (every algorithm) or ALGO=NAME, applied in the order given; assignments:
    `--set [ALGO.|run.]FIELD=VALUE` (no scope: every algorithm whose config has the field)."""
    if not algos:
        raise StudyError("--algos needs at least one algorithm")
    names = []
    for a in algos:
        try:
            names.append(get_algorithm(a).name)
        except ValueError as err:
            raise StudyError(f"--algos: {err}") from None
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise StudyError(f"--algos repeats {repeated}")
    common, own = [], {n: [] for n in names}  # each algorithm's presets in the flags' order
    for text in presets:
        algo, _, name = text.rpartition("=")
        if not algo:
            common.append(name)
        elif get_algorithm(algo).name not in own:
            raise StudyError(f"--preset {text}: {algo} is not among --algos {names}")
        for n in ([get_algorithm(algo).name] if algo else names):
            own[n].append(name)
    sets, run = {n: {} for n in names}, {}
    for text in assignments:
        scope, field, value = parse_assignment(text, "--set")
        if scope == "run":
            run[field] = coerce_field(RunArgs, field, value, f"--set {text}")
            continue
        targets = [get_algorithm(scope).name] if scope else [
            n for n in names if field in {f.name for f in dataclasses.fields(
                get_algorithm(n).config_cls)}]
        if scope and targets[0] not in sets:
            raise StudyError(f"--set {text}: {scope} is not among --algos {names}")
        if not targets:
            raise StudyError(f"--set {text}: none of {names} has a field {field!r}")
        for n in targets:
            sets[n][field] = value
    entries = tuple(build_entry(n, None, tuple(own[n]), sets[n],
                                f"--algos {n}") for n in names)
    return check_study(Study((DatasetSpec(None, dataset, env, stochastic),), entries,
                             tuple(seeds), risk, steps, tuple(common), tuple(run.items())))


def check_study(study: Study) -> Study:
    """Names unique and path-safe, seeds valid, risk and run fields valid."""
    src = study.source
    if not study.datasets:
        raise StudyError(f"{src}: no datasets")
    if not study.entries:
        raise StudyError(f"{src}: no algorithms")
    if not study.seeds:
        raise StudyError(f"{src}: no seeds")
    for kind, names in (("dataset name", [d.name for d in study.datasets]),
                        ("algorithm label", [e.label for e in study.entries]),
                        ("seed", list(study.seeds))):
        repeated = sorted({str(n) for n in names if names.count(n) > 1})
        if repeated:
            raise StudyError(f"{src}: the {kind}s' list repeats {repeated}"
                             + ("; give each entry its own label" if kind.startswith("alg")
                                else ""))
    for name in [d.name for d in study.datasets if d.name] + [e.label for e in study.entries]:
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._+-]*", name):
            raise StudyError(f"{src}: {name!r} is not a usable folder name (letters, digits, "
                             ". _ + -)")
    for seed in study.seeds:
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < SEED_LIMIT:
            raise StudyError(f"{src}: seeds must be integers in [0, 2**32), got {seed!r}")
    if study.steps is not None and (not isinstance(study.steps, int) or study.steps < 1):
        raise StudyError(f"{src}: steps must be a positive integer, got {study.steps!r}")
    try:
        RiskMeasure.parse(study.risk)
        RunArgs(**dict(study.run)).validate()
    except (ValueError, TypeError) as err:
        raise StudyError(f"{src}: {err}") from None
    return study


def load_study(path: str | Path) -> Study:
    """Read and check a study file (TOML by its .toml suffix, else JSON)."""
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise StudyError(f"--study {src}: no such file")
    try:
        text = path.read_text()
        raw = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise StudyError(f"{src}: not valid {'TOML' if path.suffix == '.toml' else 'JSON'}: "
                         f"{err}") from None
    raw = _table(raw, src)
    _unknown(raw, _TOP_KEYS, src)
    run = {}
    for key, value in _table(raw.get("run", {}), f"{src}: [run]").items():
        where = f"{src}: [run] {key}"
        field = key.replace("-", "_")
        if field in _RUN_FIELDS_NOT_SET:
            raise StudyError(f"{where}: set by the study itself, not under [run]")
        run[field] = coerce_field(RunArgs, field, value, where)
    datasets = []
    for where, item in _items(raw, "datasets", _DATASET_KEYS, src):
        for key in ("name", "path"):
            if not isinstance(item.get(key), str) or not item[key]:
                raise StudyError(f"{where}: needs {key} = \"...\"")
        where = f"{src}: dataset {item['name']!r}"
        paper = []
        for label, pair in _table(item.get("paper", {}), f"{where}: paper").items():
            if not (isinstance(pair, list) and len(pair) == 2
                    and all(isinstance(v, int | float) for v in pair)):
                raise StudyError(f"{where}: paper.{label} must be [mean, worst-0.1]")
            paper.append((label, (float(pair[0]), float(pair[1]))))
        for key in ("env", "stochastic"):
            if key in item and not isinstance(item[key], str):
                raise StudyError(f"{where}: {key} must be a string")
        datasets.append(DatasetSpec(item["name"], _expand(item["path"]), item.get("env"),
                                    item.get("stochastic"), tuple(paper)))
    common = _strings(raw.get("preset", []), f"{src}: preset")
    entries = []
    for where, item in _items(raw, "algos", _ENTRY_KEYS, src):
        if not isinstance(item.get("algo"), str):
            raise StudyError(f"{where}: needs algo = \"...\"")
        label = item.get("label")
        if label is not None and not isinstance(label, str):
            raise StudyError(f"{where}: label must be a string")
        where = f"{where} ({label or item['algo']})"
        entry = build_entry(item["algo"], label, common + _strings(
            item.get("preset", []), f"{where}: preset"), _table(item.get("set", {}),
                                                                f"{where}: set"), where)
        only = _strings(item.get("datasets", []), f"{where}: datasets")
        names = [d.name for d in datasets]
        if "datasets" in item and not only:
            raise StudyError(f"{where}: datasets is empty; list some of {names}")
        unknown = sorted(set(only) - set(names))
        if unknown:
            raise StudyError(f"{where}: datasets {unknown} are not among the study's {names}")
        entries.append(dataclasses.replace(entry, datasets=only))
    seeds = raw.get("seeds", [0, 1, 2])
    if not isinstance(seeds, list):
        raise StudyError(f"{src}: seeds must be a list of integers")
    for key, kind in (("risk", str), ("vmap_seeds", bool)):
        if key in raw and not isinstance(raw[key], kind):
            raise StudyError(f"{src}: {key} must be a {kind.__name__}")
    study = Study(tuple(datasets), tuple(entries), tuple(seeds), raw.get("risk", "cvar:0.1"),
                  raw.get("steps"), common, tuple(run.items()), raw.get("vmap_seeds", True),
                  source=src)
    return check_study(study)


def entry_presets(entry: Entry, dataset: DatasetSpec) -> tuple[str, ...]:
    """The entry's presets for `dataset`, `{dataset}` replaced by its name."""
    if any("{dataset}" in p for p in entry.preset) and dataset.name is None:
        raise StudyError(f"{entry.label}: a preset naming {{dataset}} needs a study file's "
                         "named dataset")
    return tuple(p.replace("{dataset}", dataset.name or "") for p in entry.preset)
