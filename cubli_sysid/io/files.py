"""Safe file handling shared by every command.

Outputs are written to a temporary file in the destination directory and renamed into
place only when complete, so an interrupted command leaves no partial file. An existing
output is refused unless ``force`` is given, and an output may never be one of the inputs.
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
import tempfile
import tomllib
from collections.abc import Iterable, Iterator, Sequence
from importlib.resources import files
from pathlib import Path

from cubli_sysid.errors import CubliError


def data_path(*parts: str) -> Path:
    """Path of a file shipped in the package's ``data`` directory.

    Parameters
    ----------
    *parts : str
        Path components below ``data/``, e.g. ``("params", "cubli-edge-nominal.toml")``.

    Returns
    -------
    pathlib.Path
        The file's path (it exists in source checkouts and installed packages alike).
    """
    return Path(str(files("cubli_sysid.data").joinpath(*parts)))


def check_input_file(path: str | os.PathLike[str], what: str = "input") -> Path:
    """Return ``path`` as a Path if it is an existing, readable, non-empty regular file.

    Raises
    ------
    CubliError
        If the file is missing, a directory, unreadable or empty.
    """
    p = Path(path)
    noun = _file_noun(what)
    st = _stat(p, noun)
    if stat.S_ISDIR(st.st_mode):
        raise CubliError(f"{noun} {p} is a directory, not a file")
    refuse_special_file(p, what, st)
    if not os.access(p, os.R_OK):
        raise CubliError(f"{noun} is not readable: {p}")
    if st.st_size == 0:
        raise CubliError(f"{noun} is empty: {p}")
    return p


def _stat(p: Path, noun: str) -> os.stat_result:
    """``os.stat(p)`` with one-line errors (missing, name too long, no access...)."""
    try:
        return p.stat()
    except FileNotFoundError:
        raise CubliError(f"{noun} not found: {p}") from None
    except OSError as exc:
        raise CubliError(f"{noun} {p}: {exc.strerror or exc}") from None


#: What a non-regular file is, by its ``stat`` type, for messages.
_SPECIAL_KINDS = ((stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
                  (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def refuse_special_file(path: str | os.PathLike[str], what: str = "input",
                        st: os.stat_result | None = None) -> None:
    """Refuse a path that is neither a regular file nor a directory, before opening it.

    Opening a FIFO blocks until someone writes to it and a device may never end, so
    such inputs are refused by their ``stat`` type (which does not open them). A missing
    path passes (the caller says it is missing).

    Raises
    ------
    CubliError
        ``log file x.mcap is a FIFO (named pipe), not a regular file``.
    """
    p = Path(path)
    if st is None:
        try:
            st = p.stat()
        except FileNotFoundError:
            return
        except OSError as exc:
            raise CubliError(f"{_file_noun(what)} {p}: {exc.strerror or exc}") from None
    if stat.S_ISREG(st.st_mode) or stat.S_ISDIR(st.st_mode):
        return
    kind = next((k for test, k in _SPECIAL_KINDS if test(st.st_mode)), "a special file")
    raise CubliError(f"{_file_noun(what)} {p} is {kind}, not a regular file")


def _file_noun(what: str) -> str:
    """``what`` followed by "file" unless it already ends in it ("FRF file", "design")."""
    w = what.strip()
    return w if w.lower().endswith("file") else f"{w} file"


def _refuse_directory_name(path: str | os.PathLike[str]) -> None:
    """Refuse an output path ending in a separator (``somedir/``): it names a directory.

    Only a ``str`` keeps the separator (``pathlib.Path`` drops it), so command lines pass
    their output option as text."""
    raw = os.fspath(path)
    if raw.endswith(os.sep) or (os.altsep is not None and raw.endswith(os.altsep)):
        raise CubliError(f"output {raw} names a directory; give a file name")


def require_suffix(path: str | os.PathLike[str], suffixes: Iterable[str], what: str) -> Path:
    """Refuse an output whose name does not end in one of ``suffixes``.

    Parameters
    ----------
    path : path-like
        The output file.
    suffixes : iterable of str
        Accepted endings with their dot, e.g. ``(".h5", ".hdf5")`` (case-insensitive).
    what : str
        What the file is, for the message ("a design file", "an FRF file").

    Returns
    -------
    pathlib.Path

    Raises
    ------
    CubliError
        ``output d.txt: a design file must end in .h5 or .hdf5``; or the path ends in a
        separator (it names a directory).
    """
    _refuse_directory_name(path)
    p = Path(path)
    sfx = [s.lower() for s in suffixes]
    if not any(str(p).lower().endswith(s) for s in sfx):
        listed = sfx[0] if len(sfx) == 1 else ", ".join(sfx[:-1]) + " or " + sfx[-1]
        raise CubliError(f"output {path}: {what} must end in {listed}")
    return p


def check_output_path(
    path: str | os.PathLike[str],
    force: bool = False,
    inputs: Iterable[str | os.PathLike[str]] = (),
) -> Path:
    """Validate an output path before any work is done.

    Parameters
    ----------
    path : path-like
        The output file.
    force : bool
        Allow replacing an existing file.
    inputs : iterable of path-like
        Input files of the command; the output may be none of them (never overwrite an input).

    Returns
    -------
    pathlib.Path

    Raises
    ------
    CubliError
        Output exists without ``force``, is an input, is a directory or ends in a path
        separator, or its directory does not exist or is not writable.
    """
    _refuse_directory_name(path)
    p = Path(path)
    try:
        _check_output_name(p, force, inputs)
    except OSError as exc:  # name too long, too many symlinks, I/O error...
        raise CubliError(f"output {p}: {exc.strerror or exc}") from None
    parent = p.parent if str(p.parent) else Path(".")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CubliError(f"output directory is not writable: {parent}")
    # os.access says yes to root even on read-only mounts: really try to create a file
    tmp = _make_temp(p, parent)
    with contextlib.suppress(OSError):
        tmp.unlink()
    return p


def _check_output_name(p: Path, force: bool, inputs: Iterable[str | os.PathLike[str]]) -> None:
    """The checks of :func:`check_output_path` on ``p`` itself (OSError passes through)."""
    if len(os.fsencode(p.name)) > _NAME_MAX:
        raise CubliError(f"output {p}: file name too long ({len(os.fsencode(p.name))} "
                         f"bytes; at most {_NAME_MAX})")
    exists = os.path.lexists(p) and p.exists()
    for inp in inputs:
        ip = Path(inp)
        if exists and ip.exists() and os.path.samefile(ip, p):
            raise CubliError(f"output {p} is also an input; refusing to overwrite an input")
    if p.is_dir():
        raise CubliError(f"output is a directory: {p}")
    if exists:
        if not force:
            raise CubliError(f"output exists: {p} (use --force to replace it)")
        if not p.is_file():
            raise CubliError(f"output {p} exists and is not a regular file; refusing to "
                             "replace it")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        if parent.exists():
            raise CubliError(f"output {p}: {parent} is a file, not a directory")
        raise CubliError(f"output directory does not exist: {parent}")


#: Longest file name most file systems take [bytes].
_NAME_MAX = 255


#: Characters of the output's name kept in its temporary file's name (``.NAME.XXXXXXXX.part``
#: stays within :data:`_NAME_MAX` for any legal output name).
_TEMP_STEM = 24


def _make_temp(p: Path, parent: Path) -> Path:
    """Create the (empty) temporary file for output ``p``; CubliError if the directory
    refuses it."""
    stem = p.name[:_TEMP_STEM]
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{stem}.", suffix=".part", dir=parent)
    except OSError as exc:
        raise CubliError(f"output directory is not writable: {parent} "
                         f"({exc.strerror or exc})") from None
    os.close(fd)
    return Path(tmp_name)


@contextlib.contextmanager
def atomic_output(
    path: str | os.PathLike[str],
    force: bool = False,
    inputs: Iterable[str | os.PathLike[str]] = (),
) -> Iterator[Path]:
    """Context manager yielding a temporary path that replaces ``path`` on success.

    The temporary file lives in the destination directory (so the final rename is
    atomic on POSIX); it is removed if the block raises, including on KeyboardInterrupt.

    Examples
    --------
    >>> with atomic_output("design.h5", force=True) as tmp:   # doctest: +SKIP
    ...     write_design(tmp, design)
    """
    with atomic_outputs([path], force=force, inputs=inputs) as tmps:
        yield tmps[0]


@contextlib.contextmanager
def atomic_outputs(
    paths: Sequence[str | os.PathLike[str]],
    force: bool = False,
    inputs: Iterable[str | os.PathLike[str]] = (),
) -> Iterator[list[Path]]:
    """Several outputs written all or nothing: one temporary path per output, every one
    renamed into place only when the whole block has completed.

    Every path is checked first (:func:`check_output_path`; no two may be the same file).
    If the block raises (an error, Ctrl-C, SIGTERM), every temporary file is removed and
    no output appears. Only a rename failing after the first renames (every file was
    written in full by then) can split the commit: the outputs already renamed that did
    not exist before are then removed again.

    Raises
    ------
    CubliError
        A bad output path, or an OSError while writing (disk full, I/O error...), mapped
        to ``cannot write output ...: nothing was written``.
    """
    ps = [check_output_path(p, force=force, inputs=inputs) for p in paths]
    seen: dict[str, Path] = {}
    for p in ps:
        key = os.path.abspath(p)
        if key in seen:
            raise CubliError(f"output {p} is given twice (also as {seen[key]})")
        seen[key] = p
    umask = os.umask(0)
    os.umask(umask)
    tmps: list[Path] = []
    new: list[Path] = []  # outputs renamed into place that did not exist before
    replaced: list[Path] = []  # outputs renamed over an existing file (--force)
    current = ps[0] if ps else None
    try:
        for p in ps:
            current = p
            tmps.append(_make_temp(p, p.parent if str(p.parent) else Path(".")))
            os.chmod(tmps[-1], 0o666 & ~umask)  # mkstemp makes 0600; the usual permissions
        current = None  # while the caller writes, any of them
        yield list(tmps)
        for p in ps:
            if p.exists() and not force:  # appeared while we worked
                raise CubliError(f"output exists: {p} (use --force to replace it)")
        for tmp, p in zip(tmps, ps, strict=True):
            current = p
            existed = os.path.lexists(p)
            os.replace(tmp, p)
            (replaced if existed else new).append(p)
    except BaseException as exc:
        for t in tmps:
            with contextlib.suppress(OSError):
                t.unlink()
        for p in new:
            with contextlib.suppress(OSError):
                p.unlink()
        if isinstance(exc, OSError) and exc.errno is not None:  # disk full, I/O error...
            if current is None and len(ps) == 1:
                current = ps[0]
            which = (f"output {current}" if current is not None
                     else "outputs " + ", ".join(map(str, ps)))
            done = ("nothing was written" if not replaced else
                    f"{', '.join(map(str, replaced))} was already replaced, nothing else was "
                    "written")
            raise CubliError(f"cannot write {which}: {exc.strerror or exc}; {done}") from exc
        raise


def write_bytes_durably(path: str | os.PathLike[str], data: bytes | memoryview) -> None:
    """Write ``data`` to ``path`` (normally a temporary file of :func:`atomic_output`) in
    one pass of ``os.write`` calls, then flush it to disk.

    A full disk, a file-size limit or an I/O error is an ordinary :class:`OSError` here
    (``ENOSPC``, ``EFBIG``, ``EIO``), which :func:`atomic_output` turns into a one-line
    error after removing the temporary file.
    """
    view = memoryview(data).cast("B")
    fd = os.open(path, os.O_WRONLY | os.O_TRUNC | os.O_CREAT, 0o666)
    try:
        done = 0
        while done < len(view):
            n = os.write(fd, view[done:done + (1 << 24)])
            if n <= 0:  # pragma: no cover - os.write raises rather than writing nothing
                raise OSError(errno.EIO, "short write")
            done += n
        os.fsync(fd)
    finally:
        os.close(fd)


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes (read in 1 MiB blocks)."""
    import hashlib  # (here: OpenSSL's start-up is not paid by every command)

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_toml(path: str | os.PathLike[str], what: str = "TOML file") -> dict:
    """Read a TOML file given by the user, with one-line errors.

    Parameters
    ----------
    path : path-like
    what : str
        What the file is, for the messages ("parameter file", "channel map").

    Raises
    ------
    CubliError
        Missing, unreadable, empty, binary or syntactically invalid file.
    """
    p = check_input_file(path, what)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise CubliError(f"{what} {p}: cannot read ({exc.strerror or exc})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = None
    if text is None or "\x00" in text:
        raise CubliError(f"{p}: not a text TOML file (binary content)")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CubliError(f"{p}: not a valid TOML file: {exc}") from None
