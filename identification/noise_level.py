"""The process-noise level of a calibration: :class:`ProcessNoise`.

The identification fits the rig's parameters; the level of the process noise
the estimators assume is chosen afterwards on the rig's coupled trials
(:func:`identification.process_noise`, maximum EKF innovation likelihood: the
identification package sits below the estimators and cannot run their filter)
and kept with the calibration (:attr:`identification.Calibration.process_noise`,
``noise.process_q`` and ``noise.process_q_rule`` in ``calibration.json``).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

from pendulum_rig.errors import DataError

__all__ = ["Q_BOUNDS", "ProcessNoise"]

#: Search bounds of ``q_theta`` (rad s^-1.5) and ``q_r`` (m s^-1.5) of the process-noise search
#: (:func:`identification.noise.process_noise`); also what ``calibration.json`` may hold. Here, in the
#: leaf module, so that the calibration reader needs no part of the search.
Q_BOUNDS = ((1e-4, 3.0), (1e-6, 3e-2))


@dataclass(frozen=True)
class ProcessNoise:
    """The process-noise spectral density the estimators assume, and the rule that chose it.

    Attributes
    ----------
    q : tuple of float, length 2
        ``(q_theta, q_r)``: the spectral density of the white noise on
        ``theta_ddot`` (rad s^-1.5) and on ``r_ddot`` (m s^-1.5); the
        covariance of the noise over a sample interval ``dt`` is
        ``diag(q^2) / dt`` (:func:`mhe.rig_model`). Any sequence of two
        positive finite numbers is stored as a tuple of floats.
    rule : str
        How ``q`` was chosen (:data:`identification.noise.RULE`), ``""`` when not said.
    loglik : float
        The EKF innovation log-likelihood at ``q`` on the coupled trials, nan
        when not known; not written to ``calibration.json`` and not compared.

    Raises
    ------
    DataError
        ``q`` not two positive finite numbers, ``rule`` not a string.

    Examples
    --------
    >>> ProcessNoise(q=[0.02, 0.001], rule="maximum likelihood").q
    (0.02, 0.001)
    """

    q: tuple[float, float]
    rule: str = ""
    loglik: float = field(default=float("nan"), compare=False)

    def __post_init__(self) -> None:
        q = self.q
        ok = (not isinstance(q, (str, bytes, dict)) and hasattr(q, "__len__") and len(q) == 2
              and all(isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v) and v > 0
                      for v in q))
        if not ok:
            raise DataError(None, "process_noise.q", "two positive finite numbers (q_theta rad s^-1.5, "
                            "q_r m s^-1.5)", repr(q))
        if not isinstance(self.rule, str):
            raise DataError(None, "process_noise.rule", "a string", f"{self.rule!r} ({type(self.rule).__name__})")
        object.__setattr__(self, "q", (float(q[0]), float(q[1])))
        object.__setattr__(self, "loglik", float(self.loglik))
