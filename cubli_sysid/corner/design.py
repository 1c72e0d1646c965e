"""The 3-input orthogonal multisine design of a corner experiment."""

from __future__ import annotations

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.excitation.orthogonal import OrthogonalDesign, orthogonal_from_design

# --------------------------------------------------------------------------- design


class CornerDesign(OrthogonalDesign):
    """Three-input orthogonal random-phase multisine of a corner experiment.

    An :class:`~cubli_sysid.excitation.orthogonal.OrthogonalDesign` with ``nu = 3``
    (one input per wheel): realization ``r`` is played in experiments ``e = 0, 1, 2``,
    wheel ``i`` with the phases ``phi_ri + 2 pi i e / 3``.

    Attributes
    ----------
    fs : float
        Sample rate [Hz].
    samples_per_period : int
        N.
    periods, transient_periods : int
        Recorded and transient periods per experiment.
    lines : ndarray of int (F,)
        Excited DFT bins (``f_k = k fs / N``).
    amplitudes : ndarray (3, F)
        Sine amplitude of each line on each wheel [A].
    phases : ndarray (R, 3, F)
        Random phase of line k on wheel i in realization r [rad].
    detection_lines : ndarray of int (D,)
    seed : int or None
    extra : dict
    """

    def __post_init__(self) -> None:
        ph = np.asarray(self.phases)
        if ph.ndim != 3 or ph.shape[1] != 3:
            raise CubliError(f"corner design: phases must have shape (R, 3, F), got {ph.shape}")
        super().__post_init__()

    @classmethod
    def from_design(cls, design: Design, seed: int | None = None) -> CornerDesign:
        """Corner design with the lines, amplitudes and timing of a single-input design.

        Wheel 1 keeps the design's phases; wheels 2 and 3 get independent uniform random
        phases from ``numpy.random.default_rng(seed)`` (default: the design's seed).
        """
        return cls.of(orthogonal_from_design(design, 3, seed))

    @classmethod
    def of(cls, design: OrthogonalDesign) -> CornerDesign:
        """A 3-input :class:`OrthogonalDesign` as a CornerDesign (CubliError for other nu)."""
        if design.inputs != 3:
            raise CubliError(f"a corner experiment needs a 3-input design (one input per "
                             f"wheel), this one has {design.inputs}")
        return cls(design.fs, design.samples_per_period, design.periods,
                   design.transient_periods, design.lines, design.amplitudes, design.phases,
                   design.detection_lines, design.seed, dict(design.extra))
