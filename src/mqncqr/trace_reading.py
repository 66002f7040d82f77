"""Reading a compiled update's HLO and a profiler trace of it (`scripts/trace_update.py`).

Which pass of `mqn_cqr.update` an op belongs to (its named scopes), the FLOP of the matmuls
fused into an op, and how many ops were doing work at once: the pieces with which the trace
of `mqncqr bench`'s program is summed per pass (docs/performance.md#where-the-time-goes).
"""

from __future__ import annotations

import collections
import math
import re

# the named scopes of `mqn_cqr.update`'s passes; an op in none of them is `other`
PASSES = ("td_target", "prediction", "penalty", "actor_risk", "diagnostics")

# events that span other ops or a wait rather than work of their own: a split program's loops
# run their bodies inside the loop's event, and its collectives wait for the other devices
NOT_WORK = re.compile(r"^(while|conditional|call)\.|^(Rendezvous|Wait)\b|^(all-reduce|"
                      r"collective-permute|all-gather|reduce-scatter)")


def instructions(hlo: str) -> dict:
    """op name -> (its HLO line, the body of the computation it calls or '')."""
    bodies = {m.group(1): m.group(2) for m in
              re.finditer(r"^%([\w.\-]+) [^\n]*\{\n(.*?)^\}", hlo, re.M | re.S)}
    out = {}
    for m in re.finditer(r"^\s*(?:ROOT )?%([\w.\-]+) = .*$", hlo, re.M):
        calls = re.search(r"calls=%([\w.\-]+)", m.group(0))
        out[m.group(1)] = (m.group(0), bodies.get(calls.group(1), "") if calls else "")
    return out


def f32_shapes(hlo: str) -> dict:
    """op name -> the dimensions of its f32 result."""
    return {m.group(1): [int(d) for d in m.group(2).split(",") if d] for m in
            re.finditer(r"^\s*(?:ROOT )?%([\w.\-]+) = f32\[([\d,]*)\]", hlo, re.M)}


def dot_flops(text: str, shapes: dict) -> float:
    """2 x output size x contracted size of every f32 dot in `text` (shapes: `f32_shapes`)."""
    flops = 0.0
    for line in text.splitlines():
        m = re.search(r"= f32\[([\d,]*)\]\S* dot\(%([\w.\-]+)", line)
        contracting = re.search(r"lhs_contracting_dims=\{([\d,]*)\}", line)
        if not m or not contracting:
            continue
        lhs = shapes.get(m.group(2), [])
        k = math.prod(lhs[int(d)] for d in contracting.group(1).split(",") if d and lhs)
        flops += 2 * math.prod(int(d) for d in m.group(1).split(",") if d) * k
    return flops


def pass_of(op_name: str) -> tuple[str, str]:
    """(pass, direction) of an op's name: the first of `PASSES` among its scopes, else
    `other`; backward when it comes from a transpose."""
    scope = next((p for p in PASSES if re.search(rf"\b{p}\b", op_name)), "other")
    return scope, "backward" if "transpose(" in op_name else "forward"


def concurrency(spans: list[tuple[int, int]]) -> dict:
    """Of the time between the first op's start and the last op's end, the fraction during
    which 0, 1, 2, ... ops were running (spans: (start_ns, end_ns) of every op, any thread)."""
    edges = sorted([(start, 1) for start, _ in spans] + [(end, -1) for _, end in spans])
    share, running = collections.Counter(), 0
    for (t, step), (t_next, _) in zip(edges[:-1], edges[1:], strict=True):
        running += step
        if t_next > t:
            share[running] += t_next - t
    total = sum(share.values()) or 1
    return {str(n): share[n] / total for n in sorted(share)}
