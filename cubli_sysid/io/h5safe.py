"""HDF5 safely: reading untrusted files (bounded arrays, checked attributes) and writing
files built in memory (so that a full disk is an ordinary error)."""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import h5py
import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.io.files import check_input_file, write_bytes_durably

#: Largest number of elements one dataset may have before the reader refuses it: 2**27
#: (1 GiB of float64, over 30 days of one signal at 50 Hz). A compressed dataset of
#: constant values is tiny on disk, so the size must be checked before reading.
MAX_ELEMENTS = 2**27


# --------------------------------------------------------------------------- writing


@contextlib.contextmanager
def memory_h5(path: str | os.PathLike[str], track_order: bool = True) -> Iterator[h5py.File]:
    """An HDF5 file built in memory and written to ``path`` in one pass when the block
    completes (nothing is written if it raises).

    HDF5's own file driver fails badly on a full disk (errors raised while its objects are
    freed, even a crash); here the library writes to memory, and the file's bytes reach the
    disk through :func:`cubli_sysid.io.files.write_bytes_durably`, where ``ENOSPC`` or a
    file-size limit is an ordinary :class:`OSError`. It costs memory of about the file's
    size while the bytes are written. ``path`` is normally the temporary file of
    :func:`cubli_sysid.io.files.atomic_output`.
    """
    buf = io.BytesIO()
    with h5py.File(buf, "w", track_order=track_order) as fh:
        yield fh
    write_bytes_durably(path, buf.getbuffer())


# --------------------------------------------------------------------------- safe reading


#: Files up to this size [bytes] have their global heaps checked before HDF5 reads them.
HEAP_CHECK_MAX_BYTES = 256 * 2**20


def check_global_heaps(path: str | Path, max_bytes: int = HEAP_CHECK_MAX_BYTES) -> None:
    """Refuse a file whose HDF5 global heap (where variable-length strings live) would make
    the HDF5 library loop forever.

    The library walks a heap collection (signature ``GCOL``, version 1, then its size and
    objects of a 16-byte header each: index, reference count, reserved, size) by each
    object's size; a damaged size can land the walk on a free-space object of size 0,
    which does not advance, and the read of any string attribute then never returns. This
    walk is the library's own, with that case refused. Files larger than ``max_bytes``
    are not scanned (their heaps are rarely within reach of a reader's attributes).

    Raises
    ------
    CubliError
        ``FILE: damaged HDF5 global heap at byte N ...``.
    """
    import mmap

    p = Path(path)
    try:
        st = p.stat()
        key = (str(p.resolve()), st.st_size, st.st_mtime_ns, st.st_ino)
        if key in _HEAPS_CHECKED or not 0 < st.st_size <= max_bytes:
            return
        with open(p, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as m:
            at = m.find(b"GCOL")
            while at >= 0:
                _walk_heap(m, at, st.st_size, p)
                at = m.find(b"GCOL", at + 4)
        _HEAPS_CHECKED.add(key)  # sniffers and the reader of one command scan a file once
    except (OSError, ValueError):
        return  # unreadable: the HDF5 open that follows says so


_HEAPS_CHECKED: set[tuple] = set()


def heaps_ok(path: str | Path) -> bool:
    """:func:`check_global_heaps` as a test for file sniffers (False: leave the file to the
    reader, which refuses it by name)."""
    try:
        check_global_heaps(path)
    except CubliError:
        return False
    return True


def _walk_heap(m, at: int, size: int, p: Path) -> None:  # noqa: ANN001
    if at + 16 > size or m[at + 4] != 1:
        return  # not a version-1 collection header
    end = min(at + int.from_bytes(m[at + 8:at + 16], "little"), size)
    q = at + 16
    while q < end:
        if q + 16 > end:  # too small for an object header: free space to the end
            return
        idx = int.from_bytes(m[q:q + 2], "little")
        obj = int.from_bytes(m[q + 8:q + 16], "little")
        # the library's pointer arithmetic is 64-bit: a size near 2**64 wraps to 0 or back
        need = (16 + ((obj + 7) & ~7) if idx else obj) % 2**64
        if need == 0 or need >= 2**63:
            raise CubliError(f"{p}: damaged HDF5 global heap at byte {at} (the object at byte "
                             f"{q} has a size the HDF5 library would loop on forever); the "
                             "file is corrupt")
        q += need


@contextlib.contextmanager
def open_h5(path: str | Path, what: str = "HDF5") -> Iterator[h5py.File]:
    """Open an HDF5 file read-only, turning every failure into a one-line CubliError."""
    p = check_input_file(path, what)
    check_global_heaps(p)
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


def dataset_shape(group: h5py.Group, name: str, required: bool = True
                  ) -> tuple[int, ...] | None:
    """Shape of dataset ``group[name]`` (links refused as by :func:`safe_child`), read from
    its header only: nothing of its data is read."""
    ds = safe_child(group, name, h5py.Dataset, required=required)
    return None if ds is None else tuple(int(n) for n in ds.shape)


def read_array(
    group: h5py.Group,
    name: str,
    ndim: int | None = None,
    kind: str = "f",
    shape: Sequence[int | None] | None = None,
    required: bool = True,
    max_elements: int = MAX_ELEMENTS,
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
    max_elements : int
        Largest size accepted (checked before reading; default :data:`MAX_ELEMENTS`).
    """
    ds = safe_child(group, name, h5py.Dataset, required=required)
    if ds is None:
        return None
    # (the dataset's name for the messages is made only for an error: it costs HDF5 calls)
    if ndim is not None and ds.ndim != ndim:
        raise CubliError(f"{_where(ds)}: expected {ndim}-D data, got shape {ds.shape}")
    if shape is not None:
        for want, got in zip(shape, ds.shape, strict=False):
            if want is not None and want != got:
                raise CubliError(f"{_where(ds)}: expected shape {tuple(shape)}, got {ds.shape}")
    if ds.size > max_elements:
        raise CubliError(f"{_where(ds)}: {ds.size} elements is more than this tool reads")
    dk = ds.dtype.kind
    ok = {"f": "fiu", "c": "cfiu", "i": "iu"}[kind]
    if dk not in ok or ds.dtype.names is not None and kind != "c":
        if kind == "c" and ds.dtype.names is not None and set(ds.dtype.names) >= {"r", "i"}:
            pass  # compound complex (h5py default for complex writes it natively anyway)
        else:
            raise CubliError(f"{_where(ds)}: expected {'numeric' if kind != 'c' else 'complex'} "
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
            if not isinstance(v, str):
                raise ValueError
            return str(v)
        if typ is int:
            return _exact_int(v)
        if typ is float:
            if np.ndim(v) != 0 or isinstance(v, (str, bytes, bool, np.bool_)):
                raise ValueError
            return float(v)
    except (TypeError, ValueError, OverflowError):
        noun = {int: "an integer", float: "a number", str: "a string"}.get(typ, typ.__name__)
        raise CubliError(f"{_where(obj)}: attribute {name!r} is not {noun}") from None
    return v


def _exact_int(v) -> int:
    """An integer attribute as a Python int, exactly (no detour through float, so
    2**53 + 1 stays itself); a float is accepted only when it is a whole number.

    Raises
    ------
    ValueError
        Not a scalar, not a number, or a float with a fraction (or not finite).
    """
    if np.ndim(v) != 0 or isinstance(v, (str, bytes, bool, np.bool_)):
        raise ValueError
    if isinstance(v, (int, np.integer)):
        return int(v)
    fv = float(v)
    if not np.isfinite(fv) or fv != int(fv):
        raise ValueError
    return int(fv)
