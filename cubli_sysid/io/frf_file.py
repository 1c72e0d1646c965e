"""FRF HDF5 files (``/frf``): writer and reader."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np

from cubli_sysid import __version__
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.frf.data import DetectionData, FRFData
from cubli_sysid.io.files import atomic_output
from cubli_sysid.io.h5safe import _attr, open_h5, read_array, safe_child
from cubli_sysid.io.hdf5 import FRF_SCHEMA, _json_default, write_design_group

#: Schema version of the FRF files written (1: single input, still read).
FRF_SCHEMA_VERSION = 2

#: Schema versions :func:`read_frf` reads.
FRF_SCHEMA_VERSIONS = (1, 2)

# --------------------------------------------------------------------------- FRF


def write_frf(path: str | Path, frf: FRFData, force: bool = False,
              design: Design | None = None, inputs: Sequence[str | Path] = ()) -> Path:
    """Write an FRF file: root schema attributes, group ``/frf`` (and ``/design`` if given)."""
    with atomic_output(path, force=force, inputs=inputs) as tmp:
        with h5py.File(tmp, "w", track_order=True) as fh:
            fh.attrs["schema"] = FRF_SCHEMA
            fh.attrs["schema_version"] = FRF_SCHEMA_VERSION
            fh.attrs["fs"] = frf.fs
            fh.attrs["tool_version"] = __version__
            if design is not None:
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
        f = read_array(g, "f", ndim=1)
        arrays = (_read_v1 if version == 1 else _read_v2)(g, len(outputs), len(inputs), f.size)
        _check_finite(path, f, arrays)
        try:
            quality = json.loads(_attr(g, "quality", str, required=False, default="{}"))
        except json.JSONDecodeError:
            quality = {}
        detection = _read_detection(path, g)
    try:
        return FRFData(**head, outputs=outputs, inputs=inputs, f=f, quality=quality,
                       detection=detection, **arrays)
    except CubliError as exc:
        raise CubliError(f"{path}:/frf: {exc}") from None


def _names(path: str | Path, g: h5py.Group, attr: str) -> tuple[str, ...]:
    """A string-array attribute of ``/frf`` (outputs, inputs) as a tuple."""
    v = g.attrs.get(attr)
    if v is None:
        raise CubliError(f"{path}:/frf: missing attribute {attr!r}")
    names = tuple(o.decode() if isinstance(o, bytes) else str(o) for o in np.atleast_1d(v))
    if not names:
        raise CubliError(f"{path}:/frf: attribute {attr!r} is empty")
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


def _read_detection(path: str | Path, g: h5py.Group) -> DetectionData | None:
    """The optional ``/frf/detection`` group (detection-line power and noise)."""
    dg = safe_child(g, "detection", h5py.Group, required=False)
    if dg is None:
        return None
    sig = dg.attrs.get("signals")
    if sig is None:
        raise CubliError(f"{path}:/frf/detection: missing attribute 'signals'")
    signals = tuple(s.decode() if isinstance(s, bytes) else str(s) for s in np.atleast_1d(sig))
    lines = read_array(dg, "lines", ndim=1, kind="i")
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
