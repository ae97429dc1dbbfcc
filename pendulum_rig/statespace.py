"""The discrete-time model every estimator works on (the filters of
:mod:`pendulum_rig.kalman`, the MHE and the smoother of :mod:`mhe`).

All estimators (MHE, full-log smoother, EKF, UKF) see the rig through one
interface, :class:`StateSpaceModel`:

    x[k+1] = F(x[k], w[k], dt[k], p)        w[k] ~ N(0, diag(q^2) / dt[k])
    y[k]   = h(x[k], p) + v[k]              v[k] ~ N(0, diag(sigma^2))

``F`` is one RK4 sample (with sub-steps) of the coupled rig, ``w`` the
acceleration disturbance held constant over the interval (rad/s^2 on
``theta_ddot``, m/s^2 on ``r_ddot``), ``h`` the slider marker's 3-D position
(mm) through the calibrated geometry. ``q`` is the *spectral density* of
continuous white acceleration noise (units per sqrt(Hz)); held piecewise
constant over an interval of length ``dt`` its variance is ``q^2 / dt``, so
irregular timestamps are weighted consistently. ``p`` is one flat vector
(for the rig: the nine identified parameters, the eight geometry entries and
the friction smoothing ``eps``), an input of every function so that an NLP
built once can be reused and a subset of ``p`` re-estimated.

A linear model is a :class:`StateSpaceModel` too (:func:`linear_model`): the
tests check the estimators against the Kalman filter and RTS smoother on one.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, cast

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .compiled import compiled
from .errors import DataError
from .geometry import GEOMETRY_NAMES, Geometry, marker_functions
from .model import ModelOptions, build_model
from .params import PARAMETER_NAMES, NondimensionalParameters

__all__ = ["StateSpaceModel", "rig_model", "linear_model", "RIG_P_NAMES"]

#: Order of the rig model's parameter vector ``p``.
RIG_P_NAMES = PARAMETER_NAMES + GEOMETRY_NAMES + ("eps",)


class _CalibrationLike(Protocol):
    """What :func:`rig_model` reads of an ``identification.Calibration`` (this package cannot import it)."""

    @property
    def model(self) -> ModelOptions | None: ...

    @property
    def parameters(self) -> NondimensionalParameters: ...

    @property
    def geometry(self) -> Geometry: ...

    @property
    def marker_sigma_mm(self) -> float: ...


@dataclass(frozen=True, eq=False)
class StateSpaceModel:
    """A discrete-time nonlinear state-space model with its noise levels.

    Attributes
    ----------
    step : casadi.Function
        ``F(x, w, dt, p) -> x_next``; shapes (nx,), (nw,), scalar (s), (np,). An SX
        function (symbolic, so whole problems built from it can be generated as
        C); :attr:`fast_step` is its compiled copy.
    output : casadi.Function
        ``h(x, p) -> y``; shapes (nx,), (np,) -> (ny,); SX, compiled copy
        :attr:`fast_output`.
    p : ndarray, shape (np,)
        Nominal parameter vector.
    q : ndarray, shape (nw,)
        Process-noise spectral density per disturbance channel (units of ``w``
        times sqrt(s)): the covariance of ``w[k]`` is ``diag(q**2) / dt[k]``.
    sigma : ndarray, shape (ny,)
        Measurement noise std per output channel (units of ``y``).
    state_names, output_names, p_names : tuple of str
        Names with units.
    p_cov : ndarray, shape (np, np), optional
        Covariance of ``p`` (the calibration's uncertainty, e.g. of the
        identified parameters and geometry). The estimators keep their
        estimate as it is, but their reported std counts it ("consider"
        covariance, :func:`pendulum_rig.gaussian.consider_update`). None: ``p`` exact.
    """

    step: ca.Function
    output: ca.Function
    p: np.ndarray
    q: np.ndarray
    sigma: np.ndarray
    state_names: tuple[str, ...]
    output_names: tuple[str, ...]
    p_names: tuple[str, ...] = ()
    info: dict[str, Any] = field(default_factory=dict)
    p_cov: np.ndarray | None = None

    def __post_init__(self) -> None:
        nx, nw, npar = self.step.size1_in(0), self.step.size1_in(1), self.step.size1_in(3)
        ny = self.output.size1_out(0)
        object.__setattr__(self, "p", _vector("p", self.p, npar))
        object.__setattr__(self, "q", _vector("q", self.q, nw, positive=True))
        object.__setattr__(self, "sigma", _vector("sigma", self.sigma, ny, positive=True))
        if len(self.state_names) != nx:
            raise DataError(None, "state_names", f"{nx} names", f"{len(self.state_names)}")
        if len(self.output_names) != ny:
            raise DataError(None, "output_names", f"{ny} names", f"{len(self.output_names)}")
        if self.p_names and len(self.p_names) != npar:
            raise DataError(None, "p_names", f"{npar} names", f"{len(self.p_names)}")
        if self.p_cov is not None:
            C = np.asarray(self.p_cov, dtype=float)
            if C.shape != (npar, npar) or not np.all(np.isfinite(C)):
                raise DataError(None, "p_cov", f"a finite ({npar}, {npar}) covariance", f"shape {C.shape}")
            object.__setattr__(self, "p_cov", 0.5 * (C + C.T))

    def consider_index(self) -> np.ndarray:
        """Entries of ``p`` with a nonzero variance in :attr:`p_cov` (empty without one)."""
        if self.p_cov is None:
            return np.zeros(0, dtype=int)
        return np.flatnonzero(np.diag(self.p_cov) > 0)

    @property
    def nx(self) -> int:
        return cast(int, self.step.size1_in(0))

    @property
    def nw(self) -> int:
        return cast(int, self.step.size1_in(1))

    @property
    def ny(self) -> int:
        return cast(int, self.output.size1_out(0))

    @property
    def np(self) -> int:
        return cast(int, self.step.size1_in(3))

    def replace(self, **changes: Any) -> "StateSpaceModel":
        """A copy with some fields changed (e.g. ``q`` or ``p``)."""
        new = dataclasses.replace(self, **changes)  # unknown fields raise TypeError
        if all(k in ("p", "q", "sigma") for k in changes):
            # same functions: keep the compiled kernels (they take p as an input)
            for name in ("fast_step", "fast_output", "linearization", "parameter_jacobians"):
                if name in self.__dict__:
                    new.__dict__[name] = self.__dict__[name]
        return new

    @functools.cached_property
    def fast_step(self) -> ca.Function:
        """``step`` C-compiled with its Jacobian when ``info["compile"]`` (else ``step``): for MX graphs."""
        return compiled(self.step) if self.info.get("compile", False) else self.step

    @functools.cached_property
    def fast_output(self) -> ca.Function:
        """``output`` C-compiled with its Jacobian when ``info["compile"]`` (else ``output``)."""
        return compiled(self.output) if self.info.get("compile", False) else self.output

    @functools.cached_property
    def linearization(self) -> ca.Function:
        """``lin(x, w, dt, p) -> (x_next, A, G, y, H)``: the step and the output with their Jacobians.

        ``A = dF/dx`` (nx, nx), ``G = dF/dw`` (nx, nw), ``H = dh/dx`` (ny, nx),
        evaluated at ``(x, w)``; the output and ``H`` at ``x``. Compiled to C
        when a compiler is present (one call per filter step).
        """
        x = ca.SX.sym("x", self.nx)
        w = ca.SX.sym("w", self.nw)
        dt = ca.SX.sym("dt")
        p = ca.SX.sym("p", self.np)
        xn = self.step(x, w, dt, p)
        y = self.output(x, p)
        f = ca.Function("linearization", [x, w, dt, p],
                        [xn, ca.jacobian(xn, x), ca.jacobian(xn, w), y, ca.jacobian(y, x)],
                        ["x", "w", "dt", "p"], ["x_next", "A", "G", "y", "H"])
        return _maybe_compiled(f, self.info.get("compile", False))

    @functools.cached_property
    def parameter_jacobians(self) -> ca.Function:
        """``jp(x, w, dt, p) -> (dF/dp, dh/dp)``, shapes (nx, np) and (ny, np): for joint
        state-parameter estimation (compiled like :attr:`linearization`)."""
        x = ca.SX.sym("x", self.nx)
        w = ca.SX.sym("w", self.nw)
        dt = ca.SX.sym("dt")
        p = ca.SX.sym("p", self.np)
        f = ca.Function("parameter_jacobians", [x, w, dt, p],
                        [ca.jacobian(self.step(x, w, dt, p), p), ca.jacobian(self.output(x, p), p)],
                        ["x", "w", "dt", "p"], ["F_p", "H_p"])
        return _maybe_compiled(f, self.info.get("compile", False))

    def process_covariance(self, dt: float) -> NDArray[Any]:  # (np is the property above here)
        """Covariance of ``w[k]`` over an interval of ``dt`` seconds, shape (nw, nw)."""
        return np.diag(self.q**2 / max(float(dt), 1e-12))


def _maybe_compiled(f: ca.Function, flag: bool) -> ca.Function:
    return compiled(f, jacobian=False) if flag else f


def _vector(name: str, value: ArrayLike, n: int, *, positive: bool = False) -> np.ndarray:
    a = np.asarray(value, dtype=float).ravel()
    if a.size != n or not np.all(np.isfinite(a)):
        raise DataError(None, name, f"{n} finite values", f"{a.size} values" if a.size != n else repr(a))
    if positive and np.any(a <= 0):
        raise DataError(None, name, "positive values", repr(a))
    return a.copy()


@functools.lru_cache(maxsize=None)
def _rig_functions(substeps: int, normal_force: Literal["physical", "paper"],
                   smoothing: Literal["tanh", "sqrt"]) -> tuple[ca.Function, ca.Function]:
    model = build_model("coupled", ModelOptions(normal_force=normal_force, smoothing=smoothing))
    rk4 = model.step(substeps)  # (x, w, p9, dt, eps)
    x = ca.SX.sym("x", 4)
    w = ca.SX.sym("w", 2)
    dt = ca.SX.sym("dt")
    p = ca.SX.sym("p", len(RIG_P_NAMES))
    n9, n8 = len(PARAMETER_NAMES), len(GEOMETRY_NAMES)
    xn = rk4(x, w, p[:n9], dt, p[n9 + n8])
    step = ca.Function("rig_step", [x, w, dt, p], [xn], ["x", "w", "dt", "p"], ["x_next"])
    y = marker_functions()["slider"](x[0], x[2], p[n9:n9 + n8])
    output = ca.Function("rig_output", [x, p], [y], ["x", "p"], ["y"])
    return step, output


def rig_model(calibration: _CalibrationLike, *, q: ArrayLike, substeps: int = 4, eps: float | None = None,
              compile: bool = True) -> StateSpaceModel:
    """The coupled rig seen through its slider marker, from a calibration.

    Parameters
    ----------
    calibration : identification.Calibration
        Parameters, geometry and marker noise (``calibration.json``).
    q : array_like, shape (2,)
        Process-noise spectral density on ``theta_ddot`` (rad s^-1.5) and
        ``r_ddot`` (m s^-1.5); see :mod:`identification.noise` for the rule that picks it.
    substeps : int, default 4
        RK4 sub-steps per sample.
    eps : float, optional
        Friction smoothing width; default the calibration's final ``eps``.
    compile : bool, default True
        C-compile the step, output and linearisation (cached on disk).

    Returns
    -------
    StateSpaceModel
        ``x = [theta_rad, theta_dot_rad_s, r_m, r_dot_m_s]``, ``w`` (2,),
        ``y`` = slider marker (3,) mm, ``p`` in :data:`RIG_P_NAMES` order.
    """
    opts = calibration.model or ModelOptions()
    normal_force, smoothing = opts.normal_force, opts.smoothing
    if eps is None:
        eps = float(opts.eps)
    step, output = _rig_functions(int(substeps), normal_force, smoothing)
    p = np.concatenate([calibration.parameters.to_vector(), calibration.geometry.to_vector(), [eps]])
    sigma = np.full(3, calibration.marker_sigma_mm)
    p_cov = None
    cov = getattr(calibration, "covariance", None) or {}
    if cov.get("names"):
        # the calibration's covariance of parameters and geometry, placed at their entries of p
        p_cov = np.zeros((p.size, p.size))
        idx = [RIG_P_NAMES.index(n) for n in cov["names"]]
        p_cov[np.ix_(idx, idx)] = np.asarray(cov["matrix"], dtype=float)
    return StateSpaceModel(step=step, output=output, p=p, q=np.asarray(q, dtype=float), sigma=sigma,
                           state_names=("theta_rad", "theta_dot_rad_s", "r_m", "r_dot_m_s"),
                           output_names=("slider_x_mm", "slider_y_mm", "slider_z_mm"), p_names=RIG_P_NAMES,
                           info={"compile": bool(compile), "substeps": int(substeps), "kind": "rig",
                                 "x_scale": np.array([0.1, 1.0, 1e-3, 1e-2])}, p_cov=p_cov)


def linear_model(A: ArrayLike, G: ArrayLike, H: ArrayLike, *, q: ArrayLike, sigma: ArrayLike) -> StateSpaceModel:
    """A linear model ``x+ = A x + G w``, ``y = H x`` (fixed matrices; any ``dt > 0`` is one step).

    For tests against the Kalman filter. The covariance of ``w`` follows the
    common rule ``diag(q^2) / dt``: for a per-step std ``s`` at intervals
    ``dt`` pass ``q = s * sqrt(dt)``.

    Parameters
    ----------
    A, G, H : array_like
        State transition (nx, nx), disturbance input (nx, nw) and output (ny, nx) matrices.
    q : array_like (nw,), keyword-only
        Disturbance spectral density.
    sigma : array_like (ny,), keyword-only
        Measurement noise std.
    """
    A, G, H = (np.atleast_2d(np.asarray(m, dtype=float)) for m in (A, G, H))
    nx, nw, ny = A.shape[0], G.shape[1], H.shape[0]
    x = ca.SX.sym("x", nx)
    w = ca.SX.sym("w", nw)
    dt = ca.SX.sym("dt")
    p = ca.SX.sym("p", 1)
    # dt = 0 is the identity, as for a real integrator (the MHE pads its start-up windows so)
    xn = ca.if_else(dt > 0, ca.DM(A) @ x + ca.DM(G) @ w, x)
    step = ca.Function("lin_step", [x, w, dt, p], [xn], ["x", "w", "dt", "p"], ["x_next"])
    output = ca.Function("lin_output", [x, p], [ca.DM(H) @ x], ["x", "p"], ["y"])
    return StateSpaceModel(step=step, output=output, p=np.zeros(1), q=np.asarray(q, dtype=float),
                           sigma=np.asarray(sigma, dtype=float),
                           state_names=tuple(f"x{i}" for i in range(nx)),
                           output_names=tuple(f"y{i}" for i in range(ny)), p_names=("unused",),
                           info={"compile": False, "kind": "linear"})
