"""The fit's least-squares problem: whitened residuals and their Jacobian.

The fit works on the elements of ``vec(G)`` (column-major, element ``(i, j)`` at
``i + ny j``) through the model interface of :mod:`cubli_sysid.models`; the optimiser
sees the real and imaginary parts of the whitened residuals ``L_k^-1 (G_hat - G_model)``
stacked, in coordinates where positive parameters are logarithmic.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from cubli_sysid.edge.plant import EDGE_MODEL
from cubli_sysid.errors import CubliError
from cubli_sysid.models import PlantModel

#: Positive parameters stay within a factor exp(LOG_RANGE) = 1000 of their start.
LOG_RANGE = math.log(1e3)


def _vec(a: np.ndarray) -> np.ndarray:
    """(..., ny, nu, F) -> (..., ny nu, F) in column-major vec order."""
    return np.swapaxes(a, -2, -3).reshape(*a.shape[:-3], a.shape[-3] * a.shape[-2],
                                          a.shape[-1])


# --------------------------------------------------------------------------- optimiser


class _Problem:
    """Whitened residuals and Jacobian in the optimiser's coordinates.

    Positive parameters are searched as ``log(value / ref)``, linear ones (the delay) in
    units of the model's ``linear_scale``.
    """

    def __init__(self, frf, rows, model_rows, weighting, start, free,
                 model: PlantModel = EDGE_MODEL):
        self.model_ = model
        self.fs = float(frf.fs)
        self.f = np.asarray(frf.f, dtype=float)
        self.G_hat = frf.vec("G")[rows]  # (n_rows, F)
        self.model_rows = list(model_rows)
        self.Linv = np.linalg.inv(weighting.chol)  # (F, n_rows, n_rows)
        self.start = start
        self.free = tuple(free)
        self.T = 1.0 / self.fs
        self.is_tau = np.array([model.coordinate(n) == "linear" for n in self.free])
        scale = [model.linear_scale(n, self.fs) if lin else 1.0
                 for n, lin in zip(self.free, self.is_tau, strict=True)]
        self.scale = np.array(scale)
        ref = []
        for n, lin, sc in zip(self.free, self.is_tau, scale, strict=True):
            v = model.value(start, n)
            ref.append(sc if lin else (v if v != 0 else model.value(model.nominal, n)))
        self.ref = np.array(ref)
        self.n_eval = 0

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the optimiser's coordinates."""
        lo = [self.model_.linear_bounds(n)[0] / s if lin else -LOG_RANGE
              for n, lin, s in zip(self.free, self.is_tau, self.scale, strict=True)]
        hi = [self.model_.linear_bounds(n)[1] / s if lin else LOG_RANGE
              for n, lin, s in zip(self.free, self.is_tau, self.scale, strict=True)]
        return np.array(lo, dtype=float), np.array(hi, dtype=float)

    def params(self, x: np.ndarray):
        vals = np.where(self.is_tau, x * self.scale,
                        self.ref * np.exp(np.where(self.is_tau, 0, x)))
        return self.model_.from_vector(self.start, self.free, vals)

    def x_of(self, p) -> np.ndarray:
        v = self.model_.to_vector(p, self.free)
        with np.errstate(divide="ignore"):
            # log of value / ref: a negative parameter (an off-diagonal inertia) keeps
            # the sign of its start
            return np.where(self.is_tau, v / self.scale,
                            np.log(np.maximum(v / self.ref, 1e-300)))

    def dparam_dx(self, p) -> np.ndarray:
        v = self.model_.to_vector(p, self.free)
        return np.where(self.is_tau, self.scale, v)

    def whiten(self, e: np.ndarray) -> np.ndarray:
        """``L_k^-1 e_k`` for e of shape (..., n_rows, F) -> (..., n_rows, F)."""
        return np.einsum("fij,...jf->...if", self.Linv, e)

    @staticmethod
    def stack(w: np.ndarray) -> np.ndarray:
        return np.concatenate([w.real.reshape(*w.shape[:-2], -1),
                               w.imag.reshape(*w.shape[:-2], -1)], axis=-1)

    def model(self, p) -> np.ndarray:
        return _vec(self.model_.frf(p, self.f, self.fs))[self.model_rows]

    def sensitivity(self, p, names: Sequence[str]) -> np.ndarray:
        """``dG/d name`` of the fitted elements, shape (len(names), n_rows, F)."""
        _, dG = self.model_.frf_sensitivity(p, self.f, self.fs, names)
        return _vec(dG)[:, self.model_rows, :]

    def residual(self, x: np.ndarray) -> np.ndarray:
        self.n_eval += 1
        try:
            p = self.params(x)
        except CubliError:  # left the physical domain (e.g. Theta <= Theta_w)
            return np.full(2 * self.G_hat.size, 1e6)
        return self.stack(self.whiten(self.G_hat - self.model(p)))

    def jac_physical(self, p) -> np.ndarray:
        """Jacobian of the stacked whitened residual w.r.t. the physical free parameters."""
        Dw = -self.whiten(self.sensitivity(p, self.free))  # (n, n_rows, F)
        return self.stack(Dw).T  # (2 n_rows F, n)

    def jac(self, x: np.ndarray) -> np.ndarray:
        p = self.params(x)
        return self.jac_physical(p) * self.dparam_dx(p)[None, :]
