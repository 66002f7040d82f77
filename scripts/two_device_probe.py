"""How much can a second CPU device give? Two independent half-batch programs side by side.

Times a `mqncqr bench` case's block of updates (calls alternated, `bench.paired_ms`):
  * `whole`: the batch on one device (as `mqncqr bench` runs it);
  * `half`: half the batch on one device;
  * `two_halves`: two independent half-batch programs, one per device, dispatched together
    (no collective between them: the bound on what splitting the batch across two devices,
    `--batch-devices 2`, can give);
  * `split`: the whole batch split across the two devices in one program (`batch_devices`).

    python scripts/two_device_probe.py --case mqn-cqr-paper --calls 6 \\
        --json docs/results/two_device_probe_mqn_cqr_paper.json
"""

from __future__ import annotations

import argparse
import dataclasses

import jax

from mqncqr import bench
from mqncqr.io import write_json_atomic
from mqncqr.train import batch_mesh, make_train_chunk, replicated, request_cpu_devices


def _program(case: bench.Case, batch: int, devices: int = 1, device=None):
    case = dataclasses.replace(case, overrides=case.overrides + (("batch_size", batch),))
    algo, config, state, data = bench.setup(case)
    mesh = batch_mesh(devices, batch)
    chunk = make_train_chunk(algo, config, case.scan_steps, None, mesh)
    if device is not None:
        state, data = jax.device_put((state, data), device)
    else:
        state, data = replicated((state, data), mesh)
    return chunk, (state, data, jax.random.PRNGKey(1))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", default="mqn-cqr-paper", choices=list(bench.CASES))
    parser.add_argument("--calls", type=int, default=6)
    parser.add_argument("--json")
    args = parser.parse_args()
    request_cpu_devices(2)
    case = bench.CASES[args.case]
    batch = dict(case.overrides).get("batch_size", 256)
    whole = _program(case, batch)
    half = _program(case, batch // 2)
    split = _program(case, batch, devices=2)
    pair = [_program(case, batch // 2, device=d) for d in jax.devices()[:2]]

    def two_halves():  # both dispatched before either is awaited: they run side by side
        return [fn(*a) for fn, a in pair]

    timings = bench.paired_ms({"whole": whole, "half": half, "split": split,
                               "two_halves": (two_halves, ())}, args.calls)
    for label, timing in timings.items():
        timing["ms_per_update"] = timing["median_ms"] / case.scan_steps
        print(f"{args.case} {label}: {timing['ms_per_update']:.1f} ms per update "
              f"(median of {args.calls} calls)", flush=True)
    if args.json:
        write_json_atomic(args.json, {"case": args.case, "batch": batch, "calls": args.calls,
                                      "scan_steps": case.scan_steps, "timings": timings,
                                      "machine": bench.machine()})


if __name__ == "__main__":
    main()
