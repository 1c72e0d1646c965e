"""Orthogonal multi-input design files: the ``/design3d`` group (see docs/corner.md)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from cubli_sysid import __version__
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.excitation.orthogonal import OrthogonalDesign
from cubli_sysid.io.files import atomic_output
from cubli_sysid.io.h5safe import _attr, _where, memory_h5, open_h5, read_array, safe_child
from cubli_sysid.io.hdf5 import DESIGN_SCHEMA, SCHEMA_VERSION, read_design_group

#: Name of the multi-input design group (in design files and corner experiment files).
GROUP = "design3d"


_CORE_ATTRS = {"fs", "samples_per_period", "periods", "transient_periods", "realizations",
               "experiments", "inputs", "seed", "tool_version", "orthogonal"}


#: The ``orthogonal`` attribute: how the experiments' phases are built.
ORTHOGONAL_NOTE = "dft: phases + 2 pi i e / nu (input i, experiment e)"


def write_design3d_group(parent: h5py.Group, design: OrthogonalDesign) -> h5py.Group:
    """Write ``design`` as the ``/design3d`` group of an open file.

    ``amplitudes`` is (F,) when every input has the same amplitudes, else (nu, F).
    """
    g = parent.create_group(GROUP, track_order=True)
    for k in ("fs", "samples_per_period", "periods", "transient_periods", "realizations",
              "experiments", "inputs"):
        g.attrs[k] = getattr(design, k)
    if design.seed is not None:
        g.attrs["seed"] = design.seed
    g.attrs["tool_version"] = __version__
    g.attrs["orthogonal"] = ORTHOGONAL_NOTE
    for k, v in design.extra.items():
        if k not in _CORE_ATTRS:
            g.attrs[k] = v if not isinstance(v, (dict, list, tuple)) else json.dumps(v)
    amps = design.amplitudes
    same = bool(np.all(amps == amps[:1]))
    g.create_dataset("lines", data=design.lines.astype(np.int64)).attrs["unit"] = "DFT bin"
    g.create_dataset("amplitudes", data=amps[0] if same else amps).attrs["unit"] = "A"
    g.create_dataset("phases", data=design.phases).attrs["unit"] = "rad"
    g.create_dataset("r", data=design.r()).attrs["unit"] = "A"
    g.create_dataset("detection_lines", data=design.detection_lines.astype(np.int64))
    return g


def read_design3d_group(g: h5py.Group) -> OrthogonalDesign:
    """Read and validate a ``/design3d`` group (see :func:`write_design3d_group`)."""
    R = _attr(g, "realizations", int)
    lines = read_array(g, "lines", ndim=1, kind="i")
    ph = read_array(g, "phases", ndim=3)
    if ph.shape[0] != R or ph.shape[2] != lines.size:
        raise CubliError(f"{_where(g)}/phases: shape {ph.shape}, expected (R = {R}, nu, "
                         f"F = {lines.size})")
    nu = ph.shape[1]
    for k in ("inputs", "experiments"):
        v = _attr(g, k, int, required=False, default=nu)
        if v != nu:
            raise CubliError(f"{_where(g)}: attribute {k} = {v}, but phases hold {nu} inputs")
    amps = read_array(g, "amplitudes")
    if amps.shape not in ((lines.size,), (nu, lines.size)):
        raise CubliError(f"{_where(g)}/amplitudes: shape {amps.shape}, expected "
                         f"({lines.size},) or ({nu}, {lines.size})")
    det = read_array(g, "detection_lines", ndim=1, kind="i", required=False)
    extra = {}
    for k, v in g.attrs.items():
        if k in _CORE_ATTRS:
            continue
        v = v.decode() if isinstance(v, bytes) else v
        if isinstance(v, str) and v[:1] in "[{":
            try:
                v = json.loads(v)
            except json.JSONDecodeError:
                pass
        extra[k] = v.tolist() if isinstance(v, np.ndarray) else v
    try:
        design = OrthogonalDesign(
            _attr(g, "fs", float), _attr(g, "samples_per_period", int), _attr(g, "periods", int),
            _attr(g, "transient_periods", int, required=False, default=0), lines, amps, ph,
            det if det is not None else np.zeros(0, np.int64),
            _attr(g, "seed", int, required=False), extra)
    except CubliError as exc:
        raise CubliError(f"{_where(g)}: {exc}") from None
    r = read_array(g, "r", ndim=4, required=False)
    if r is not None:
        ref = design.r()
        if r.shape != ref.shape or not np.allclose(
                r, ref, rtol=0, atol=1e-9 * max(1.0, np.abs(ref).max())):
            raise CubliError(f"{_where(g)}/r does not match lines, amplitudes and phases of "
                             "the design")
    return design


def write_design3d(path: str | Path, design: OrthogonalDesign, force: bool = False) -> Path:
    """Write a multi-input design file (root ``schema``, ``schema_version``, ``/design3d``)."""
    with atomic_output(path, force=force) as tmp:
        with memory_h5(tmp) as fh:  # a full disk: an ordinary error
            fh.attrs["schema"] = DESIGN_SCHEMA
            fh.attrs["schema_version"] = SCHEMA_VERSION
            fh.attrs["fs"] = design.fs
            write_design3d_group(fh, design)
    return Path(path)


def read_any_design(path: str | Path) -> Design | OrthogonalDesign:
    """The design of a design, experiment, corner experiment or FRF file.

    Returns the ``/design3d`` group as an :class:`OrthogonalDesign` when the file has
    one, else the single-input ``/design`` group as a :class:`Design`.
    """
    with open_h5(path, "design") as fh:
        g = safe_child(fh, GROUP, h5py.Group, required=False)
        if g is not None:
            return read_design3d_group(g)
        g = safe_child(fh, "design", h5py.Group, required=False)
        if g is None:
            raise CubliError(f"{path}: no /design or /design3d group (is it a design or "
                             "experiment file?)")
        return read_design_group(g)


def read_design3d(path: str | Path) -> OrthogonalDesign:
    """The ``/design3d`` group of a file (CubliError naming what the file holds instead)."""
    d = read_any_design(path)
    if not isinstance(d, OrthogonalDesign):
        raise CubliError(f"{path}: a single-input design (/design); a multi-input "
                         "experiment needs a /design3d group (cubli-sysid design --inputs 3)")
    return d
