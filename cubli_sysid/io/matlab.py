"""MATLAB MAT-files: version 5 (scipy.io) and version 7.3 (HDF5, written with h5py).

:func:`write_mat` writes a flat set of variables: real or complex double arrays, text
(``char``) and lists of text (cell arrays of ``char``, as ``InputName`` wants). Arrays keep
their index meaning: numpy ``a[i, j, k]`` is MATLAB ``a(i+1, j+1, k+1)``, and a 1-D array
becomes a column. :func:`frf_variables` is the FRF's layout (docs/export.md), which
``idfrd(G, 2*pi*f, 1/fs)`` takes directly.

Version 7.3 follows MATLAB's own layout: a 512-byte user block holding the 128-byte MAT
header (text, version 0x0200, endian indicator ``IM``), then HDF5 with one dataset per
variable, dimensions reversed (MATLAB is column-major), an ASCII ``MATLAB_class``
attribute (``double``, ``char``, ``cell``), complex numbers as a compound of ``real`` and
``imag``, text as uint16 with ``MATLAB_int_decode = 2``, and the elements of a cell array
in the group ``/#refs#``, referenced by object references.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.frf.data import FRFData
from cubli_sysid.io.files import write_bytes_durably

#: MAT-file versions :func:`write_mat` writes.
MAT_VERSIONS = ("5", "7.3")

#: Size of the user block before the HDF5 data of a version 7.3 file [bytes].
USERBLOCK = 512


def _check_variables(variables: Mapping[str, object]) -> None:
    for name, value in variables.items():
        if not (name.isidentifier() and name[0].isalpha() and len(name) <= 63):
            raise CubliError(f"{name!r} is not a MATLAB variable name")
        if isinstance(value, str) or (isinstance(value, (list, tuple))
                                      and all(isinstance(v, str) for v in value)):
            continue
        a = np.asarray(value)
        if a.dtype.kind not in "fciub":
            raise CubliError(f"variable {name}: cannot store dtype {a.dtype} in a MAT-file")


def _v5_value(value: object) -> object:
    if isinstance(value, str):
        return value
    if isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
        cell = np.empty((len(value), 1), dtype=object)
        for i, v in enumerate(value):
            cell[i, 0] = v
        return cell
    a = np.asarray(value)
    return a.astype(complex if a.dtype.kind == "c" else float)


def write_mat_v5(path: str | os.PathLike[str], variables: Mapping[str, object]) -> None:
    """Write ``variables`` as a version 5 MAT-file (``scipy.io.savemat``; not atomic)."""
    import scipy.io

    _check_variables(variables)
    data = {k: _v5_value(v) for k, v in variables.items()}
    scipy.io.savemat(path, data, appendmat=False, format="5", oned_as="column",
                     do_compression=True)


# ---- version 7.3


def mat73_header(text: str = "MATLAB 7.3 MAT-file, Platform: GLNXA64, "
                             "Created by: cubli-sysid, HDF5 schema 1.00 .") -> bytes:
    """The 128-byte header at the start of a version 7.3 MAT-file.

    116 bytes of descriptive text (padded with spaces), 8 bytes of subsystem offset (zero),
    the version ``0x0200`` and the endian indicator ``IM`` (little-endian).
    """
    t = text.encode("ascii")
    if len(t) > 116:
        raise CubliError("MAT header text longer than 116 bytes")
    return t.ljust(116, b" ") + b"\x00" * 8 + b"\x00\x02" + b"IM"


def _class_attr(obj, cls: str) -> None:
    obj.attrs.create("MATLAB_class", np.bytes_(cls))


def _h5_char(parent, name: str, text: str):
    codes = np.array([ord(c) for c in text], dtype=np.uint16)
    if codes.size == 0:  # MATLAB's empty: the dimensions as data, MATLAB_empty = 1
        ds = parent.create_dataset(name, data=np.array([0, 0], dtype=np.uint64))
        _class_attr(ds, "char")
        ds.attrs.create("MATLAB_empty", np.uint8(1))
        return ds
    if any(c > 0xFFFF for c in map(ord, text)):
        raise CubliError(f"text {text!r}: characters outside the basic plane")
    ds = parent.create_dataset(name, data=codes.reshape(-1, 1))  # 1 x n char, reversed
    _class_attr(ds, "char")
    ds.attrs.create("MATLAB_int_decode", np.int32(2))
    return ds


def _h5_numeric(parent, name: str, value: object):
    import h5py  # noqa: F401  (h5py owns the file)

    a = np.asarray(value)
    if a.ndim == 0:
        a = a.reshape(1, 1)
    elif a.ndim == 1:
        a = a.reshape(-1, 1)  # a column, as oned_as="column"
    stored = np.ascontiguousarray(a.T)  # reversed dimensions: MATLAB is column-major
    if a.dtype.kind == "c":
        ctype = np.dtype([("real", "<f8"), ("imag", "<f8")])
        data = np.empty(stored.shape, dtype=ctype)
        data["real"], data["imag"] = stored.real, stored.imag
    else:
        data = stored.astype("<f8")
    ds = parent.create_dataset(name, data=data)
    _class_attr(ds, "double")
    return ds


def _h5_cell(fh, parent, name: str, items: Sequence[str]):
    import h5py

    refs = fh.require_group("#refs#")
    out = np.empty((1, len(items)), dtype=h5py.ref_dtype)  # n x 1 cell, reversed
    for i, text in enumerate(items):
        key = f"{name}_{i}"
        out[0, i] = _h5_char(refs, key, text).ref
    ds = parent.create_dataset(name, data=out, dtype=h5py.ref_dtype)
    _class_attr(ds, "cell")
    return ds


def write_mat_v73(path: str | os.PathLike[str], variables: Mapping[str, object]) -> None:
    """Write ``variables`` as a version 7.3 MAT-file (HDF5 with MATLAB's layout; not atomic).

    Numbers are stored as double, complex as the ``real``/``imag`` compound, text as
    ``char``, lists of text as ``cell`` (see the module docstring).
    """
    import h5py

    _check_variables(variables)
    buf = io.BytesIO()  # built in memory: a full disk is an OSError, not an HDF5 crash
    with h5py.File(buf, "w", userblock_size=USERBLOCK, libver="earliest") as fh:
        for name, value in variables.items():
            if isinstance(value, str):
                _h5_char(fh, name, value)
            elif isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
                _h5_cell(fh, fh, name, value)
            else:
                _h5_numeric(fh, name, value)
    data = buf.getbuffer()
    data[:USERBLOCK] = mat73_header().ljust(USERBLOCK, b"\x00")
    write_bytes_durably(path, data)


def write_mat(path: str | os.PathLike[str], variables: Mapping[str, object],
              version: str = "5") -> None:
    """Write a MAT-file of ``version`` ``"5"`` or ``"7.3"`` (not atomic: give the temporary
    path of :func:`~cubli_sysid.io.files.atomic_output`)."""
    if version == "5":
        write_mat_v5(path, variables)
    elif version == "7.3":
        write_mat_v73(path, variables)
    else:
        raise CubliError(f"MAT-file version {version!r}: use one of {', '.join(MAT_VERSIONS)}")


# ---- the FRF's variables


def _unit(output_unit: str, input_unit: str) -> str:
    if not (output_unit and input_unit):
        return ""  # unknown
    num = f"({output_unit})" if "/" in output_unit else output_unit
    return f"{num}/{input_unit}"


#: Units of the corner's signals (``u1``, ``omega_h2``... take the unit of ``u``,
#: ``omega_h``: their name without the trailing digits).
_EXTRA_UNITS = {"beta": "rad", "gamma": "rad"}


def _signal_unit(units: Mapping[str, str], name: str) -> str:
    base = name.rstrip("0123456789")
    return units.get(name) or units.get(base) or _EXTRA_UNITS.get(base, "")


def frf_variables(frf: FRFData, units: Mapping[str, str] | None = None,
                  source: str = "") -> dict[str, object]:
    """The MATLAB variables of an FRF (layout in docs/export.md).

    Parameters
    ----------
    frf : FRFData
    units : mapping signal -> unit, optional
        Units of the inputs and outputs (default: the experiment's signal units, else "").
    source : str
        Name of the FRF file, recorded in ``Notes``.

    Returns
    -------
    dict
        ``G`` (ny x nu x F complex), ``f`` (F x 1) [Hz], ``w`` = 2 pi f [rad/s], ``fs``
        [Hz], ``Ts`` = 1/fs [s], ``var_total``, ``var_noise`` (ny x nu x F),
        ``cov_total``, ``cov_noise`` (ny nu x ny nu x F: the covariance of ``G(:,:,k)(:)``
        at line k), ``CovarianceData`` (ny x nu x F x 2 x 2, the covariance of the real and
        imaginary parts from ``var_total``, circular errors, as ``idfrd`` takes it),
        ``U_R``, ``Y_R``, ``lines``, ``samples_per_period``, ``realizations``, ``periods``,
        ``InputName``, ``OutputName``, ``InputUnit``, ``OutputUnit`` (cell columns),
        ``ResponseUnit`` (ny x nu as a cell column, column-major) and ``Notes``.
    """
    from cubli_sysid.experiment import SIGNAL_UNITS

    u = dict(SIGNAL_UNITS)
    u.update(units or {})
    ny, nu, F = frf.ny, frf.nu, frf.f.size
    cd = np.zeros((ny, nu, F, 2, 2))
    cd[..., 0, 0] = cd[..., 1, 1] = 0.5 * np.asarray(frf.var_total, dtype=float)
    out_units = [_signal_unit(u, o) for o in frf.outputs]
    in_units = [_signal_unit(u, i) for i in frf.inputs]
    resp = [_unit(out_units[i], in_units[j]) for j in range(nu) for i in range(ny)]
    origin = f" from {source}" if source else ""
    return {
        "G": np.asarray(frf.G, dtype=complex),
        "f": np.asarray(frf.f, dtype=float),
        "w": 2 * np.pi * np.asarray(frf.f, dtype=float),
        "fs": float(frf.fs),
        "Ts": 1.0 / float(frf.fs),
        "var_total": np.asarray(frf.var_total, dtype=float),
        "var_noise": np.asarray(frf.var_noise, dtype=float),
        "cov_total": np.moveaxis(np.asarray(frf.cov_total, dtype=complex), 0, -1),
        "cov_noise": np.moveaxis(np.asarray(frf.cov_noise, dtype=complex), 0, -1),
        "CovarianceData": cd,
        "U_R": np.asarray(frf.U_R, dtype=complex),
        "Y_R": np.asarray(frf.Y_R, dtype=complex),
        "lines": np.asarray(frf.lines, dtype=float),
        "samples_per_period": float(frf.samples_per_period),
        "realizations": float(frf.realizations),
        "periods": float(frf.periods),
        "InputName": list(frf.inputs),
        "OutputName": list(frf.outputs),
        "InputUnit": in_units,
        "OutputUnit": out_units,
        "ResponseUnit": resp,
        "Notes": (f"FRF estimated by cubli-sysid (paper eqs. 26-30){origin}; numpy FFT "
                  "sign: G = C (zI - A_d)^-1 B_d at z = exp(j w Ts)"),
    }


def write_frf_mat(path: str | Path, frf: FRFData, version: str = "5",
                  source: str = "") -> None:
    """Write an FRF as a MAT-file of ``version`` (not atomic; see :func:`write_mat`)."""
    write_mat(path, frf_variables(frf, source=source), version)
