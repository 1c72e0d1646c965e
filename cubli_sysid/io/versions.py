"""Versions of the tool and of the libraries that compute and read or write its files."""

from __future__ import annotations

from cubli_sysid import __version__, installed_versions

#: Libraries whose versions ``cubli-sysid --version`` and the report state.
LIBRARIES = ("numpy", "scipy", "h5py", "mcap")


def library_versions() -> dict[str, str]:
    """``{name: version}`` of :data:`LIBRARIES` as installed ("not installed" if absent)."""
    found = installed_versions(LIBRARIES)
    return {name: found.get(name, "not installed") for name in LIBRARIES}


def versions_line() -> str:
    """``cubli-sysid X (numpy a, scipy b, h5py c, mcap d)``."""
    libs = ", ".join(f"{k} {v}" for k, v in library_versions().items())
    return f"cubli-sysid {__version__} ({libs})"
