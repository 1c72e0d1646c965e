"""``cubli-sysid export``: results to the formats of MATLAB, python-control and ROS 2.

One input, one output, the format from ``--to`` or the output's suffix:

* an FRF file (HDF5) to a MAT-file (``mat``: version 5, ``mat73``: version 7.3) or ``csv``;
* a fit JSON to the fitted model as discrete and continuous state-space models, in a
  MAT-file (``mat``, ``mat73``) or ``json``;
* a parameter file (edge or corner TOML) to the LQR gains designed on it, as a C header
  (``h``) or a ROS 2 parameter file (``yaml``).

Formats and layouts are in docs/export.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.io.gains import ControllerGains, GainMatrix

#: Formats each kind of input exports to.
FORMATS: dict[str, tuple[str, ...]] = {
    "frf": ("mat", "mat73", "csv"),
    "fit": ("mat", "mat73", "json"),
    "params": ("h", "yaml"),
}

#: The format an output suffix means.
SUFFIX_FORMATS = {".mat": "mat", ".csv": "csv", ".json": "json", ".h": "h", ".yaml": "yaml",
                  ".yml": "yaml"}

#: Suffixes each format's output must have.
FORMAT_SUFFIXES = {"mat": (".mat",), "mat73": (".mat",), "csv": (".csv",), "json": (".json",),
                   "h": (".h",), "yaml": (".yaml", ".yml")}


@dataclass(frozen=True)
class ExportSummary:
    """What :func:`export_file` wrote.

    Attributes
    ----------
    path : Path
    kind : str
        Input kind: ``"frf"``, ``"fit"`` or ``"params"``.
    format : str
    description : str
        One line for the command's output.
    """

    path: Path
    kind: str
    format: str
    description: str


def input_kind(path: str | Path) -> str:
    """``"frf"`` (HDF5), ``"fit"`` (.json) or ``"params"`` (.toml), from the file."""
    p = Path(path)
    with open(p, "rb") as fo:
        head = fo.read(8)
    if head == b"\x89HDF\r\n\x1a\n" or p.suffix.lower() in (".h5", ".hdf5"):
        return "frf"
    if p.suffix.lower() == ".json":
        return "fit"
    if p.suffix.lower() == ".toml":
        return "params"
    raise CubliError(f"{p}: cannot tell what to export; give an FRF file (.h5), a fit JSON "
                     "(.json) or a parameter file (.toml)")


def export_format(kind: str, output: str | Path, to: str | None = None) -> str:
    """The output format, from ``to`` or the output's suffix, checked against ``kind``."""
    suffix = Path(output).suffix.lower()
    fmt = to.lower() if to is not None else SUFFIX_FORMATS.get(suffix)
    allowed = FORMATS[kind]
    if fmt is None:
        raise CubliError(f"output {output}: unknown format {suffix or '(no suffix)'!r}; give "
                         f"--to, one of {', '.join(allowed)}")
    if fmt not in allowed:
        what = {"frf": "an FRF file", "fit": "a fit", "params": "a parameter file"}[kind]
        raise CubliError(f"{what} exports to {', '.join(allowed)}, not {fmt!r}")
    if suffix not in FORMAT_SUFFIXES[fmt]:
        raise CubliError(f"output {output}: --to {fmt} writes a "
                         f"{' or '.join(FORMAT_SUFFIXES[fmt])} file")
    return fmt


# --------------------------------------------------------------------------- gains


def _fmt_margin(gm: tuple[float, float], pm: float) -> str:
    return f"gain factors {gm[0]:.3g} .. {gm[1]:.3g}, phase margin {pm:.1f} deg"


def edge_gains(params, fs: float, source: str = "") -> ControllerGains:
    """The nominal edge LQR (:func:`~cubli_sysid.edge.control.lqr_edge`) as gains."""
    from cubli_sysid.edge.control import lqr_edge
    from cubli_sysid.edge.params import OUTPUTS

    d = lqr_edge(params, fs)
    K = GainMatrix("K", d.K[None, :], ("u",), OUTPUTS, "A/rad, A s/rad",
                   "state feedback, u = r - K x")
    facts = {"closed-loop poles |z|": ", ".join(f"{abs(z):.4f}" for z in d.closed_loop_poles),
             "margins (loop at the plant input)": _fmt_margin(d.gain_margin,
                                                               d.phase_margin_deg),
             "state x": "theta_h [rad], omega_h [rad/s], omega_w [rad/s]; u [A]"}
    return ControllerGains("edge", float(fs), "u = r - K x", (K,), facts, source)


def corner_gains(params, fs: float, integrator: bool = False,
                 source: str = "") -> ControllerGains:
    """The corner LQR (:func:`~cubli_sysid.corner.control.lqr_corner`) as gains."""
    from cubli_sysid.corner.control import lqr_corner

    c = lqr_corner(params, fs, integrator=integrator)
    states = ("beta", "gamma", "omega_h1", "omega_h2", "omega_h3", "omega_w1", "omega_w2",
              "omega_w3")
    inputs = ("u1", "u2", "u3")
    mats = [GainMatrix("K", c.K, inputs, states, "A/rad, A s/rad",
                       "state feedback on x = (beta - beta0, gamma - gamma0, omega_h, "
                       "omega_w)")]
    law = "u = r - K x"
    if integrator:
        mats.append(GainMatrix("K_i", c.K_i, inputs, ("xi1", "xi2", "xi3"), "A/rad",
                               "integrator gain, xi[k+1] = xi[k] + omega_w[k] / fs"))
        law = "u = r - K x - K_i xi"
    mats.append(GainMatrix("phi0", np.asarray(c.phi0)[None, :], ("equilibrium",),
                           ("alpha0", "beta0", "gamma0"), "rad",
                           "equilibrium the controller regulates to (zyx Euler angles)"))
    facts = {"closed-loop poles max |z|": f"{np.max(np.abs(c.closed_loop_poles)):.4f}",
             "integrator": "yes" if integrator else "no"}
    return ControllerGains("corner", float(fs), law, tuple(mats), facts, source)


