"""cubli-sysid: frequency-domain system identification of reaction-wheel inverted pendulums.

The package is layered (docs/architecture.md): the maths on arrays (:mod:`cubli_sysid.excitation`,
:mod:`cubli_sysid.edge`, :mod:`cubli_sysid.corner`, :mod:`cubli_sysid.frf`,
:mod:`cubli_sysid.models`, :mod:`cubli_sysid.fit`), then :mod:`cubli_sysid.io` (file formats),
then :mod:`cubli_sysid.report`, :mod:`cubli_sysid.plots` and :mod:`cubli_sysid.workflows` (one
function per command), then the command line :mod:`cubli_sysid.cli`.
"""

from cubli_sysid.errors import CubliError, CubliWarning

__all__ = ["CubliError", "CubliWarning", "__version__"]


def installed_versions(names: tuple[str, ...]) -> dict[str, str]:
    """``{name: version}`` of the installed distributions ``names`` (absent ones left out),
    as ``importlib.metadata.version`` finds them (first on ``sys.path``), from the names
    of the ``<name>-<version>.dist-info`` directories; importlib.metadata (~15 ms to
    import, and a metadata parse per name) only for what is not found so."""
    import os
    import re
    import sys

    def norm(n: str) -> str:
        return re.sub(r"[-_.]+", "_", n).lower()

    want = {norm(n): n for n in names}
    found: dict[str, str] = {}
    for entry in sys.path:
        try:
            with os.scandir(entry or ".") as it:
                for e in it:
                    if e.name.endswith(".dist-info"):
                        dist, _, ver = e.name[:-len(".dist-info")].partition("-")
                        n = want.get(norm(dist))
                        if n is not None and ver and n not in found:
                            found[n] = ver
        except OSError:
            continue
        if len(found) == len(want):
            return found
    from importlib.metadata import PackageNotFoundError, version

    for n in names:
        if n not in found:
            try:
                found[n] = version(n)
            except PackageNotFoundError:
                pass
    return found


def __getattr__(name: str) -> str:
    """``__version__``, looked up on first use (without importlib.metadata where the
    installation's ``.dist-info`` names it: ``cubli-sysid --help`` and the maths need
    not pay for it)."""
    if name != "__version__":
        raise AttributeError(f"module 'cubli_sysid' has no attribute {name!r}")
    v = installed_versions(("cubli-sysid",)).get("cubli-sysid", "0.0.0+unknown")
    globals()["__version__"] = v
    return v
