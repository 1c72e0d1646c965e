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
from cubli_sysid.io.hdf5 import FRF_SCHEMA, SCHEMA_VERSION, _json_default, write_design_group

# --------------------------------------------------------------------------- FRF


def write_frf(path: str | Path, frf: FRFData, force: bool = False,
              design: Design | None = None, inputs: Sequence[str | Path] = ()) -> Path:
    """Write an FRF file: root schema attributes, group ``/frf`` (and ``/design`` if given)."""
    with atomic_output(path, force=force, inputs=inputs) as tmp:
        with h5py.File(tmp, "w", track_order=True) as fh:
            fh.attrs["schema"] = FRF_SCHEMA
            fh.attrs["schema_version"] = SCHEMA_VERSION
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
            g.attrs["input"] = frf.input
            g.attrs["quality"] = json.dumps(frf.quality, sort_keys=True, default=_json_default)
            g.create_dataset("f", data=frf.f).attrs["unit"] = "Hz"
            g.create_dataset("lines", data=np.asarray(frf.lines, dtype=np.int64))
            for name in ("G", "var_total", "var_noise", "cov_total", "cov_noise", "U_R", "Y_R"):
                g.create_dataset(name, data=getattr(frf, name))
            if frf.G_realizations is not None:
                g.create_dataset("G_realizations", data=frf.G_realizations)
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
    """Read and validate the ``/frf`` group of an FRF file."""
    with open_h5(path, "FRF") as fh:
        g = safe_child(fh, "frf", h5py.Group, required=False)
        if g is None:
            raise CubliError(f"{path}: no /frf group (is it an FRF file from 'estimate'?)")
        fs = _attr(g, "fs", float)
        N = _attr(g, "samples_per_period", int)
        R = _attr(g, "realizations", int)
        P = _attr(g, "periods", int)
        outs = g.attrs.get("outputs")
        if outs is None:
            raise CubliError(f"{path}:/frf: missing attribute 'outputs'")
        outputs = tuple(o.decode() if isinstance(o, bytes) else str(o) for o in np.atleast_1d(outs))
        ny = len(outputs)
        f = read_array(g, "f", ndim=1)
        F = f.size
        lines = read_array(g, "lines", ndim=1, kind="i", shape=(F,))
        G = read_array(g, "G", ndim=2, kind="c", shape=(ny, F))
        vt = read_array(g, "var_total", ndim=2, shape=(ny, F))
        vn = read_array(g, "var_noise", ndim=2, shape=(ny, F))
        ct = read_array(g, "cov_total", ndim=3, kind="c", shape=(F, ny, ny))
        cn = read_array(g, "cov_noise", ndim=3, kind="c", shape=(F, ny, ny))
        U_R = read_array(g, "U_R", ndim=1, kind="c", shape=(F,))
        Y_R = read_array(g, "Y_R", ndim=2, kind="c", shape=(ny, F))
        Gr = read_array(g, "G_realizations", ndim=3, kind="c", shape=(None, ny, F),
                        required=False)
        for name, arr in (("f", f), ("G", G), ("var_total", vt), ("var_noise", vn),
                          ("U_R", U_R), ("Y_R", Y_R)):
            bad = ~np.isfinite(arr)
            if bad.any():
                col = np.argwhere(bad)[0][-1]
                raise CubliError(
                    f"{path}:/frf/{name}: {int(bad.sum())} non-finite (NaN/inf) value(s), "
                    f"first at line {col} ({f[col] if np.isfinite(f[col]) else 'nan'} Hz); "
                    "re-estimate the FRF")
        inp = _attr(g, "input", str, required=False, default="u")
        try:
            quality = json.loads(_attr(g, "quality", str, required=False, default="{}"))
        except json.JSONDecodeError:
            quality = {}
        detection = _read_detection(path, g)
    return FRFData(fs=fs, samples_per_period=N, realizations=R, periods=P, outputs=outputs,
                   lines=lines, f=f, G=G, var_total=vt, var_noise=vn, cov_total=ct,
                   cov_noise=cn, U_R=U_R, Y_R=Y_R, G_realizations=Gr, input=inp,
                   quality=quality, detection=detection)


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
