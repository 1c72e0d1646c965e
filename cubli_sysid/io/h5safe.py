"""Reading untrusted HDF5 files safely: bounded arrays, checked attributes."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from pathlib import Path

import h5py
import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.io.files import check_input_file

#: Largest number of elements one dataset may have before the reader refuses it: 2**27
#: (1 GiB of float64, over 30 days of one signal at 50 Hz). A compressed dataset of
#: constant values is tiny on disk, so the size must be checked before reading.
MAX_ELEMENTS = 2**27


# --------------------------------------------------------------------------- safe reading


@contextlib.contextmanager
def open_h5(path: str | Path, what: str = "HDF5") -> Iterator[h5py.File]:
    """Open an HDF5 file read-only, turning every failure into a one-line CubliError."""
    p = check_input_file(path, what)
    try:
        fh = h5py.File(p, "r")
    except OSError as exc:
        msg = str(exc).split("(")[-1].rstrip(")") if "(" in str(exc) else str(exc)
        raise CubliError(f"{p}: not a readable HDF5 file ({msg})") from None
    try:
        yield fh
    except (KeyError, ValueError, TypeError, OSError, RuntimeError) as exc:
        # h5py raises these for corrupt files met while reading
        if isinstance(exc, CubliError):
            raise
        raise CubliError(f"{p}: corrupt or unreadable HDF5 content ({exc})") from None
    finally:
        fh.close()


def _where(obj: h5py.HLObject) -> str:
    return f"{Path(obj.file.filename).name}:{obj.name}"


def safe_child(group: h5py.Group, name: str, kind: type | None = None, required: bool = True):
    """Get ``group[name]`` refusing soft/external links, external storage and VDS."""
    link = group.get(name, getlink=True)
    if link is None:
        if required:
            raise CubliError(f"{_where(group)}: missing {name!r}")
        return None
    if isinstance(link, (h5py.ExternalLink, h5py.SoftLink)):
        raise CubliError(f"{_where(group)}/{name}: links are not accepted (refusing to follow)")
    obj = group[name]
    if kind is not None and not isinstance(obj, kind):
        want = "group" if kind is h5py.Group else "dataset"
        raise CubliError(f"{_where(obj)}: expected a {want}")
    if isinstance(obj, h5py.Dataset):
        if obj.is_virtual:
            raise CubliError(f"{_where(obj)}: virtual datasets are not accepted")
        if obj.external:
            raise CubliError(f"{_where(obj)}: external raw storage is not accepted")
    return obj


def read_array(
    group: h5py.Group,
    name: str,
    ndim: int | None = None,
    kind: str = "f",
    shape: Sequence[int | None] | None = None,
    required: bool = True,
) -> np.ndarray | None:
    """Read a dataset after checking links, storage, rank, dtype kind and size.

    Parameters
    ----------
    group : h5py.Group
    name : str
    ndim : int, optional
        Required rank.
    kind : str
        Accepted numpy dtype kinds: ``"f"`` real (ints accepted and converted),
        ``"c"`` complex (real accepted), ``"i"`` integer.
    shape : sequence, optional
        Required shape, ``None`` entries free.
    """
    ds = safe_child(group, name, h5py.Dataset, required=required)
    if ds is None:
        return None
    where = _where(ds)
    if ndim is not None and ds.ndim != ndim:
        raise CubliError(f"{where}: expected {ndim}-D data, got shape {ds.shape}")
    if shape is not None:
        for want, got in zip(shape, ds.shape, strict=False):
            if want is not None and want != got:
                raise CubliError(f"{where}: expected shape {tuple(shape)}, got {ds.shape}")
    if ds.size > MAX_ELEMENTS:
        raise CubliError(f"{where}: {ds.size} elements is more than this tool reads")
    dk = ds.dtype.kind
    ok = {"f": "fiu", "c": "cfiu", "i": "iu"}[kind]
    if dk not in ok or ds.dtype.names is not None and kind != "c":
        if kind == "c" and ds.dtype.names is not None and set(ds.dtype.names) >= {"r", "i"}:
            pass  # compound complex (h5py default for complex writes it natively anyway)
        else:
            raise CubliError(f"{where}: expected {'numeric' if kind != 'c' else 'complex'} "
                             f"data, got dtype {ds.dtype}")
    data = ds[()]
    if kind == "f":
        return np.asarray(data, dtype=np.float64)
    if kind == "c":
        return np.asarray(data, dtype=np.complex128)
    return np.asarray(data, dtype=np.int64)


def _attr(obj: h5py.HLObject, name: str, typ: type, required: bool = True, default=None):
    if name not in obj.attrs:
        if required:
            raise CubliError(f"{_where(obj)}: missing attribute {name!r}")
        return default
    v = obj.attrs[name]
    try:
        if typ is str:
            if isinstance(v, bytes):
                return v.decode("utf-8", "replace")
            return str(v)
        if typ is int:
            if np.ndim(v) != 0 or float(v) != int(v):
                raise ValueError
            return int(v)
        if typ is float:
            fv = float(v)
            return fv
    except (TypeError, ValueError):
        raise CubliError(f"{_where(obj)}: attribute {name!r} is not a {typ.__name__}") from None
    return v
