"""Paired A/B of one config field (or the case's `batch_devices`) on a `mqncqr bench` case.

A shared machine's timings move between runs by more than most changes, so two bench runs
cannot tell them apart (docs/performance.md#measuring-a-change). This compiles the case
once per value of the field, then alternates their calls (value A, value B, value A, ...)
on the same data and keys (`bench.paired_ms`), so that the machine's slow and fast moments
fall on every value alike, and reports the median call of each.

    python scripts/bench_ab.py --case mqn-cqr-cql --field execution --values plain cpu \\
        --calls 8 --json docs/results/ab_execution_mqn_cqr_cql.json
    python scripts/bench_ab.py --case mqn-cqr-paper --field batch_devices --values 1 2

A field `module.NAME` is a constant of `mqncqr.module` instead, set while its value's program
is traced and compiled (`--patch module.NAME=VALUE` sets one for every value's program):

    python scripts/bench_ab.py --case mqn-cqr-paper-8dev --field fast.reads.BLOCK_MIN_ROWS \
        --values 512 256 --patch fast.reads.BLOCK_MIN_ELEMENTS=1
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib
import json

import jax

from mqncqr import bench
from mqncqr.io import write_json_atomic
from mqncqr.train import make_train_chunk


def _parse(value: str):
    return json.loads(value) if value.lower() not in ("true", "false") else value == "true"


def program(case: bench.Case):
    """A case's compiled chunk of updates and its arguments, as `mqncqr bench` runs it:
    (compiled, args, updates per call; seed-updates for a vmapped case)."""
    algo, config, state, data = bench.setup(case)
    seeds = case.seeds if case.seeds > 1 else None
    key = jax.random.split(jax.random.PRNGKey(1), seeds) if seeds else jax.random.PRNGKey(1)
    args, split = (state, data, key), ()
    if getattr(case, "batch_devices", 1) > 1:  # imported here: commit_ab.py runs older trees
        from mqncqr.train import batch_mesh, replicated

        split = (batch_mesh(case.batch_devices, config.batch_size),)
        args = (*replicated((state, data), split[0]), key)
    options = {}
    with contextlib.suppress(ImportError):  # older trees lack it (commit_ab.py)
        from mqncqr.train import compiler_options

        options = compiler_options(algo, config, getattr(case, "batch_devices", 1),
                                   data.obs.shape[-1], data.actions.shape[-1])
    chunk = make_train_chunk(algo, config, case.scan_steps, seeds, *split,
                             **({"options": options} if options else {}))
    return chunk.lower(*args).compile(), args, case.scan_steps * case.seeds


def paired_updates(arms: dict, calls: int) -> dict:
    """Paired timings of several programs of bench cases (`bench.paired_ms`), each with its
    updates (or seed-updates) per second. `arms` maps a label to (case, a context manager
    inside which that arm's program is traced and compiled)."""
    programs, steps = {}, {}
    for label, (case, context) in arms.items():
        with context:
            fn, args, steps[label] = program(case)
        programs[label] = (fn, args)
    timings = bench.paired_ms(programs, calls)
    for label, timing in timings.items():
        timing["updates_per_s"] = steps[label] / timing["median_ms"] * 1e3
    return timings


@contextlib.contextmanager
def constants(patches: dict):
    """mqncqr's module constants ({"module.NAME": value}) set inside, restored after."""
    saved = []
    try:
        for dotted, value in patches.items():
            module_name, _, name = dotted.rpartition(".")
            module = importlib.import_module(f"mqncqr.{module_name}")
            if not hasattr(module, name):
                raise SystemExit(f"mqncqr.{module_name} has no constant {name}")
            saved.append((module, name, getattr(module, name)))
            setattr(module, name, value)
        yield
    finally:
        for module, name, value in reversed(saved):
            setattr(module, name, value)


def run(case_name: str, field: str, values: list, calls: int, patches: dict | None = None
        ) -> dict:
    case = bench.CASES[case_name]
    from mqncqr.train import request_cpu_devices  # here: older trees lack it (commit_ab.py)

    arms = {}
    request_cpu_devices(max(values) if field == "batch_devices" else case.batch_devices)
    for value in values:
        patched, arm = dict(patches or {}), case
        if "." in field:  # a module constant, set while this value's program is compiled
            patched[field] = value
        elif field == "batch_devices":
            arm = dataclasses.replace(case, batch_devices=value)
        else:
            arm = dataclasses.replace(case, overrides=case.overrides + ((field, value),))
        arms[str(value)] = (arm, constants(patched))
    timings = paired_updates(arms, calls)
    for value, timing in timings.items():
        print(f"{case_name} {field}={value}: {timing['updates_per_s']:.3f} updates/s "
              f"(median of {calls} calls)", flush=True)
    return {"case": case_name, "field": field, "values": values, "calls": calls,
            "patches": patches or {}, "timings": timings, "machine": bench.machine()}


def parse_patches(parser, items: list) -> dict:
    """--patch's MODULE.NAME=JSON items -> {"module.NAME": value}, or the parser's error."""
    patches = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or "." not in name:
            parser.error(f"--patch takes MODULE.NAME=VALUE, got {item!r}")
        patches[name] = _parse(value)
    return patches


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", required=True, choices=list(bench.CASES))
    parser.add_argument("--field", required=True, help="a field of the case's config, "
                        "batch_devices, or a module constant (fast.reads.BLOCK_MIN_ROWS)")
    parser.add_argument("--patch", nargs="*", default=[], metavar="MODULE.NAME=JSON",
                        help="module constants set for every value's program")
    parser.add_argument("--values", required=True, nargs="+", type=_parse,
                        help="values to compare (JSON: 1, 8, \"bfloat16\", true)")
    parser.add_argument("--calls", type=int, default=8, help="timed calls per value")
    parser.add_argument("--json", help="write the timings here")
    args = parser.parse_args()
    result = run(args.case, args.field, args.values, args.calls, parse_patches(parser, args.patch))
    if args.json:
        write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
