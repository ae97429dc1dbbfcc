"""Compiled CasADi kernels evaluated in place, and the per-frame measurement masks.

* :class:`Kernel`: a CasADi function evaluated on preallocated numpy arrays
  through its ``Function.buffer()`` (about 1 us of call overhead instead of
  about 50 us for an ordinary call that builds ``DM`` objects).
* :func:`linearization_kernel`: the kernel of a model's
  :attr:`~pendulum_rig.statespace.StateSpaceModel.linearization`, set up for
  an estimator: its inputs ``x, w, dt, p`` and outputs ``x_next, A, G, y, H``
  by name (the Jacobians as matrix views), ``p`` at the model's nominal
  values and ``w = 0``. The filters, the MHE and the smoother all use it.
* :class:`Frames`: which channels each frame measured.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .gaussian import as_matrix

__all__ = ["Kernel", "Linearization", "linearization_kernel", "Frames"]


class Kernel:
    """A CasADi function evaluated in place on preallocated numpy arrays.

    ``raw_in[i]`` / ``raw_out[i]`` hold CasADi's column-major storage: shape
    ``(size1,)`` for a column vector, else ``(size2, size1)`` (the transpose of
    the matrix; for a mapped function each row is one evaluation). A sparse
    output is written to its nonzeros and scattered into a dense
    ``raw_out[i]`` after each call.

    Parameters
    ----------
    f : casadi.Function
        Dense inputs; call the kernel (no arguments) after filling ``raw_in``.
    """

    def __init__(self, f: ca.Function):
        self.f = f
        # memoryview(ndarray) below: typeshed for Python 3.11 does not count an ndarray as a buffer
        self._buf, self._eval = f.buffer()
        self.raw_in, self.raw_out, self._scatter = [], [], []
        for i in range(f.n_in()):
            sp = f.sparsity_in(i)
            if not sp.is_dense():
                raise ValueError(f"{f.name()}: input {i} is not dense")
            a = self._storage(sp)
            self._buf.set_arg(i, memoryview(a))  # type: ignore[arg-type]
            self.raw_in.append(a)
        for i in range(f.n_out()):
            sp = f.sparsity_out(i)
            dense = self._storage(sp)
            if sp.is_dense():
                self._buf.set_res(i, memoryview(dense))  # type: ignore[arg-type]
            else:
                nz = np.zeros(max(sp.nnz(), 1))
                self._buf.set_res(i, memoryview(nz))  # type: ignore[arg-type]
                rows, cols = sp.get_triplet()
                # storage is (size2, size1) or (size1,): index accordingly
                idx = (np.asarray(rows),) if dense.ndim == 1 else (np.asarray(cols), np.asarray(rows))
                self._scatter.append((dense, idx, nz[:sp.nnz()]))
            self.raw_out.append(dense)

    @staticmethod
    def _storage(sp: ca.Sparsity) -> np.ndarray:
        if sp.size2() == 1:
            return np.zeros(sp.size1())
        return np.zeros((sp.size2(), sp.size1()))

    def __call__(self) -> None:
        self._eval()
        for dense, idx, nz in self._scatter:
            dense[idx] = nz


class Linearization:
    """A model's linearisation kernel with its buffers by name (see :func:`linearization_kernel`).

    Attributes
    ----------
    kernel : Kernel
        The evaluator; ``evaluate`` is its call (bind it to a local name in a loop).
    x, w, dt, p : ndarray
        Input buffers, shapes (nx,), (nw,), (1,), (np,): write them in place.
    x_next, y : ndarray
        Outputs ``F(x, w, dt, p)`` (nx,) and ``h(x, p)`` (ny,).
    A, G, H : ndarray
        Matrix views (nx, nx), (nx, nw), (ny, nx) of the Jacobians ``dF/dx``,
        ``dF/dw``, ``dh/dx``, updated by each evaluation.
    """

    __slots__ = ("kernel", "evaluate", "x", "w", "dt", "p", "x_next", "A", "G", "y", "H")

    def __init__(self, kernel: Kernel, nx: int, nw: int, ny: int):
        self.kernel = kernel
        self.evaluate = kernel.__call__
        self.x, self.w, self.dt, self.p = kernel.raw_in
        self.x_next, A, G, self.y, H = kernel.raw_out
        self.A, self.G, self.H = as_matrix(A, nx, nx), as_matrix(G, nx, nw), as_matrix(H, ny, nx)

    def __call__(self) -> None:
        self.kernel()


def linearization_kernel(model) -> Linearization:
    """The zero-copy evaluator of ``model.linearization``, set up for an estimator.

    Parameters
    ----------
    model : StateSpaceModel
        Its (compiled) :attr:`~pendulum_rig.statespace.StateSpaceModel.linearization`.

    Returns
    -------
    Linearization
        Buffers by name, ``p`` filled with ``model.p`` and ``w`` with zeros
        (the filters linearise at ``w = 0``); write ``x`` and ``dt`` and call it.
    """
    lin = Linearization(Kernel(model.linearization), model.nx, model.nw, model.ny)
    lin.p[:] = model.p
    lin.w[:] = 0.0
    return lin


class Frames:
    """Per-frame measurement masks of a log, precomputed.

    Parameters
    ----------
    Y : ndarray, shape (T, ny)
        The measurements, NaN = missing. ``fin`` (T, ny) and ``count`` (T,)
        are the finite entries and their number per frame (an estimator that
        leaves a frame out blanks both).
    """

    def __init__(self, Y: np.ndarray):
        fin = np.isfinite(Y)
        self.count = fin.sum(axis=1)
        self.ny = Y.shape[1]
        self.fin = fin

    def index(self, k: int):
        """Frame ``k``'s measured channels: ``True`` (all), ``None`` (none) or an index array."""
        c = self.count[k]
        if c == self.ny:
            return True
        if c == 0:
            return None
        return np.flatnonzero(self.fin[k])
