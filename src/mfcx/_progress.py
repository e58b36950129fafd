"""Progress display and run logs for solves and kernel fits (front-end only: numerics never import this).

:class:`Progress` receives the solver's per-iteration records. On a terminal it shows a live line (rich): the
outer iteration, the three criteria against the tolerance, elapsed time and an estimate of the time left; off a
terminal (a pipe, a batch job) it prints one plain line per iteration instead. ``quiet`` shows nothing,
``verbose`` also reports compile time and every checkpoint write. Whatever is shown, every record also goes to
the plain log file of the run directory (``log.txt``), line by line with a timestamp, so a killed job's log
holds every finished iteration.

The time left is estimated from the recent convergence rate of the largest criterion relative to the
tolerance (a straight line in log scale over the last iterations of the current stage: since the last refit of
the expansion or switch of the outer loop), capped by the iteration budget; it is shown as "?" while the criteria
are not decreasing.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import TextIO

CRITERIA = (("primal_grad_norm", "primal"), ("dual_residual", "dual"), ("mfc_grad_norm", "mfc"))


def estimate_remaining(
    history: list[dict], tol: float, budget: int, window: int = 6, keys: tuple[str, ...] | None = None
) -> float | None:
    """Outer iterations still needed, from the log-linear trend of max criterion / tol; None when not decreasing.

    ``keys``: the criteria that decide convergence (default all three; a reuse run stops on the primal alone).
    """
    keys = keys or tuple(k for k, _ in CRITERIA)
    ratios = []
    for rec in history[-window:]:
        vals = [rec[k] for k in keys if k in rec and rec[k] is not None]
        if not vals and "grad_norm" in rec:
            vals = [rec["grad_norm"]]
        if not vals or not all(math.isfinite(x) and x > 0 for x in vals):
            return None
        ratios.append(math.log(max(vals) / tol))
    if len(ratios) < 3:
        return None
    n = len(ratios)
    xm = (n - 1) / 2
    ym = sum(ratios) / n
    slope = sum((i - xm) * (y - ym) for i, y in enumerate(ratios)) / sum((i - xm) ** 2 for i in range(n))
    if ratios[-1] <= 0:
        return 0.0
    if slope >= 0:
        return None
    return min(ratios[-1] / -slope, float(budget))


def current_stage(history: list[dict]) -> list[dict]:
    """The records of the last one's stage (its ``expansion_stage`` and ``outer_stage``): a refit of the expansion
    or the outer loop's switch makes the criteria jump, so a trend over the records before it said 0:12, 0:38, 1:05
    left at quad-1k's three updates after its refit, which converged in 11."""
    if not history:
        return history
    stage = lambda rec: (rec.get("expansion_stage"), rec.get("outer_stage"))  # noqa: E731
    last = stage(history[-1])
    start = len(history)
    while start > 0 and stage(history[start - 1]) == last:
        start -= 1
    return history[start:]


def _fmt_time(s: float | None) -> str:
    if s is None or not math.isfinite(s):
        return "?"
    s = round(s)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def _criterion(value: float | None) -> str:
    """A criterion as the plain line shows it; "-" where the iteration did not measure it (a reuse's MFC)."""
    return "-" if value is None else f"{value:.3e}"


def describe_record(rec: dict) -> str:
    """One plain line for an iteration record (primal-dual, reuse or coupled)."""
    if "primal_grad_norm" in rec:
        line = (
            f"iter {rec['iteration']:4d}  primal {rec['primal_grad_norm']:.3e}  dual {rec['dual_residual']:.3e}  "
            f"mfc {_criterion(rec['mfc_grad_norm'])}  worst agent {rec['worst_agent_grad_norm']:.2e}  "
            f"J_r {rec['objective_Jr']:.6g}"
        )
        if rec.get("unconverged_agents") is not None:
            line += f"  unconverged {rec['unconverged_agents']}"
        if rec.get("nonfinite_agents"):
            line += f"  NON-FINITE {rec['nonfinite_agents']}"
        return line
    if "grad_norm" in rec:
        return f"iter {rec['iteration']:5d}  grad {rec['grad_norm']:.3e}  J {rec['objective']:.6g}"
    if "loss" in rec:
        return f"fit iteration {rec['iteration']:6d}  loss {rec['loss']:.4e}"
    return "  ".join(f"{k} {v}" for k, v in rec.items())


