"""The estimators built once: the rig model with a calibration's noise levels and the MHE on it.

A loop of ``estimate(log, calibration)`` over logs, and an
:class:`~mhe.online.OnlineEstimator` made from a calibration, take the rig model (its
compiled kernels) and the MHE's window NLP from one cache (:data:`_BUILT`, the last few kept,
by a digest of the calibration and the options). Below both :mod:`mhe.estimate` and
:mod:`mhe.online`, which import it (and :mod:`mhe.batch._tasks`, which counts the builds).
"""

from __future__ import annotations

import collections
import hashlib
import json
import threading
from typing import TYPE_CHECKING, Any, Callable, Hashable, TypeVar, cast

import numpy as np
from numpy.typing import ArrayLike

from pendulum_rig import DataError
from pendulum_rig.interrupt import solver_interrupts
from pendulum_rig.statespace import rig_model

from .horizon import MHEOptions, MovingHorizonEstimator

if TYPE_CHECKING:
    from identification import Calibration
    from pendulum_rig.statespace import StateSpaceModel

__all__ = ["estimator_model", "built_estimator"]


def _process_q(calibration: Calibration, q: ArrayLike | None) -> np.ndarray:
    if q is not None:
        return np.asarray(q, dtype=float)
    if calibration.process_noise is not None:
        return np.asarray(calibration.process_noise.q, dtype=float)
    raise DataError(None, "calibration noise.process_q",
                    "a process-noise level (written by `pendulum-mhe identify`; or pass q=/--rig)", "missing")


def estimator_model(calibration: Calibration, *, q: ArrayLike | None = None, substeps: int = 4) -> StateSpaceModel:
    """The rig's :class:`~pendulum_rig.statespace.StateSpaceModel` with the calibration's noise levels.

    Parameters
    ----------
    calibration : identification.Calibration
    q : array_like (2,), optional, keyword-only
        Process-noise spectral density (default the calibration's).
    substeps : int, default 4, keyword-only
        RK4 sub-steps per frame.
    """
    return rig_model(calibration, q=_process_q(calibration, q), substeps=substeps)


def built_estimator(calibration: Calibration, options: MHEOptions) -> MovingHorizonEstimator:
    """The calibration's MHE with these options, built once (the last few are kept, :class:`_Built`)."""
    key = _fingerprint(calibration)
    model = _BUILT.get(("model", key), lambda: estimator_model(calibration))
    return _BUILT.get(("mhe", key, repr(options)), lambda: MovingHorizonEstimator(model, options=options))


_T = TypeVar("_T")


class _Built:
    """The last few built models and MHEs, by calibration and options (rockit: build once, call many).

    A loop of ``estimate(log, calibration)`` over logs builds the rig model (its
    compiled kernels) and the MHE's window NLP once; a lock keeps two threads
    from building the same one twice.
    """

    def __init__(self, size: int = 6) -> None:
        self.size = size
        self.builds = 0                 # how many were built (not found): a batch checks build-once with it
        self._items: collections.OrderedDict[Hashable, Any] = collections.OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Hashable, build: Callable[[], _T]) -> _T:
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return cast(_T, self._items[key])  # what build() made for this key
            # CasADi's argument conversion swallows a Ctrl-C during a build: kept and raised after it
            with solver_interrupts(solver=False):
                value = build()
            self.builds += 1
            self._items[key] = value
            while len(self._items) > self.size:
                self._items.popitem(last=False)
            return value

    def clear(self) -> None:
        with self._lock:
            self._items.clear()


_BUILT = _Built()


def _fingerprint(calibration: Calibration) -> str:
    """A digest of everything calibration.json holds: equal calibrations build equal models."""
    text = json.dumps(calibration.to_dict(), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()
