"""cubli-sysid: frequency-domain system identification of reaction-wheel inverted pendulums.

The library is organised one module per concept:

- :mod:`cubli_sysid.models`     edge model: parameters, linearisation, FRFs, LQR
- :mod:`cubli_sysid.excitation` random-phase multisine design (paper eq. 25)
- :mod:`cubli_sysid.simulation` closed-loop edge-balancing simulator
- :mod:`cubli_sysid.io`         HDF5 / MCAP readers and writers, channel maps
- :mod:`cubli_sysid.frf`        FRF with noise and total (co)variances (eqs. 26-30)
- :mod:`cubli_sysid.fit`        maximum-likelihood parameter fit (eq. 31)
- :mod:`cubli_sysid.report`     HTML / PDF reports
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("cubli-sysid")
except PackageNotFoundError:  # pragma: no cover - running from a bare source tree
    __version__ = "0.0.0+unknown"

from cubli_sysid.errors import CubliError, CubliWarning

__all__ = ["CubliError", "CubliWarning", "__version__"]