def _params_kind(doc: dict) -> str:
    schema = doc.get("schema", "")
    if schema == "cubli-sysid/corner-params":
        return "corner"
    if schema == "cubli-sysid/edge-params":
        return "edge"
    corner_only = {"Theta_h", "r_h", "r_w"}
    return "corner" if corner_only & set(doc.get("parameters", {})) else "edge"


def gains_of_file(path: Path, fs: float, integrator: bool = False) -> ControllerGains:
    """Read a parameter file (edge or corner, told by its ``schema``) and design the LQR."""
    from cubli_sysid.io.files import load_toml
    from cubli_sysid.io.params import read_params, read_params3d

    if not (math.isfinite(fs) and fs > 0):
        raise CubliError(f"--fs must be > 0 Hz, got {fs}")
    kind = _params_kind(load_toml(path, "parameter file"))
    if kind == "edge":
        if integrator:
            raise CubliError("--integrator is for a corner parameter file")
        return edge_gains(read_params(path), fs, path.name)
    return corner_gains(read_params3d(path), fs, integrator, path.name)


# --------------------------------------------------------------------------- the command


def _write(tmp: Path, kind: str, fmt: str, src: Path, fs: float, integrator: bool,
           node: str) -> str:
    """Write the export into ``tmp``; returns the one-line description."""
    from cubli_sysid.io.files import sha256_file

    if kind == "frf":
        from cubli_sysid.io.frf_csv import write_frf_csv
        from cubli_sysid.io.frf_file import read_frf
        from cubli_sysid.io.matlab import write_frf_mat

        frf = read_frf(src)
        if fmt == "csv":
            write_frf_csv(tmp, frf)
        else:
            write_frf_mat(tmp, frf, "7.3" if fmt == "mat73" else "5", source=src.name)
        name = {"mat73": "MAT-file v7.3", "mat": "MAT-file v5"}.get(fmt, "CSV")
        return f"FRF {frf.ny} x {frf.nu} at {frf.f.size} lines as {name}"
    if kind == "fit":
        from cubli_sysid.fit.estimator import params_from_fit
        from cubli_sysid.fit.statespace import fit_statespace
        from cubli_sysid.io.fit_json import read_fit_json
        from cubli_sysid.io.matlab import write_mat
        from cubli_sysid.io.statespace import (
            statespace_document,
            statespace_variables,
            write_statespace_json,
        )

        doc = read_fit_json(src)
        sd, sc = fit_statespace(doc, discrete=True), fit_statespace(doc, discrete=False)
        values = {k: float(v["value"]) for k, v in doc["parameters"].items()}
        params_from_fit(doc)  # validates the values
        if fmt == "json":
            write_statespace_json(tmp, statespace_document(
                sd, sc, str(doc.get("model_name", "edge")), values,
                {"fit_file": src.name, "fit_sha256": sha256_file(src)}))
        else:
            write_mat(tmp, statespace_variables(sd, sc, values, src.name),
                      "7.3" if fmt == "mat73" else "5")
        return (f"state-space models of the fit: discrete ({sd.A.shape[0]} states, Ts = "
                f"{sd.dt:g} s) and continuous ({sc.A.shape[0]} states)")
    from cubli_sysid.io.gains import format_gains_header
    from cubli_sysid.io.ros2_params import format_ros2_params

    gains = gains_of_file(src, fs, integrator)
    text = format_gains_header(gains) if fmt == "h" else format_ros2_params(gains, node)
    tmp.write_text(text, encoding="ascii")
    shapes = ", ".join(f"{m.name} {m.values.shape[0]}x{m.values.shape[1]}"
                       for m in gains.matrices)
    return (f"{gains.model} LQR gains at {gains.fs:g} Hz ({shapes}) as "
            f"{'a C header' if fmt == 'h' else 'ROS 2 parameters'}")


def export_file(input_path: str | Path, output: str | Path, to: str | None = None,
                force: bool = False, fs: float = 50.0, integrator: bool = False,
                node: str = "/**") -> ExportSummary:
    """Export one file (what ``cubli-sysid export`` does).

    Parameters
    ----------
    input_path : path-like
        FRF file (HDF5), fit JSON or parameter file (TOML).
    output : path-like
        The file to write; its suffix gives the format unless ``to`` does.
    to : str, optional
        ``mat``, ``mat73``, ``csv`` (FRF); ``mat``, ``mat73``, ``json`` (fit); ``h``,
        ``yaml`` (parameter file).
    force : bool
        Replace an existing output (an input is never overwritten).
    fs : float
        Controller rate of the LQR design [Hz] (parameter files).
    integrator : bool
        Corner LQR with wheel-angle integrators.
    node : str
        ROS 2 node name of the parameter file (``/**``: any node).

    Returns
    -------
    ExportSummary
    """
    from cubli_sysid.io.files import atomic_output, check_input_file, check_output_path

    src = check_input_file(input_path, "input")
    kind = input_kind(src)
    fmt = export_format(kind, output, to)
    check_output_path(output, force=force, inputs=[src])
    with atomic_output(output, force=force, inputs=[src]) as tmp:
        desc = _write(Path(tmp), kind, fmt, src, fs, integrator, node)
    return ExportSummary(Path(output), kind, fmt, desc)
