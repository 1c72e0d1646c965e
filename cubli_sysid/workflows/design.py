"""``cubli-sysid design``: a design file and its exports."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cubli_sysid.excitation.design import DesignSummary, design_multisine, summarize_design
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.io.amplitudes import read_amplitude_spectrum
from cubli_sysid.io.export import DESIGN_SUFFIXES, export_paths, write_design_files
from cubli_sysid.io.files import check_output_path, require_suffix


@dataclass(frozen=True)
class DesignFiles:
    """Result of :func:`make_design_files`.

    Attributes
    ----------
    design : Design
    summary : DesignSummary
    files : list of Path
        Written files, the design file first.
    """

    design: Design
    summary: DesignSummary
    files: list[Path]


def make_design_files(
    output: str | os.PathLike[str],
    export: Sequence[str] = (),
    force: bool = False,
    **options: object,
) -> DesignFiles:
    """Design a multisine and write it with its exports (``cubli-sysid design``).

    Parameters
    ----------
    output : path-like
        The HDF5 design file (``-o``).
    export : sequence of {"csv", "c"}
        Exports written beside ``output`` (see :func:`export_paths`).
    force : bool
        Replace existing outputs.
    **options
        Keyword arguments of :func:`cubli_sysid.excitation.design_multisine`.

    Returns
    -------
    DesignFiles

    Raises
    ------
    CubliError
        A bad option or output (``output`` must end in .h5 or .hdf5); nothing is written
        then.
    """
    out = require_suffix(output, DESIGN_SUFFIXES, "a design file")
    amp = options.get("amplitude_spectrum")
    inputs = [amp] if isinstance(amp, (str, os.PathLike)) else []
    # fail fast on the outputs (and a bad --export) before designing
    paths = export_paths(out, export, 1)
    check_output_path(out, force=force, inputs=inputs)
    for ps in paths.values():
        check_output_path(ps[0], force=force, inputs=inputs)
    if isinstance(amp, (str, os.PathLike)):
        options = {**options, "amplitude_spectrum": read_amplitude_spectrum(amp)}
    design = design_multisine(**options)
    files = write_design_files(out, design, export, force, inputs=inputs)
    return DesignFiles(design=design, summary=summarize_design(design), files=files)