class RunLog:
    """The plain, append-only log of a run directory: one timestamped line per event, flushed at once.

    Lines written before the run directory exists (it is created once the config is validated and the problem
    built) are kept and written first when it does.
    """

    def __init__(self, path: str | Path | None) -> None:
        self.path = None if path is None else Path(path)
        self._fh: TextIO | None = None
        self._pending: list[str] = []

    def write(self, msg: str) -> None:
        if self.path is None:
            return
        self._pending.append(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {msg}\n")
        if self._fh is None and self.path.parent.is_dir():
            self._fh = open(self.path, "a", encoding="utf-8")
        if self._fh is not None:
            self._fh.writelines(self._pending)
            self._fh.flush()
            self._pending.clear()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


class Progress:
    """Live progress of an iterative solve; call it with each iteration record.

    Args:
        total: the iteration budget (max outer iterations).
        tol: the tolerance the criteria are compared with.
        mode: "quiet", "normal" or "verbose".
        log: the run's :class:`RunLog` (or None).
        stream: where the display goes (stderr).
        live: force the live (rich) display on or off; default: when ``stream`` is a terminal.
        criteria: the record keys that decide convergence, for the time-left estimate (default: all three).
    """

    def __init__(
        self,
        total: int,
        tol: float,
        *,
        mode: str = "normal",
        log: RunLog | None = None,
        stream: TextIO | None = None,
        live: bool | None = None,
        label: str = "solve",
        criteria: tuple[str, ...] | None = None,
    ) -> None:
        if mode not in ("quiet", "normal", "verbose"):
            raise ValueError(f"progress: expected quiet, normal or verbose, got {mode!r}")
        self.total, self.tol, self.mode, self.log, self.label = total, tol, mode, log, label
        self.criteria = criteria
        self.stream = sys.stderr if stream is None else stream
        self.history: list[dict] = []
        self.t0 = time.perf_counter()
        use_live = (self.stream.isatty() if live is None else live) and mode != "quiet"
        self._rich = None
        if use_live:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
            from rich.progress import Progress as RichProgress

            self._rich = RichProgress(
                TextColumn(f"[bold]{label}[/]"),
                MofNCompleteColumn(),
                BarColumn(bar_width=20),
                TextColumn("{task.fields[crit]}"),
                TimeElapsedColumn(),
                TextColumn("left ~{task.fields[eta]}"),
                console=Console(file=self.stream),
                transient=False,
            )
            self._task = self._rich.add_task(label, total=total, crit="", eta="?")
            self._rich.start()

    def note(self, msg: str, *, verbose_only: bool = False) -> None:
        """A message: always logged; shown unless quiet (or unless not verbose, for ``verbose_only``)."""
        if self.log is not None:
            self.log.write(msg)
        if self.mode == "quiet" or (verbose_only and self.mode != "verbose"):
            return
        if self._rich is not None:
            self._rich.console.print(msg)
        else:
            print(msg, file=self.stream, flush=True)

    def eta_seconds(self) -> float | None:
        if self.history and "loss" in self.history[-1]:  # a fit: a fixed number of iterations
            done = self.history[-1]["iteration"]
            return (time.perf_counter() - self.t0) / max(done, 1) * (self.total - done)
        remaining = estimate_remaining(
            current_stage(self.history), self.tol, self.total - len(self.history), keys=self.criteria
        )
        if remaining is None or not self.history:
            return None
        per_iter = self.history[-1].get("wall_time_s", time.perf_counter() - self.t0) / len(self.history)
        return remaining * per_iter

    def __call__(self, rec: dict) -> None:
        self.history.append(rec)
        line = describe_record(rec)
        elapsed = time.perf_counter() - self.t0
        eta = _fmt_time(self.eta_seconds())
        if self.log is not None:
            self.log.write(f"{line}  elapsed {elapsed:.1f} s  left ~{eta}")
        if self.mode == "quiet":
            return
        if self._rich is not None:
            crit = "  ".join(f"{name} {rec[k]:.2e}" for k, name in CRITERIA if k in rec and rec[k] is not None) or (
                f"grad {rec['grad_norm']:.2e}" if "grad_norm" in rec else ""
            )
            self._rich.update(self._task, completed=rec["iteration"], crit=f"{crit}  (tol {self.tol:g})", eta=eta)
            if self.mode == "verbose":
                self._rich.console.print(line)
        else:
            print(f"  {line}  {elapsed:7.1f} s  left ~{eta}", file=self.stream, flush=True)

    def close(self) -> None:
        if self._rich is not None:
            self._rich.stop()
            self._rich = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
