"""THE host-side driver loop of every iterative solver (primal-dual, reuse, coupled), and why a solve stopped.

An algorithm supplies ``step(state, iteration) -> Outcome``: one iteration's record (a dict of plain numbers),
the next state, a numerical-fault report (or None) and whether it has converged. The driver owns everything
around it, identically for every algorithm: the iteration count and budget, the history, the wall-clock times,
the callback, dropping a faulty step, graceful stops, and checkpoints (written after every ``checkpoint.every``-th
iteration, at the budget's end and when stopping early).
"""

from __future__ import annotations

import enum
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple


class RESULTS(enum.StrEnum):
    """Why a solve stopped. Members compare equal to their values (``RESULTS.converged == "tolerance"``)."""

    converged = "tolerance"
    max_outer = "max_outer"
    max_iterations = "max_iterations"
    interrupted = "interrupted"
    nonfinite = "nonfinite"
    stalled = "stalled"

    @property
    def message(self) -> str:
        return {
            "tolerance": "converged: every stopping criterion is below the tolerance",
            "max_outer": "stopped at the outer-iteration budget (solver.max_outer) before converging",
            "max_iterations": "stopped at the iteration budget before converging",
            "interrupted": "stopped on request (a signal or should_stop) after a checkpoint",
            "nonfinite": "stopped at a numerical fault; the last good iterate is returned",
            "stalled": "stopped: the agents still above the tolerance have stopped improving (solver.stall)",
        }[self.value]


class Outcome(NamedTuple):
    """One iteration, as the algorithm reports it to the driver."""

    record: dict  # plain numbers; the driver adds "iteration" and "wall_time_s"
    state: Any  # the state after the iteration (discarded on a fault)
    fault: str | None = None  # the numerical-fault report, or None
    converged: bool = False
    stalled: bool = False  # no progress left to make (the algorithm says when): the loop stops, unconverged


@dataclass(frozen=True)
class Driven:
    """What the driver returns: the final state and how the loop ended."""

    state: Any
    history: list[dict]
    result: RESULTS
    fault: str | None
    wall_time_s: float
    checkpoint_iteration: int | None
    uncounted_s: float = 0.0  # the seconds the clock left out (``drive``'s ``uncounted``)


def drive(
    step: Callable[[Any, int], Outcome],
    state: Any,
    *,
    max_steps: int,
    exhausted: RESULTS = RESULTS.max_outer,
    history: list[dict] | None = None,
    callback: Callable[[dict], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    checkpoint=None,
    snapshot: Callable[[int, Any, list[dict]], object] | None = None,
    uncounted: Callable[[], float] | None = None,
) -> Driven:
    """Iterate ``step`` from ``state`` until it converges, faults, is stopped or reaches ``max_steps``.

    Args:
        history: the records of the iterations already done (a resume); the count and the clock go on from them.
        exhausted: the result when the budget runs out.
        checkpoint: a :class:`mfcx.Checkpointer` (``due(it)``, ``write(snapshot)``), with ``snapshot(it, state,
            history)`` making what it writes.
        uncounted: a running count of seconds the clock leaves out (the programs compiled on the way, reported
            apart as compilation): the records' and the result's wall time are the wall clock less its increase,
            and the result's ``uncounted_s`` is that increase.

    A faulty iteration is recorded (and passed to the callback) but its state is dropped: the returned state and
    the last checkpoint are the last good ones.
    """
    history = [] if history is None else [dict(h) for h in history]
    start = len(history)
    t_offset = history[-1]["wall_time_s"] if history else 0.0
    result, fault, last_saved = exhausted, None, start
    count = (lambda: 0.0) if uncounted is None else uncounted
    t0, u0 = time.perf_counter(), count()
    left_out = lambda: count() - u0  # noqa: E731
    for it in range(start + 1, max_steps + 1):
        out = step(state, it)
        rec = {"iteration": it, **out.record, "wall_time_s": t_offset + time.perf_counter() - t0 - left_out()}
        history.append(rec)
        if callback is not None:
            callback(rec)
        if out.fault is not None:
            result, fault = RESULTS.nonfinite, out.fault
            break
        state = out.state
        if out.converged:
            result = RESULTS.converged
            break
        if out.stalled:
            result = RESULTS.stalled
            break
        stop = should_stop is not None and should_stop()
        if checkpoint is not None and (stop or checkpoint.due(it) or it == max_steps):
            checkpoint.write(snapshot(it, state, history))
            last_saved = it
        if stop:
            result = RESULTS.interrupted
            break
    elapsed, uncounted_s = time.perf_counter() - t0, left_out()
    return Driven(
        state=state,
        history=history,
        result=result,
        fault=fault,
        wall_time_s=elapsed - uncounted_s,
        checkpoint_iteration=last_saved if checkpoint is not None else None,
        uncounted_s=uncounted_s,
    )
