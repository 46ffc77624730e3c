"""Whether a QP solver's measured MPC tick fits a tick budget: a start-up warning, or None.

The figures are the closed loop of ``bench/backends.py`` (default ``MPCConfig``,
only ``solver`` changed, no pushes and unit pushes of seed 5, 300 ticks;
docs/results/backends.md, docs/qp_solvers.md), one row per solver.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MeasuredTick:
    """One solver's MPC tick, ms: the median and the 99th percentile."""

    p50_ms: float
    p99_ms: float


# The worse of the two runs (no pushes, seed 5) of docs/results/backends.md.
MEASURED_TICKS: dict[str, MeasuredTick] = {
    "active-set": MeasuredTick(1.4, 7.9),
    "piqp-persistent": MeasuredTick(7.0, 33.8),
    "osqp-persistent": MeasuredTick(6.2, 44.4),
    "osqp": MeasuredTick(19.7, 150.2),
    "piqp": MeasuredTick(8.5, 42.1),
}
# "auto" resolves to the active set in both MPC modes (mpc.AUTO_SOLVER)
MEASURED_TICKS["auto"] = MEASURED_TICKS["active-set"]


def budget_warning(solver: str, budget: float) -> str | None:
    """A warning naming the measured figure when ``solver``'s tick p99 exceeds ``budget``
    (s, > 0; e.g. the 40 ms period), else None (also for a solver not measured)."""
    tick = MEASURED_TICKS.get(solver)
    if tick is None or tick.p99_ms <= 1e3 * budget:
        return None
    return (
        f"QP solver {solver!r}: its MPC tick measured on a 2-core VM is {tick.p50_ms:g} ms "
        f"median, {tick.p99_ms:g} ms p99 (docs/results/backends.md), over the "
        f"{1e3 * budget:g} ms budget: its slowest ticks will end on the budget; 'active-set' "
        f"({MEASURED_TICKS['active-set'].p99_ms:g} ms p99) keeps it"
    )
