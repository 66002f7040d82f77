"""Where the time of the *fused* update goes: a profiler trace of `mqncqr bench`'s program.

Inside the fused update XLA runs independent passes side by side on the cores, so passes
compiled alone would not add up to the whole. This script traces the very program
`mqncqr bench` times (K updates in one `lax.scan`) with
`jax.profiler` and reads the trace back (`jax.profiler.ProfileData`, `mqncqr.trace_reading`):

* the time of every executed XLA op, summed per pass of the update (the named scopes
  `td_target`, `prediction`, `penalty`, `actor_risk`, `diagnostics` in `mqn_cqr.update`;
  `other` is the rest: optimisers, sampling, losses) and per direction (forward, or
  backward when the op comes from a transpose);
* how many ops were in flight on average (summed op time / wall time): about 1 means the
  ops ran one after the other. An op's time is its span on the thread that ran it; a
  matmul fusion may use both cores inside that span, so this is not a core count;
* the ops that took the most time, how many times each ran per update (its loops: blocks x
  visited fractions) and for how long per run, with the FLOP of the matmuls XLA fused into
  them (counted once per run). The profiler adds a fixed cost to every op, so a small op's
  time is inflated: judge a change that removes such ops by a paired A/B
  (`scripts/bench_ab.py`), not by this sum (docs/performance.md).

* the share of the traced time during which 0, 1, 2, ... ops were doing work at once, over
  all threads (a -Ndev case runs each device's program beside the others'; loops that
  contain other ops and the collectives' waits are not counted as work).

    python scripts/trace_update.py --case mqn-cqr-paper --json docs/results/trace_mqn_cqr_paper.json
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import glob
import re
import tempfile
import time

import jax
from bench_ab import constants, parse_patches

from mqncqr import bench
from mqncqr.io import write_json_atomic
from mqncqr.trace_reading import (
    NOT_WORK,
    concurrency,
    dot_flops,
    f32_shapes,
    instructions,
    pass_of,
)
from mqncqr.train import (
    batch_mesh,
    compiler_options,
    make_train_chunk,
    replicated,
    request_cpu_devices,
)


def trace(case_name: str, calls: int = 3, top: int = 25) -> dict:
    case = bench.CASES[case_name]
    if case.seeds > 1:
        raise ValueError(f"{case_name}: trace a single-seed case")
    request_cpu_devices(case.batch_devices)
    algo, config, state, data = bench.setup(case)
    mesh = batch_mesh(case.batch_devices, config.batch_size)
    state, data = replicated((state, data), mesh)
    chunk = make_train_chunk(algo, config, case.scan_steps, None, mesh,
                             compiler_options(algo, config, case.batch_devices,
                                              data.obs.shape[-1], data.actions.shape[-1]))
    key = jax.random.PRNGKey(1)
    hlo = chunk.lower(state, data, key).compile().as_text()
    state, metrics = chunk(state, data, key)  # warm-up
    jax.block_until_ready(metrics)
    with tempfile.TemporaryDirectory() as folder:
        with jax.profiler.trace(folder):
            start = time.perf_counter()
            for i in range(calls):
                state, metrics = chunk(state, data, jax.random.fold_in(key, i))
            jax.block_until_ready(metrics)
            wall = time.perf_counter() - start
        path = glob.glob(f"{folder}/**/*.xplane.pb", recursive=True)[0]
        profile = jax.profiler.ProfileData.from_file(path)
        per_op, runs, spans, threads = collections.Counter(), collections.Counter(), [], set()
        for plane in profile.planes:
            for line in plane.lines:
                if "XLAEigen" not in line.name and "PjRtCpuClient" not in line.name:
                    continue  # XLA's worker threads only
                for event in line.events:
                    if not event.name.startswith(("ThunkExecutor", "end:", "Threadpool",
                                                  "SlinkyThreadPool")):
                        per_op[event.name] += event.duration_ns
                        runs[event.name] += 1
                        if not NOT_WORK.search(event.name):
                            spans.append((event.start_ns, event.start_ns + event.duration_ns))
                            threads.add(line.name)
    updates = calls * case.scan_steps
    by_op, shapes = instructions(hlo), f32_shapes(hlo)
    groups = collections.Counter()
    ops = []
    for name, ns in per_op.most_common():
        line, body = by_op.get(name, ("", ""))
        op_name = re.search(r'op_name="([^"]+)"', line)
        op_name = re.sub(r"jit\([^)]*\)/", "", op_name.group(1)) if op_name else "?"
        ms = ns / updates / 1e6
        groups["/".join(pass_of(op_name))] += ms
        # runs per update relate an op to the loops it sits in (blocks x visited fractions);
        # the time per run of a small op is inflated by the profiler's own cost per op
        ops.append({"op": name, "ms_per_update": ms, "runs_per_update": runs[name] / updates,
                    "us_per_run": ns / runs[name] / 1e3, "op_name": op_name,
                    "fused_matmul_gflop_once": dot_flops(body or line, shapes) / 1e9})
    in_flight = sum(per_op.values()) / 1e9 / wall
    return {"case": case_name, "batch_devices": case.batch_devices,
            "config": dataclasses.asdict(config), "updates": updates,
            "wall_ms_per_update": wall / updates * 1e3,
            "op_ms_per_update": sum(groups.values()),
            "ops_in_flight_on_average": in_flight,
            # the share of the traced span with 0, 1, 2, ... ops doing work (NOT_WORK left
            # out), and on how many threads such ops ran
            "ops_running_share": concurrency(spans), "op_threads": len(threads),
            "by_pass_ms_per_update": dict(sorted(groups.items(), key=lambda kv: -kv[1])),
            "top_ops": ops[:top], "machine": bench.machine()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", default="mqn-cqr-cql", choices=list(bench.CASES))
    parser.add_argument("--calls", type=int, default=3, help="traced calls of the program")
    parser.add_argument("--top", type=int, default=25, help="ops listed")
    parser.add_argument("--json", help="write the trace summary here")
    parser.add_argument("--patch", nargs="*", default=[], metavar="MODULE.NAME=JSON",
                        help="module constants set while the program is traced "
                        "(fast.reads.BLOCK_MIN_ROWS=1)")
    args = parser.parse_args()
    patches = parse_patches(parser, args.patch)
    with constants(patches):
        result = trace(args.case, args.calls, args.top)
    result["patches"] = patches
    print(f"{args.case}: {result['wall_ms_per_update']:.0f} ms per update (wall), "
          f"{result['op_ms_per_update']:.0f} ms of op time, "
          f"{result['ops_in_flight_on_average']:.2f} ops in flight on average, on "
          f"{result['op_threads']} threads")
    print("  share of the time with N ops running: " + ", ".join(
        f"{n}: {share:.0%}" for n, share in result["ops_running_share"].items()))
    for group, ms in result["by_pass_ms_per_update"].items():
        print(f"  {group:24s} {ms:7.1f} ms  {100 * ms / result['op_ms_per_update']:5.1f}%")
    print("top ops (time per update, runs per update, time per run; fused matmul GFLOP "
          "counted once per run):")
    for op in result["top_ops"]:
        once = op["fused_matmul_gflop_once"]
        gflop = f"{once:5.2f} GF" if once else " " * 8
        print(f"  {op['ms_per_update']:7.2f} ms {op['runs_per_update']:6.1f} x "
              f"{op['us_per_run']:7.0f} us {gflop} {op['op']:28s} {op['op_name'][:80]}")
    if args.json:
        write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
