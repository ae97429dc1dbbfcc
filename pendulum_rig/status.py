"""The one status type of every solver outcome in pendulum-mhe.

Every solve -- the joint identification fit (IPOPT or the condensed
Gauss-Newton iteration), an MHE window, the full-log smoother, a Kalman
filter -- ends in a :class:`Status`. Its :class:`Outcome` is one of a few
readable messages (as diffrax's ``RESULTS``); the solver's own name for it
(IPOPT's ``return_status`` such as ``Maximum_Iterations_Exceeded``) is kept in
``detail`` so that nothing the solver said is lost. ``str(status)`` is the one
line written in the status column of estimate.csv and in calibration.json.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

__all__ = ["Outcome", "Status"]


class Outcome(enum.Enum):
    """What became of a solve; each value is a readable message."""

    SUCCESS = "converged"
    ACCEPTABLE = "converged to the acceptable tolerance"
    MAX_ITERATIONS = "the iteration limit was reached"
    LINE_SEARCH_FAILED = "the line search found no descent"
    INFEASIBLE = "the constraints could not be satisfied"
    INVALID_NUMBER = "a non-finite number appeared"
    DIVERGED = "the estimate became non-finite"
    INTERRUPTED = "interrupted by the user"
    NOT_RUN = "not run"
    FAILED = "the solver failed"

    @property
    def success(self) -> bool:
        """True for an outcome whose result is usable as it stands."""
        return self in (Outcome.SUCCESS, Outcome.ACCEPTABLE)


# IPOPT's and CasADi's own status names, and those of our iterations, mapped to an outcome.
_SOLVER_NAMES = {
    "Solve_Succeeded": Outcome.SUCCESS,
    "converged": Outcome.SUCCESS,
    "Solved_To_Acceptable_Level": Outcome.ACCEPTABLE,
    "Maximum_Iterations_Exceeded": Outcome.MAX_ITERATIONS,
    "Maximum_CpuTime_Exceeded": Outcome.MAX_ITERATIONS,
    "Maximum_WallTime_Exceeded": Outcome.MAX_ITERATIONS,
    "Line_Search_Failed": Outcome.LINE_SEARCH_FAILED,
    "Restoration_Failed": Outcome.LINE_SEARCH_FAILED,
    "Infeasible_Problem_Detected": Outcome.INFEASIBLE,
    "Search_Direction_Becomes_Too_Small": Outcome.LINE_SEARCH_FAILED,
    "Invalid_Number_Detected": Outcome.INVALID_NUMBER,
    "Diverging_Iterates": Outcome.DIVERGED,
    "User_Requested_Stop": Outcome.INTERRUPTED,
    "not run": Outcome.NOT_RUN,
}


@dataclass(frozen=True)
class Status:
    """How one solve ended.

    Parameters
    ----------
    outcome : Outcome
        What became of it, a readable message.
    solver : str
        Which solver (``"IPOPT"``, ``"Gauss-Newton"``, ``"ekf"``, ...).
    detail : str
        The solver's own status name or a one-line explanation (``""``: none).
    fallback : bool
        The result comes from the fallback solver after the first one failed.

    Examples
    --------
    >>> s = Status.from_solver("Maximum_Iterations_Exceeded", solver="IPOPT")
    >>> s.outcome.value, s.success, str(s)
    ('the iteration limit was reached', False, 'Maximum_Iterations_Exceeded')
    """

    outcome: Outcome
    solver: str = ""
    detail: str = ""
    fallback: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.outcome, Outcome):
            raise TypeError(f"Status.outcome: expected an Outcome, found {self.outcome!r}")

    @classmethod
    def from_solver(cls, name: str, *, solver: str = "", fallback: bool = False) -> "Status":
        """The status a solver reported by name (IPOPT's ``return_status`` or ours).

        A name that starts with a known one (``"Maximum_Iterations_Exceeded (stage
        cap 40)"``) maps to its outcome; any other name is :attr:`Outcome.FAILED`
        with the name kept as the detail.
        """
        name = str(name)
        key = name.split(" (", 1)[0].strip()
        outcome = _SOLVER_NAMES.get(key, Outcome.FAILED)
        return cls(outcome, solver=solver, detail=name, fallback=fallback)

    @property
    def success(self) -> bool:
        """True when the result is usable (converged, possibly to the acceptable level)."""
        return self.outcome.success

    @property
    def message(self) -> str:
        """A readable sentence: the outcome, the solver and its own words."""
        who = f"{self.solver}: " if self.solver else ""
        said = f" ({self.detail})" if self.detail and self.detail != self.outcome.value else ""
        via = " after a fallback" if self.fallback else ""
        return f"{who}{self.outcome.value}{said}{via}"

    def __str__(self) -> str:
        # the solver's own name where there is one: what estimate.csv and calibration.json carry
        return self.detail or self.outcome.value
