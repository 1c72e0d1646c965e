"""A logged or simulated multisine experiment (:class:`Experiment`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cubli_sysid.excitation.multisine import Design

#: Signals of an edge experiment and their units.
SIGNAL_UNITS: dict[str, str] = {
    "r": "A",
    "u": "A",
    "theta_h": "rad",
    "omega_h": "rad/s",
    "omega_w": "rad/s",
}


# --------------------------------------------------------------------------- experiment


@dataclass(frozen=True)
class Experiment:
    """A logged (or simulated) multisine experiment.

    Attributes
    ----------
    design : Design
    realizations : list of dict
        ``realizations[i][signal]`` is a 1-D float array; sample 0 is the first sample of
        that realization's first transient period.
    fs : float
        Sample rate [Hz].
    units : dict
        Unit of each signal.
    metadata : dict
        Anything JSON-serialisable (simulation settings, true parameters, quality).
    """

    design: Design
    realizations: list[dict[str, np.ndarray]]
    fs: float
    units: dict[str, str] = field(default_factory=lambda: dict(SIGNAL_UNITS))
    metadata: dict = field(default_factory=dict)

    @property
    def signals(self) -> tuple[str, ...]:
        """Signal names (of the first realization)."""
        return tuple(self.realizations[0]) if self.realizations else ()
