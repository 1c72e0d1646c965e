"""cubli-sysid: frequency-domain system identification of reaction-wheel inverted pendulums.

The package is layered (docs/architecture.md): the maths on arrays (:mod:`cubli_sysid.excitation`,
:mod:`cubli_sysid.edge`, :mod:`cubli_sysid.corner`, :mod:`cubli_sysid.frf`,
:mod:`cubli_sysid.models`, :mod:`cubli_sysid.fit`), then :mod:`cubli_sysid.io` (file formats),
then :mod:`cubli_sysid.report`, :mod:`cubli_sysid.plots` and :mod:`cubli_sysid.workflows` (one
function per command), then the command line :mod:`cubli_sysid.cli`.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("cubli-sysid")
except PackageNotFoundError:  # pragma: no cover - running from a bare source tree
    __version__ = "0.0.0+unknown"

from cubli_sysid.errors import CubliError, CubliWarning

__all__ = ["CubliError", "CubliWarning", "__version__"]
