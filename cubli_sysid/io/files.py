"""Safe file handling shared by every command.

Outputs are written to a temporary file in the destination directory and renamed into
place only when complete, so an interrupted command leaves no partial file. An existing
output is refused unless ``force`` is given, and an output may never be one of the inputs.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
import tomllib
from collections.abc import Iterable, Iterator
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
    if not p.exists():
        raise CubliError(f"{noun} not found: {p}")
    if p.is_dir():
        raise CubliError(f"{noun} {p} is a directory, not a file")
    if not os.access(p, os.R_OK):
        raise CubliError(f"{noun} is not readable: {p}")
    if p.stat().st_size == 0:
        raise CubliError(f"{noun} is empty: {p}")
    return p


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
    for inp in inputs:
        ip = Path(inp)
        if ip.exists() and p.exists() and os.path.samefile(ip, p):
            raise CubliError(f"output {p} is also an input; refusing to overwrite an input")
    if p.is_dir():
        raise CubliError(f"output is a directory: {p}")
    if p.exists() and not force:
        raise CubliError(f"output exists: {p} (use --force to replace it)")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        if parent.exists():
            raise CubliError(f"output {p}: {parent} is a file, not a directory")
        raise CubliError(f"output directory does not exist: {parent}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CubliError(f"output directory is not writable: {parent}")
    # os.access says yes to root even on read-only mounts: really try to create a file
    tmp = _make_temp(p, parent)
    with contextlib.suppress(OSError):
        tmp.unlink()
    return p


def _make_temp(p: Path, parent: Path) -> Path:
    """Create the (empty) temporary file for output ``p``; CubliError if the directory
    refuses it."""
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".part", dir=parent)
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
    p = check_output_path(path, force=force, inputs=inputs)
    parent = p.parent if str(p.parent) else Path(".")
    tmp = _make_temp(p, parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
    try:
        yield tmp
        if p.exists() and not force:  # appeared while we worked
            raise CubliError(f"output exists: {p} (use --force to replace it)")
        os.replace(tmp, p)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(exc, OSError) and exc.errno is not None:  # disk full, I/O error...
            raise CubliError(f"cannot write output {p}: {exc.strerror or exc}; nothing was "
                             "written") from exc
        raise


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes (read in 1 MiB blocks)."""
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
