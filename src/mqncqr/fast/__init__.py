"""The one seam for speed: how an update is executed, never what it computes.

An algorithm's update is written once, plainly, in its module (`algos/mqn_cqr.py`: the
quantiles of the critic, the quantile loss, the penalty, the risk). What exists only to go
faster on some hardware lives in this package, behind an :class:`ExecutionPlan` that the
config's one field `execution` names:

* `reads.py` -- reads of the critic that give the plain quantiles' numbers with fewer FLOP
  or less memory traffic (by fraction, through a window, in blocks of the batch);
* `blocks.py` -- a loss summed over states, with its gradient computed block by block, and
  the split of a batch over CPU devices;
* `mqn_cqr.py` -- MQN-CQR's critic loss and actor risk assembled from those reads;
* `cost.py` -- FLOP counts of an update (`mqncqr bench`, `--batch-devices auto`);
* `cpu.py` -- how many CPU devices a minibatch is split across, and XLA compile options,
  where each was measured to pay (the registry names them per algorithm).

Every plan gives the plain update's values and gradients to float rounding
(tests/test_fast_equals_plain.py). `auto` takes the fast plan on a CPU, where each piece won
its A/B, and the plain one elsewhere, where none has been measured to win
(docs/performance.md).
"""

from __future__ import annotations

import dataclasses

import jax


@dataclasses.dataclass(frozen=True)
class ExecutionPlan:
    """How MQN-CQR's update is executed. The plain plan turns every shortcut off.

    penalty_by_fraction: an MQN's penalty quantile read one fraction at a time, only the
    fractions its index depends on, its gradient computed with it block by block
    (`reads.read_index_reduced`).
    penalty_in_prediction: the `paper` penalty under `count` read in the prediction's own
    pass, beside the dataset action at the same fractions.
    penalty_window: with `penalty_in_prediction`, the penalty's action evaluated only at the
    window of fractions its index needs (`reads.quantiles_and_read`).
    actor_window: a low-tail risk read through the window of fractions its weights need
    (`reads.weighted_sum`).
    penalty_batch_blocks, critic_batch_blocks: most blocks of the batch for the penalty's
    read and for the critic's other passes and the actor's risk (`reads.block_count`; 1:
    the whole batch at once).
    matmul_dtype: the critics' hidden matmuls in 'float32', or 'bfloat16' inputs with fp32
    accumulation (the one plan whose numbers differ from the plain ones: within 1% on one
    update's losses).
    """

    name: str
    penalty_by_fraction: bool = False
    penalty_in_prediction: bool = False
    penalty_window: bool = False
    actor_window: bool = False
    penalty_batch_blocks: int = 1
    critic_batch_blocks: int = 1
    matmul_dtype: str = "float32"

    @property
    def plain(self) -> bool:
        """Whether nothing here is on: the update is the plain one."""
        return self == dataclasses.replace(PLAIN, name=self.name)


PLAIN = ExecutionPlan("plain")
CPU = ExecutionPlan("cpu", penalty_by_fraction=True, penalty_in_prediction=True,
                    penalty_window=True, actor_window=True, penalty_batch_blocks=8,
                    critic_batch_blocks=8)
PLANS = {plan.name: plan for plan in (
    PLAIN, CPU, dataclasses.replace(CPU, name="cpu-bf16", matmul_dtype="bfloat16"))}
EXECUTIONS = ("auto",) + tuple(PLANS)


def execution_plan(execution: str) -> ExecutionPlan:
    """The plan a config's `execution` names; `auto`: `cpu` on JAX's CPU backend, else
    `plain`. (Read while tracing: the backend is the one the update is compiled for.)"""
    if execution == "auto":
        return CPU if jax.default_backend() == "cpu" else PLAIN
    if execution not in PLANS:
        raise ValueError(f"execution {execution!r} is not one of {EXECUTIONS}")
    return PLANS[execution]
