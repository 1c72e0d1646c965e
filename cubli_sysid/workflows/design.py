"""``cubli-sysid design``: a design file and its exports."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cubli_sysid.excitation.design import DesignSummary, design_multisine, summarize_design
from cubli_sysid.excitation.lines import _int_option
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.excitation.orthogonal import (
    OrthogonalDesign,
    OrthogonalSummary,
    design_orthogonal,
    summarize_orthogonal,
)
from cubli_sysid.io.amplitudes import read_amplitude_spectrum
from cubli_sysid.io.export import (
    DESIGN_SUFFIXES,
    export_paths,
    export_paths_orthogonal,
    write_design_files,
    write_orthogonal_design_files,
)
from cubli_sysid.io.files import check_output_path, require_suffix
from cubli_sysid.io.hdf5 import check_seed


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

    design: Design | OrthogonalDesign
    summary: DesignSummary | OrthogonalSummary
    files: list[Path]


def make_design_files(
    output: str | os.PathLike[str],
    export: Sequence[str] = (),
    force: bool = False,
    inputs: int = 1,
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
    inputs : int
        1: the single-input (edge) design, group ``/design``; more: an orthogonal design
        for that many inputs (:func:`cubli_sysid.excitation.orthogonal.design_orthogonal`),
        group ``/design3d``, exported with one table per realization, experiment and input.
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
    if options.get("seed") is not None:
        options = {**options, "seed": check_seed(options["seed"])}
    nu = _int_option("--inputs", inputs, 1)
    amp = options.get("amplitude_spectrum")
    amps = list(amp) if isinstance(amp, (list, tuple)) and nu > 1 else [amp]
    files_in = [a for a in amps if isinstance(a, (str, os.PathLike))]
    # fail fast on the outputs (and a bad --export) before designing
    paths = export_paths(out, export, 1) if nu == 1 else export_paths_orthogonal(
        out, export, 1, 1)
    check_output_path(out, force=force, inputs=files_in)
    for ps in paths.values():
        check_output_path(ps[0], force=force, inputs=files_in)
    read = [read_amplitude_spectrum(a) if isinstance(a, (str, os.PathLike)) else a
            for a in amps]
    if files_in:
        options = {**options, "amplitude_spectrum": read if len(read) > 1 else read[0]}
    if nu == 1:
        design = design_multisine(**options)
        files = write_design_files(out, design, export, force, inputs=files_in)
        return DesignFiles(design=design, summary=summarize_design(design), files=files)
    design3 = design_orthogonal(nu, **options)
    files = write_orthogonal_design_files(out, design3, export, force, inputs=files_in)
    return DesignFiles(design=design3, summary=summarize_orthogonal(design3), files=files)
