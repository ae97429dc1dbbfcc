"""The data types of the joint multiple-shooting fit (:mod:`identification.shooting`).

* :class:`ShootingOptions`: the fit's options (solver, eps schedule, iteration
  caps, tolerances, bias correction), validated;
* :class:`ParameterSpec`: how each of the nine parameters enters the fit
  (initial guess, fixed values, priors, gravity and the parameter it derives);
* :class:`TrialData`: one calibration trial prepared for the fit;
* :class:`ShootingSolution`: the raw outcome of :meth:`ShootingProblem.solve
  <identification.shooting.ShootingProblem.solve>`.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from pendulum_rig import PARAMETER_NAMES, DataError, Geometry, ModelOptions, NondimensionalParameters
from pendulum_rig.status import Outcome, Status

__all__ = ["ShootingOptions", "ParameterSpec", "TrialData", "ShootingSolution"]

_DERIVE_ORDER = ("beta", "alpha", "L", "omega_s")


@dataclass(frozen=True, kw_only=True)
class ShootingOptions:
    """Options of the joint multiple-shooting fit (keyword arguments, validated).

    Attributes
    ----------
    hessian : {"gauss-newton", "exact"}
        ``"gauss-newton"`` (default): the generalised Gauss-Newton Hessian
        ``J^T J``, by the condensed Gauss-Newton iteration (or IPOPT with
        ``solver="ipopt"``). ``"exact"``: IPOPT with the exact Hessian of the
        Lagrangian (uncompiled; ``solver`` is then ignored).
    solver : {"gauss-newton", "ipopt"}
        Algorithm of the Gauss-Newton fit: ``"gauss-newton"`` (default),
        Bock's condensed Gauss-Newton SQP (:mod:`identification._condensed`),
        whose iteration costs time linear in the samples; ``"ipopt"``, IPOPT
        on the whole NLP with the ``J^T J`` Hessian (its build and its sparse
        KKT factorisation grow faster than the data; kept for comparison).
    fallback : bool
        Hand a stage the Gauss-Newton iteration does not solve (iteration
        limit, failed line search, a non-finite evaluation) to IPOPT, from the
        stage's start (default True). IPOPT's NLP is built then, once.
    substeps : int or None
        RK4 sub-steps per sample; None (default) chooses them per rig
        (:func:`choose_substeps`: the smallest of 2, 4, 8, 16, 32 that keeps
        the step inside the slider's period and the smoothed friction's
        stiffness at the last ``eps``).
    eps_schedule : tuple of float
        Friction smoothing widths, solved in order, each warm-started from the
        previous. When a later stage does not converge (the sharpest smoothing
        can stall the fit on a long-stuck slider), the fit degrades to the last
        stage that did, says so, and the bias correction covers the larger
        smoothing; only a failed first stage is a failure.
    max_iter : int
        Iterations of the first stage (Gauss-Newton steps, or IPOPT's).
    stage_max_iter : int
        Iterations of each later, warm-started stage and of the bias refit
        (they converge in a few; one that has not by then is cycling).
    tol : float
        IPOPT tolerance (``ipopt.tol``).
    step_tol : float
        Gauss-Newton convergence: the step changes the fitted residuals by
        ``|J dV| <= step_tol`` (in units of the marker noise, so no variable
        moves by more than ``step_tol`` of its standard deviation when the
        residuals are at the noise level); default 1e-6.
    acceptable_iter, acceptable_step_tol, acceptable_constr_tol : int, float, float
        After ``acceptable_iter`` iterations of a stage (default 15), an
        iterate with ``|J dV| <= acceptable_step_tol`` (1e-2: the remaining
        step moves no variable by a hundredth of its std) and defects within
        ``acceptable_constr_tol`` (1e-6) ends it, "Solved_To_Acceptable_Level"
        (IPOPT's rule): on a 200 Hz rig with 90 s trials the last stage
        converged linearly (rate 0.87) and took 140 iterations, 113 s, to
        reach ``step_tol``, its cost unchanged after the third.
    constr_tol : float
        Gauss-Newton convergence: largest continuity defect, in units of each
        state's spread over its trial; default 1e-8.
    model : ModelOptions
        Friction form and smoothing kind. Its ``eps`` is the schedule's last
        (``eps_schedule`` is the one place the fit's eps is set: a different
        ``model.eps`` is refused rather than ignored).
    compile : bool
        Run the kernels (the RK4 sample with its Jacobians, the marker
        residuals with theirs) as compiled C (:func:`pendulum_rig.compiled.compiled`;
        10-20 times faster than CasADi's virtual machine). IPOPT's exact
        Hessian needs second derivatives and always runs uncompiled.
    ipopt : dict
        Extra IPOPT options (``{"ipopt.linear_solver": ...}``).
    bias_correction : bool
        Estimate the bias of the smoothed model by refitting it to the
        non-smooth simulator's motion at the fitted parameters
        (:meth:`ShootingProblem.solve`), report the parameters corrected by
        it and count a share of it in their standard deviation.
    bias_iterations : int
        Refits of the bias correction (indirect inference; 1 is a first-order
        correction).
    bias_std_fraction : float
        That share: ``std^2 = std_noise^2 + (bias_std_fraction * bias)^2``
        (the correction is a first-order estimate of a trajectory-dependent
        bias; see the README's coverage study).
    """

    hessian: Literal["gauss-newton", "exact"] = "gauss-newton"
    solver: Literal["gauss-newton", "ipopt"] = "gauss-newton"
    fallback: bool = True
    substeps: int | None = None
    eps_schedule: tuple[float, ...] = (1e-2, 3e-3, 1e-3)
    max_iter: int = 200
    stage_max_iter: int = 60
    tol: float = 1e-8
    step_tol: float = 1e-6
    constr_tol: float = 1e-8
    acceptable_iter: int = 15
    acceptable_step_tol: float = 1e-2
    acceptable_constr_tol: float = 1e-6
    model: ModelOptions = ModelOptions()
    compile: bool = True
    ipopt: dict[str, Any] = field(default_factory=dict)
    bias_correction: bool = True
    bias_iterations: int = 1
    bias_std_fraction: float = 0.5

    def __post_init__(self) -> None:
        if self.hessian not in ("gauss-newton", "exact"):
            raise DataError(None, "hessian", "'gauss-newton' or 'exact'", repr(self.hessian))
        if self.solver not in ("gauss-newton", "ipopt"):
            raise DataError(None, "solver", "'gauss-newton' or 'ipopt'", repr(self.solver))
        if self.substeps is not None and (not isinstance(self.substeps, int) or self.substeps < 1):
            raise DataError(None, "substeps", "a positive integer or None (chosen per rig)", repr(self.substeps))
        if not (self.bias_std_fraction >= 0 and math.isfinite(self.bias_std_fraction)):
            raise DataError(None, "bias_std_fraction", "a non-negative number", repr(self.bias_std_fraction))
        if not self.eps_schedule or any(not (e > 0) for e in self.eps_schedule):
            raise DataError(None, "eps_schedule", "one or more positive smoothing widths", repr(self.eps_schedule))
        if not isinstance(self.model, ModelOptions):
            raise DataError(None, "model", "a pendulum_rig.ModelOptions", repr(self.model))
        # one eps: the schedule's. A model eps of its own would be ignored by the fit, so one that
        # disagrees with the schedule's end is refused; the model then carries the final width
        if self.model.eps != ModelOptions().eps and self.model.eps != self.eps_schedule[-1]:
            raise DataError(None, "model.eps", f"the schedule's final width eps_schedule[-1] = "
                            f"{self.eps_schedule[-1]:g} (eps_schedule sets the fit's eps; leave model.eps out)",
                            repr(self.model.eps))
        object.__setattr__(self, "model", dataclasses.replace(self.model, eps=float(self.eps_schedule[-1])))
        for name in ("max_iter", "stage_max_iter", "bias_iterations", "acceptable_iter"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise DataError(None, name, "a positive iteration count", repr(v))
        for name in ("tol", "step_tol", "constr_tol", "acceptable_step_tol", "acceptable_constr_tol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise DataError(None, name, "a positive tolerance", repr(v))

    @property
    def uses_gauss_newton(self) -> bool:
        """Whether the stages are solved by the condensed Gauss-Newton iteration (else by IPOPT)."""
        return self.hessian == "gauss-newton" and self.solver == "gauss-newton"


@dataclass(frozen=True)
class ParameterSpec:
    """How each of the nine parameters enters the fit.

    Attributes
    ----------
    initial : NondimensionalParameters
        Initial guess (and the scaling reference).
    fixed : dict of str to float
        Parameters held at a value.
    priors : dict of str to (mean, std)
        Gaussian priors on parameters (or on ``g``).
    g : float or None
        Fixed gravity, m/s^2 (``None`` when ``g`` has a prior).
    """

    initial: NondimensionalParameters
    fixed: dict[str, Any] = field(default_factory=dict)
    priors: dict[str, Any] = field(default_factory=dict)
    g: float | None = 9.81

    def derived_name(self) -> str | None:
        """The parameter eliminated by ``g = omega_s^2 beta L / alpha`` (None if g has a prior)."""
        if self.g is None:
            return None
        for name in _DERIVE_ORDER:
            if name not in self.fixed and name not in self.priors:
                return name
        raise DataError(None, "known", "at most three of alpha, beta, L, omega_s known when g is fixed",
                        "all four given: the set is over-determined")

    def free_names(self) -> tuple[str, ...]:
        d = self.derived_name()
        return tuple(n for n in PARAMETER_NAMES if n not in self.fixed and n != d)


@dataclass(frozen=True)
class TrialData:
    """One trial prepared for the fit.

    Attributes
    ----------
    name, kind : str
    time_s : ndarray (N,)
    markers : dict of {"pendulum", "slider", "rod"} to ndarray (N, 3)
        Measured positions, mm (NaN = missing).
    initial_states : ndarray (N, n_states)
        Node initial guess (e.g. :func:`identification.geometric.measured_states`).
    """

    name: str
    kind: str
    time_s: np.ndarray
    markers: dict[str, Any]
    initial_states: np.ndarray


@dataclass(frozen=True)
class ShootingSolution:
    """Raw outcome of :meth:`ShootingProblem.solve`.

    ``parameters`` are corrected for the smoothed model's bias when the bias
    correction ran (``bias``: the bias in :data:`PARAMETER_NAMES` order,
    ``model_parameters``: the smoothed model's own best fit, before the
    correction); otherwise ``parameters`` is that fit and ``bias`` is None.
    ``cov_model`` is the noise covariance of the parameters and the
    swing-plane geometry together, shape (17, 17), :data:`PARAMETER_NAMES`
    then :data:`GEOMETRY_NAMES` (mm, rad), zero for what is held.
    ``geometry`` and ``rods`` are corrected likewise (``geometry_bias`` in
    :data:`GEOMETRY_NAMES` order). ``timings`` holds wall times (s): ``fit``
    (the eps continuation), ``bias`` (of which ``bias_reference``, the
    non-smooth simulation), ``covariance`` (the solution's residuals and
    covariance) and ``ipopt_build`` when IPOPT's NLP was built. The estimators run the smoothed model with
    the corrected values: on randomised rigs their theta is as accurate as
    with the uncorrected fit, or more (the geometry's correction matters most:
    a pivot biased 0.3 mm along the rod costs a heavy-friction rig 0.005 deg).
    ``status`` is the fit's :class:`~pendulum_rig.status.Status` (that of the
    last stage that converged, or of the stage that failed), ``bias_status``
    the bias correction's (``not run`` when it did not run); ``str()`` of
    either is the solver's own status name or the one-line explanation.
    """

    parameters: NondimensionalParameters
    geometry: Geometry | None
    rods: dict[str, Any]
    states: dict[str, Any]
    status: Status
    success: bool
    iterations: int
    cost: float
    wall_s: float
    stages: tuple[dict[str, Any], ...]
    cov_params: np.ndarray | None
    cov_derived: np.ndarray | None
    free_names: tuple[str, ...]
    correlation: np.ndarray | None
    sigma_mm: float
    at_bounds: dict[str, Any]
    residual_rms_mm: dict[str, Any]
    n_observations: int
    model_parameters: NondimensionalParameters | None = None
    cov_model: np.ndarray | None = None
    bias: np.ndarray | None = None
    geometry_bias: np.ndarray | None = None
    bias_status: Status = Status(Outcome.NOT_RUN, solver="bias correction")
    eps: float = float("nan")
    note: str = ""
    timings: dict[str, Any] = field(default_factory=dict)
    #: 95 % intervals of the free parameters in the fitted model (before the bias correction), by name
    #: (:class:`identification._shooting_profile.Interval`)
    intervals: dict[str, Any] = field(default_factory=dict)
