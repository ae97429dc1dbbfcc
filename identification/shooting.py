"""Joint identification by direct multiple shooting (CasADi; condensed Gauss-Newton, IPOPT).

One NLP fits every calibration trial of a rig at once against the raw 3-D
marker positions:

* decision variables: the free parameters (scaled to O(1): log form for the
  strictly positive ``alpha, beta, gamma, omega_s, L``, a linear scale with a
  bound at zero for the damping ``delta1, delta2, eta, mu``), the geometry
  (pivot, swing-plane yaw, marker offsets; one rod per horizontal-slider
  trial), and a shooting node per sample of every trial (states scaled by the
  measured states' spread);
* constraints: continuity of each trial's RK4 samples (one compiled kernel
  mapped over the trial, interval lengths from the timestamps);
* cost: the marker residuals through the geometry model divided by the noise
  level, missing samples masked per channel, plus the ``[known]`` priors;
* gravity ties the scales, ``g = omega_s^2 beta L / alpha``: with ``g`` known
  one parameter (``beta`` unless the manifest fixes it) is derived, not fitted.

The problem is built once per rig (:class:`ShootingProblem`); the data,
masks, intervals and the friction smoothing ``eps`` are inputs of its kernels
(and parameters of IPOPT's NLP), so the continuation on ``eps`` (smooth first,
then sharper, each stage warm-started from the last) and the bias refit (other
marker data) reuse them.

Solver. The default is Bock's generalised Gauss-Newton method with
condensing (:mod:`identification._condensed`): small compiled kernels give the
RK4 samples and the marker residuals with their Jacobians node by node, each
trial's nodes are eliminated through the linearised continuity constraints,
and the step solves a dense least-squares problem in the head variables and
each trial's first node (an active set holds parameters on their bounds; a
line search on the exact l1 merit function globalises it). The cost of an
iteration is linear in the number of samples. IPOPT (the NLP built with MX,
once, only when needed) solves a stage the Gauss-Newton iteration did not
(``fallback``), and is the solver of ``hessian="exact"`` (the exact Hessian of
the Lagrangian) and of ``solver="ipopt"`` (the Gauss-Newton Hessian ``J^T J``,
the fit as it was before the condensed solver); ``scripts/bench_identify.py``
measures them.

Uncertainty. At the solution, the condensed system is the Gauss-Newton
information matrix of the parameters, the geometry and each trial's initial
state (the shooting nodes eliminated through the continuity constraints); its
inverse is scaled by the residual variance. Parameters on a bound are held
there and reported as such, with no variance.

This module owns :class:`ShootingProblem`, composed of one part per
responsibility, each in its own module: :mod:`identification._shooting_nlp`
(the variables, the kernels, the objective, IPOPT's NLP),
:mod:`identification._shooting_solve` (the eps continuation, the fallback, the
bias correction) and :mod:`identification._shooting_covariance` (the solution
and its uncertainty); the data types are in
:mod:`identification._shooting_types`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pendulum_rig import DataError, Geometry, RodGeometry

from ._shooting_covariance import _ShootingCovariance
from ._shooting_nlp import _ShootingNLP, choose_substeps
from ._shooting_profile import _ShootingProfile
from ._shooting_solve import _ShootingSolve
from ._shooting_types import ParameterSpec, ShootingOptions, ShootingSolution, TrialData

__all__ = ["ShootingOptions", "ShootingProblem", "TrialData", "ParameterSpec", "ShootingSolution",
           "choose_substeps"]


class ShootingProblem(_ShootingSolve, _ShootingProfile, _ShootingCovariance, _ShootingNLP):
    """The joint multiple-shooting problem of one rig, built once.

    Parameters
    ----------
    trials : sequence of TrialData
        Calibration trials (kinds ``locked``, ``slider``, ``coupled``).
    spec : ParameterSpec
        Initial guess, fixed values, priors and gravity.
    geometry : Geometry or None
        Initial swing-plane geometry (None when no trial swings).
    rods : dict of str to RodGeometry
        Initial rod of each slider trial (by trial name).
    sigma_mm : float
        Marker noise used to normalise the residuals (from the geometric calibration).
    options : ShootingOptions, keyword-only

    Notes
    -----
    The variables are ``V = (h, Z_1, Z_2, ...)``: the head ``h`` (the scaled
    parameters ``s``, the free swing-plane geometry ``sg``, each rod's
    ``s_rod``) and each trial's nodes, column-major ``(nx, N)``. Building
    makes the head functions and, per trial, compiled kernels mapped over its
    samples (:meth:`_kernels`: the RK4 sample, alone and with its Jacobians
    in the state and the nine parameters; all the trial's marker channels,
    alone and with their Jacobians in the state and in the parameters,
    geometry and rod); IPOPT's MX NLP is built only when IPOPT is asked for
    (:meth:`_ipopt_solver`).
    """

    def __init__(self, trials: Sequence[TrialData], spec: ParameterSpec, geometry: Geometry | None,
                 rods: dict[str, RodGeometry], sigma_mm: float, *, options: ShootingOptions = ShootingOptions()):
        self.trials = tuple(trials)
        self.spec = spec
        self.options = options
        if not self.trials:
            raise DataError(None, "trials", "at least one trial", "none")
        for t in self.trials:
            if np.asarray(t.time_s).size < 2:
                raise DataError(None, f"{t.name}.time_s", "at least two samples", f"{np.asarray(t.time_s).size}")
        self.sigma0 = max(float(sigma_mm), 0.02)  # normalisation only: noise-free data still scales sanely
        rate = max(1.0 / float(np.median(np.diff(t.time_s))) for t in self.trials)
        self.substeps = options.substeps or choose_substeps(spec.initial, rate, options.eps_schedule[-1])
        self._ipopt = None
        self._ipopt_build_s = None
        self._report = None
        self._build(geometry, rods)
