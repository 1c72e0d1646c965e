"""FRF HDF5 files (``/frf``): writer and reader."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np

from cubli_sysid import __version__
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.excitation.orthogonal import OrthogonalDesign
from cubli_sysid.frf.data import DetectionData, FRFData
from cubli_sysid.io.design3d import write_design3d_group
from cubli_sysid.io.files import atomic_output
from cubli_sysid.io.h5safe import _attr, dataset_shape, memory_h5, open_h5, read_array, safe_child
from cubli_sysid.io.hdf5 import (
    FRF_SCHEMA,
    MAX_DESIGN_SAMPLES,
    _json_default,
    json_object_attr,
    write_design_group,
)

#: Schema version of the FRF files written (1: single input, still read).
FRF_SCHEMA_VERSION = 2

#: Schema versions :func:`read_frf` reads.
FRF_SCHEMA_VERSIONS = (1, 2)

# --------------------------------------------------------------------------- FRF


def write_frf(path: str | Path, frf: FRFData, force: bool = False,
              design: Design | OrthogonalDesign | None = None,
              inputs: Sequence[str | Path] = ()) -> Path:
    """Write an FRF file: root schema attributes, group ``/frf``, and the design if given:
    ``/design`` for a single-input design, ``/design3d`` for a multi-input (orthogonal)
    one (:func:`cubli_sysid.io.design3d.read_any_design` reads either back)."""
    with atomic_output(path, force=force, inputs=inputs) as tmp:
        with memory_h5(tmp) as fh:
            fh.attrs["schema"] = FRF_SCHEMA
            fh.attrs["schema_version"] = FRF_SCHEMA_VERSION
            fh.attrs["fs"] = frf.fs
            fh.attrs["tool_version"] = __version__
            if isinstance(design, OrthogonalDesign):
                write_design3d_group(fh, design)
            elif design is not None:
                write_design_group(fh, design)
            g = fh.create_group("frf", track_order=True)
            g.attrs["fs"] = frf.fs
            g.attrs["samples_per_period"] = frf.samples_per_period
            g.attrs["realizations"] = frf.realizations
            g.attrs["periods"] = frf.periods
            g.attrs["outputs"] = np.array(frf.outputs, dtype=h5py.string_dtype())
            g.attrs["inputs"] = np.array(frf.inputs, dtype=h5py.string_dtype())
            g.attrs["quality"] = json.dumps(frf.quality, sort_keys=True, default=_json_default)
            g.create_dataset("f", data=frf.f).attrs["unit"] = "Hz"
            g.create_dataset("lines", data=np.asarray(frf.lines, dtype=np.int64))
            for name in ("G", "var_total", "var_noise", "cov_total", "cov_noise", "U_R", "Y_R"):
                g.create_dataset(name, data=getattr(frf, name))
            for name in ("G_realizations", "spectra_cov_noise", "spectra_cov_total"):
                if getattr(frf, name) is not None:
                    g.create_dataset(name, data=getattr(frf, name))
            if frf.detection is not None:
                det = frf.detection
                dg = g.create_group("detection", track_order=True)
                dg.attrs["signals"] = np.array(det.signals, dtype=h5py.string_dtype())
                dg.create_dataset("lines", data=np.asarray(det.lines, dtype=np.int64))
                dg.create_dataset("f", data=np.asarray(det.f, dtype=float)).attrs["unit"] = "Hz"
                dg.create_dataset("power", data=np.asarray(det.power, dtype=float))
                dg.create_dataset("noise", data=np.asarray(det.noise, dtype=float))
    return Path(path)


def read_frf(path: str | Path) -> FRFData:
    """Read and validate the ``/frf`` group of an FRF file (schema version 1 or 2).

    A version-1 file (single input, arrays without the input axis) is returned in the
    version-2 shapes of :class:`FRFData` with ``nu = 1``; it has no spectra covariances.
    """
    with open_h5(path, "FRF") as fh:
        version = _attr(fh, "schema_version", int, required=False, default=1)
        if version not in FRF_SCHEMA_VERSIONS:
            raise CubliError(f"{path}: FRF schema_version {version}; this version of the "
                             f"tool reads {', '.join(map(str, FRF_SCHEMA_VERSIONS))}")
        g = safe_child(fh, "frf", h5py.Group, required=False)
        if g is None:
            raise CubliError(f"{path}: no /frf group (is it an FRF file from 'estimate'?)")
        head = {"fs": _attr(g, "fs", float),
                "samples_per_period": _attr(g, "samples_per_period", int),
                "realizations": _attr(g, "realizations", int),
                "periods": _attr(g, "periods", int)}
        outputs = _names(path, g, "outputs")
        if version == 1:
            inputs = (_attr(g, "input", str, required=False, default="u"),)
        else:
            inputs = _names(path, g, "inputs")
        _check_frf_size(path, g, head, len(outputs), len(inputs))
        f = read_array(g, "f", ndim=1)
        arrays = (_read_v1 if version == 1 else _read_v2)(g, len(outputs), len(inputs), f.size)
        _check_finite(path, f, arrays)
        _check_lines(path, head, f, arrays)
        quality = json_object_attr(g, "quality", path)
        detection = _read_detection(path, g, head["samples_per_period"])
    try:
        return FRFData(**head, outputs=outputs, inputs=inputs, f=f, quality=quality,
                       detection=detection, **arrays)
    except CubliError as exc:
        raise CubliError(f"{path}:/frf: {exc}") from None


#: Most bytes the arrays of one FRF file may take in memory: 512 MiB (e.g. 3 outputs at
#: over a million lines). Chunked datasets of fill values are tiny on disk, so the sizes
#: are checked against the file's attributes and this budget before anything is read.
MAX_FRF_BYTES = 2**29


_FRF_ARRAYS = ("f", "lines", "G", "Y_R", "var_total", "var_noise", "cov_total", "cov_noise",
               "U_R", "G_realizations", "spectra_cov_noise", "spectra_cov_total")


def _check_frf_size(path: str | Path, g: h5py.Group, head: dict, ny: int, nu: int) -> None:
    """Refuse an ``/frf`` group whose attributes are implausible or whose datasets do not
    fit them or the memory budget, before reading any of its data."""
    N, R, P = head["samples_per_period"], head["realizations"], head["periods"]
    where = f"{path}:/frf"
    if not (math.isfinite(head["fs"]) and head["fs"] > 0):
        raise CubliError(f"{where}: attribute 'fs' is {head['fs']}; it must be > 0 Hz")
    for name, v in (("samples_per_period", N), ("realizations", R), ("periods", P)):
        if v < 1:
            raise CubliError(f"{where}: attribute {name!r} is {v}; it must be >= 1")
    if R * P * N > MAX_DESIGN_SAMPLES:
        raise CubliError(f"{where}: R P N = {R} x {P} x {N} samples is more than this tool "
                         f"handles ({MAX_DESIGN_SAMPLES})")
    shape = dataset_shape(g, "f")
    if len(shape) != 1:
        raise CubliError(f"{where}/f: expected 1-D data, got shape {shape}")
    F = shape[0]
    if not 1 <= F < N / 2:
        raise CubliError(f"{where}/f: {F} lines, but an FRF of N = {N} samples per period "
                         f"has 1 to {math.ceil(N / 2) - 1} (lines below N/2)")
    Gr = dataset_shape(g, "G_realizations", required=False)
    if Gr is not None and Gr[0] != R:
        raise CubliError(f"{where}/G_realizations: {Gr[0]} realizations, but attribute "
                         f"'realizations' is {R}")
    total = sum(_memory_bytes(g, name) for name in _FRF_ARRAYS)
    if total > MAX_FRF_BYTES:
        raise CubliError(f"{where}: its arrays would take {total / 2**20:.0f} MiB in memory, "
                         f"more than this tool reads ({MAX_FRF_BYTES // 2**20} MiB; "
                         f"{ny} output(s), {nu} input(s), {F} lines)")


def _memory_bytes(g: h5py.Group, name: str) -> int:
    """Bytes of dataset ``name`` once read as float64 / complex128 (0 if absent)."""
    ds = safe_child(g, name, h5py.Dataset, required=False)
    if ds is None:
        return 0
    complex_ = ds.dtype.kind == "c" or ds.dtype.names is not None
    return int(ds.size) * (16 if complex_ else 8)


def _check_lines(path: str | Path, head: dict, f: np.ndarray, arrays: dict) -> None:
    """Lines increasing between 1 and N/2, frequencies ``lines fs / N``, variances >= 0."""
    lines, N, fs = arrays["lines"], head["samples_per_period"], head["fs"]
    where = f"{path}:/frf"
    if np.any(np.diff(lines) <= 0) or lines[0] < 1 or lines[-1] >= N / 2:
        raise CubliError(f"{where}/lines: DFT bins must increase between 1 and N/2 = {N / 2:g}"
                         f" (got {lines[0]} .. {lines[-1]})")
    expect = lines * (fs / N)
    bad = np.flatnonzero(np.abs(f - expect) > 1e-9 * np.abs(expect))
    if bad.size:
        k = int(bad[0])
        raise CubliError(f"{where}/f: {f[k]:g} Hz at line {k} is not lines fs / N = "
                         f"{expect[k]:g} Hz ({bad.size} line(s) differ)")
    for name in ("var_total", "var_noise"):
        neg = np.argwhere(arrays[name] < 0)
        if neg.size:
            k = int(neg[0][-1])
            raise CubliError(f"{where}/{name}: negative variance at line {k} ({f[k]:g} Hz); "
                             "re-estimate the FRF")


def _names(path: str | Path, g: h5py.Group, attr: str) -> tuple[str, ...]:
    """A string-array attribute of ``/frf`` (outputs, inputs) as a tuple."""
    v = g.attrs.get(attr)
    if v is None:
        raise CubliError(f"{path}:/frf: missing attribute {attr!r}")
    names = _name_tuple(path, "/frf", attr, v)
    if not names:
        raise CubliError(f"{path}:/frf: attribute {attr!r} is empty")
    return names


def _name_tuple(path: str | Path, where: str, attr: str, v) -> tuple[str, ...]:
    """A string (or string-array) attribute as a tuple of distinct, non-empty names."""
    items = np.atleast_1d(v)
    if items.ndim != 1 or not all(isinstance(o, (str, bytes)) for o in items):
        raise CubliError(f"{path}:{where}: attribute {attr!r} must be a list of names")
    names = tuple(o.decode("utf-8", "replace") if isinstance(o, bytes) else o for o in items)
    if any(not n.strip() for n in names) or len(set(names)) != len(names):
        raise CubliError(f"{path}:{where}: attribute {attr!r} has empty or repeated names "
                         f"({', '.join(map(repr, names))[:80]})")
    return names


def _read_v2(g: h5py.Group, ny: int, nu: int, F: int) -> dict:
    """The arrays of a version-2 ``/frf`` group, shapes checked."""
    n = ny * nu
    a = {"lines": read_array(g, "lines", ndim=1, kind="i", shape=(F,))}
    for name in ("G", "Y_R"):
        a[name] = read_array(g, name, ndim=3, kind="c", shape=(ny, nu, F))
    for name in ("var_total", "var_noise"):
        a[name] = read_array(g, name, ndim=3, shape=(ny, nu, F))
    for name in ("cov_total", "cov_noise"):
        a[name] = read_array(g, name, ndim=3, kind="c", shape=(F, n, n))
    a["U_R"] = read_array(g, "U_R", ndim=3, kind="c", shape=(nu, nu, F))
    a["G_realizations"] = read_array(g, "G_realizations", ndim=4, kind="c",
                                     shape=(None, ny, nu, F), required=False)
    for name in ("spectra_cov_noise", "spectra_cov_total"):
        a[name] = read_array(g, name, ndim=4, kind="c", shape=(F, nu, nu + ny, nu + ny),
                             required=False)
    return a


def _read_v1(g: h5py.Group, ny: int, nu: int, F: int) -> dict:
    """The arrays of a version-1 (single-input) ``/frf`` group, in version-2 shapes."""
    a = {"lines": read_array(g, "lines", ndim=1, kind="i", shape=(F,))}
    a["G"] = read_array(g, "G", ndim=2, kind="c", shape=(ny, F))[:, None]
    a["Y_R"] = read_array(g, "Y_R", ndim=2, kind="c", shape=(ny, F))[:, None]
    for name in ("var_total", "var_noise"):
        a[name] = read_array(g, name, ndim=2, shape=(ny, F))[:, None]
    for name in ("cov_total", "cov_noise"):
        a[name] = read_array(g, name, ndim=3, kind="c", shape=(F, ny, ny))
    a["U_R"] = read_array(g, "U_R", ndim=1, kind="c", shape=(F,))[None, None]
    Gr = read_array(g, "G_realizations", ndim=3, kind="c", shape=(None, ny, F),
                    required=False)
    a["G_realizations"] = None if Gr is None else Gr[:, :, None]
    return a


def _check_finite(path: str | Path, f: np.ndarray, arrays: dict) -> None:
    """Refuse non-finite frequencies, FRFs, variances or spectra, naming the first line."""
    for name, arr in (("f", f), *((k, arrays[k]) for k in
                                  ("G", "var_total", "var_noise", "U_R", "Y_R"))):
        bad = ~np.isfinite(arr)
        if bad.any():
            col = np.argwhere(bad)[0][-1]
            raise CubliError(
                f"{path}:/frf/{name}: {int(bad.sum())} non-finite (NaN/inf) value(s), "
                f"first at line {col} ({f[col] if np.isfinite(f[col]) else 'nan'} Hz); "
                "re-estimate the FRF")


def _read_detection(path: str | Path, g: h5py.Group, N: int) -> DetectionData | None:
    """The optional ``/frf/detection`` group (detection-line power and noise)."""
    dg = safe_child(g, "detection", h5py.Group, required=False)
    if dg is None:
        return None
    sig = dg.attrs.get("signals")
    if sig is None:
        raise CubliError(f"{path}:/frf/detection: missing attribute 'signals'")
    signals = _name_tuple(path, "/frf/detection", "signals", sig)
    shape = dataset_shape(dg, "lines")
    if len(shape) != 1 or shape[0] >= N / 2:
        raise CubliError(f"{path}:/frf/detection/lines: shape {shape}; expected fewer than "
                         f"N/2 = {N / 2:g} lines")
    lines = read_array(dg, "lines", ndim=1, kind="i")
    if lines.size and (np.any(np.diff(lines) <= 0) or lines[0] < 1 or lines[-1] >= N / 2):
        raise CubliError(f"{path}:/frf/detection/lines: DFT bins must increase between 1 "
                         f"and N/2 = {N / 2:g}")
    D = lines.size
    f = read_array(dg, "f", ndim=1, shape=(D,))
    power = read_array(dg, "power", ndim=2, shape=(len(signals), D))
    noise = read_array(dg, "noise", ndim=2, shape=(len(signals), D))
    for name, arr in (("f", f), ("power", power), ("noise", noise)):
        if not np.all(np.isfinite(arr)) or (name != "f" and np.any(arr < 0)):
            raise CubliError(f"{path}:/frf/detection/{name}: non-finite or negative values; "
                             "re-estimate the FRF")
    return DetectionData(lines=np.asarray(lines, dtype=np.int64), f=f, signals=signals,
                         power=power, noise=noise)
