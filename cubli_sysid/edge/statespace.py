"""State-space realizations of the edge model: discrete (ZOH, delay exact) and continuous.

:class:`StateSpaceModel` holds ``A, B, C, D``, the sample time and the names and units of
the states, inputs and outputs, in the form MATLAB's ``ss`` and python-control's
``StateSpace`` take. :func:`edge_statespace` builds it from edge parameters: the
discrete model is the sampled-data model the fit uses (its frequency response is
:func:`cubli_sysid.edge.model.frf_sampled`, the input delay included exactly through
delay states), the continuous one is paper eq. (23) with the delay kept apart as an input
delay (a pure delay has no finite state-space form).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cubli_sysid.edge.model import discretize, linearize, split_delay
from cubli_sysid.edge.params import OUTPUT_UNITS, OUTPUTS, EdgeParams
from cubli_sysid.errors import CubliError


@dataclass(frozen=True, eq=False)
class StateSpaceModel:
    """A linear model ``x' = A x + B u, y = C x + D u`` (``x[k+1]`` when discrete).

    Attributes
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, nu)
    C : ndarray, shape (ny, n)
    D : ndarray, shape (ny, nu)
    dt : float
        Sample time [s]; 0 for a continuous-time model.
    state_names, input_names, output_names : tuple of str
    state_units, input_units, output_units : tuple of str
        SI units, one per name.
    input_delay : float
        Delay on every input [s] that the matrices do not hold (continuous models only;
        a discrete model holds its delay in delay states and has 0 here).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt: float
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    state_units: tuple[str, ...]
    input_units: tuple[str, ...]
    output_units: tuple[str, ...]
    input_delay: float = 0.0

    def __post_init__(self) -> None:
        n, nu, ny = len(self.state_names), len(self.input_names), len(self.output_names)
        for name, shape in (("A", (n, n)), ("B", (n, nu)), ("C", (ny, n)), ("D", (ny, nu))):
            if np.shape(getattr(self, name)) != shape:
                raise CubliError(f"state-space {name}: shape {np.shape(getattr(self, name))}, "
                                 f"expected {shape}")
        if self.dt < 0 or (self.dt > 0 and self.input_delay != 0):
            raise CubliError("a discrete model holds its delay in states: input_delay must be 0")

    @property
    def discrete(self) -> bool:
        """True for a discrete-time model (``dt > 0``)."""
        return self.dt > 0

    def frequency_response(self, f: np.ndarray) -> np.ndarray:
        """``C (zI - A)^-1 B + D`` at ``z = exp(j 2 pi f dt)`` (discrete) or
        ``(C (sI - A)^-1 B + D) exp(-s input_delay)`` at ``s = j 2 pi f`` (continuous).

        Parameters
        ----------
        f : array_like, shape (F,)
            Frequencies [Hz].

        Returns
        -------
        ndarray, shape (ny, nu, F), complex
        """
        f = np.atleast_1d(np.asarray(f, dtype=float))
        s = 2j * np.pi * f
        z = np.exp(s * self.dt) if self.discrete else s
        n = self.A.shape[0]
        X = np.linalg.solve(z[:, None, None] * np.eye(n) - self.A,
                            np.broadcast_to(self.B, (f.size, *self.B.shape)))
        H = self.C @ X + self.D
        if not self.discrete and self.input_delay:
            H = H * np.exp(-s * self.input_delay)[:, None, None]
        return np.moveaxis(H, 0, -1)


def edge_statespace(params: EdgeParams, fs: float | None = None,
                    discrete: bool = True) -> StateSpaceModel:
    """The edge model ``u -> (theta_h, omega_h, omega_w)`` as a state-space model.

    Parameters
    ----------
    params : EdgeParams
        Model parameters (``params.tau`` is the input delay).
    fs : float, optional
        Sample rate of the discrete model [Hz] (required when ``discrete``).
    discrete : bool
        The sampled-data (zero-order hold) model at ``fs``, or the continuous one.

    Returns
    -------
    StateSpaceModel
        Discrete: states ``(theta_h, omega_h, omega_w)`` followed, with a delay
        ``tau = d T + tau_f``, by the past inputs ``u[k-1] .. u[k-m]`` (``m = d`` plus one
        when ``tau_f > 0``), so that ``x[k+1] = A_d x[k] + B_0 u[k-d] + B_1 u[k-d-1]``
        holds exactly; its frequency response is
        :func:`~cubli_sysid.edge.model.frf_sampled`. Continuous: paper eq. (23),
        ``C = I``, ``D = 0``, ``input_delay = tau``.
    """
    names, units = OUTPUTS, tuple(OUTPUT_UNITS[o] for o in OUTPUTS)
    if not discrete:
        A, B = linearize(params)
        return StateSpaceModel(A, B[:, None], np.eye(3), np.zeros((3, 1)), 0.0, names, ("u",),
                               names, units, ("A",), units, float(params.tau))
    if fs is None or not fs > 0:
        raise CubliError(f"a discrete model needs a sample rate fs > 0 Hz, got {fs}")
    dm = discretize(params, fs)
    d, tau_f = split_delay(params.tau, dm.T)
    m = d + (1 if tau_f > 0 else 0)
    A = np.zeros((3 + m, 3 + m))
    B = np.zeros((3 + m, 1))
    A[:3, :3] = dm.A_d
    if d == 0:
        B[:3, 0] = dm.B_0
    else:
        A[:3, 3 + d - 1] = dm.B_0
    if tau_f > 0:
        A[:3, 3 + d] += dm.B_1
    if m:
        B[3, 0] = 1.0
        for i in range(1, m):
            A[3 + i, 3 + i - 1] = 1.0
    C = np.zeros((3, 3 + m))
    C[:, :3] = np.eye(3)
    delay_states = tuple(f"u_k-{i}" for i in range(1, m + 1))
    return StateSpaceModel(A, B, C, np.zeros((3, 1)), dm.T, names + delay_states, ("u",),
                           names, units + ("A",) * m, ("A",), units)
