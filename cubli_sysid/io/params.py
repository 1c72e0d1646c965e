"""Parameter files (TOML) of the edge and corner models and the IMU layout."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from cubli_sysid.corner.params import CornerParams, check_plausible3d, params3d_from_mapping
from cubli_sysid.corner.tilt import ImuLayout, imu_layout_from_mapping
from cubli_sysid.edge.params import (
    EdgeParams,
    check_plausible,
    format_params,
    params_from_mapping,
)
from cubli_sysid.models import PlantModel

#: Shipped nominal parameter file of each model (``data/params/``).
NOMINAL_FILES: dict[str, str] = {"edge": "cubli-edge-nominal.toml",
                                  "corner": "cubli-3d-nominal.toml"}


def read_params(path: str | Path) -> EdgeParams:
    """Read and validate a parameter TOML file.

    The file has a ``[parameters]`` table with any subset of the names of
    :class:`EdgeParams` (missing ones take the nominal values), and optional
    ``schema``, ``description`` and ``[sources]`` entries.

    Raises
    ------
    CubliError
        Missing or unparsable file, unknown keys, non-numeric or non-positive values,
        values outside their plausible range (:data:`cubli_sysid.edge.params.PLAUSIBLE`).
    """
    from cubli_sysid.io.files import load_toml

    params = params_from_mapping(load_toml(path, "parameter file"), origin=str(path))
    return check_plausible(params, origin=str(path))


def write_params(
    path: str | Path,
    params: EdgeParams,
    description: str = "",
    sources: Mapping[str, str] | None = None,
    force: bool = False,
) -> Path:
    """Write a parameter file atomically (refuses to replace one without ``force``)."""
    from cubli_sysid.io.files import atomic_output

    with atomic_output(path, force=force) as tmp:
        tmp.write_text(format_params(params, description, sources), encoding="utf-8")
    return Path(path)


def nominal_params_path() -> Path:
    """Path of the shipped nominal parameter file."""
    from cubli_sysid.io.files import data_path

    return data_path("params", "cubli-edge-nominal.toml")


def load_nominal() -> EdgeParams:
    """The nominal parameters, read from the shipped file."""
    return read_params(nominal_params_path())


def read_params3d(path: str | Path) -> CornerParams:
    """Read a 3D parameter TOML file (missing entries take the defaults of CornerParams)."""
    from cubli_sysid.io.files import load_toml

    p = Path(path)
    doc = load_toml(p, "parameter file")
    return check_plausible3d(params3d_from_mapping(doc, origin=str(p)), origin=str(p))


def nominal3d_path() -> Path:
    """Path of the shipped ``cubli-3d-nominal.toml``."""
    from cubli_sysid.io.files import data_path

    return data_path("params", "cubli-3d-nominal.toml")


def load_nominal3d() -> CornerParams:
    """The nominal 3D parameters, read from the shipped file."""
    return read_params3d(nominal3d_path())


def read_imu_layout(path: str | Path) -> ImuLayout:
    """Read the ``[imu]`` table of a 3D parameter file (default layout if absent)."""
    from cubli_sysid.io.files import load_toml

    p = Path(path)
    doc = load_toml(p, "parameter file")
    if "imu" not in doc:
        return ImuLayout()
    return imu_layout_from_mapping(doc["imu"], origin=f"{p}: [imu]")


def load_nominal_layout() -> ImuLayout:
    """The IMU layout of the shipped ``cubli-3d-nominal.toml``."""
    from cubli_sysid.io.params import nominal3d_path

    return read_imu_layout(nominal3d_path())


def read_model_params(model: PlantModel, path: str | Path):
    """Read a parameter file of ``model`` (its ``from_mapping`` validates the table)."""
    from cubli_sysid.io.files import load_toml

    params = model.from_mapping(load_toml(path, "parameter file"), origin=str(path))
    if isinstance(params, EdgeParams):
        check_plausible(params, origin=str(path))
    elif isinstance(params, CornerParams):
        check_plausible3d(params, origin=str(path))
    return params


def write_model_params(model: PlantModel, path: str | Path, params, description: str = "",
                       sources: Mapping[str, str] | None = None, force: bool = False) -> Path:
    """Write a parameter file of ``model`` atomically (refuses to replace one without
    ``force``)."""
    from cubli_sysid.io.files import atomic_output

    with atomic_output(path, force=force) as tmp:
        tmp.write_text(model.format(params, description, sources), encoding="utf-8")
    return Path(path)


def load_model_nominal(model: PlantModel):
    """The nominal parameters of ``model``: its shipped file (:data:`NOMINAL_FILES`), or
    the values in the code when it ships none."""
    from cubli_sysid.io.files import data_path

    name = NOMINAL_FILES.get(model.name)
    if name is None:
        return model.nominal
    return read_model_params(model, data_path("params", name))
