"""``cubli-sysid design --optimize``: an excitation designed for the parameters, as files."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cubli_sysid.edge.plant import EDGE_MODEL
from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.design import DesignSummary, summarize_design
from cubli_sysid.fit.design_optimal import OptimalDesign, noise_from_frf, optimal_design
from cubli_sysid.io.export import DESIGN_SUFFIXES, export_paths, write_design_files
from cubli_sysid.io.files import check_input_file, check_output_path, require_suffix, sha256_file
from cubli_sysid.io.hdf5 import check_seed


@dataclass(frozen=True)
class OptimizedDesignFiles:
    """Result of :func:`make_optimized_design_files`.

    Attributes
    ----------
    design : Design
        The optimized design as written.
    summary : DesignSummary
    files : list of Path
        Written files, the design file first.
    optimal : OptimalDesign
        The optimization: predicted std of the optimized and the flat design.
    prior : EdgeParams
        The prior plant.
    prior_source : str
        ``"nominal"`` or the prior file's name.
    """

    design: object
    summary: DesignSummary
    files: list[Path]
    optimal: OptimalDesign
    prior: object
    prior_source: str


def _read_prior(prior: str | os.PathLike[str] | None,
                model=EDGE_MODEL) -> tuple[object, tuple[str, ...], dict]:  # noqa: ANN001
    """The prior plant of ``model``, the free set it suggests (a fit's free parameters;
    else the model's default) and its record for the design file."""
    if prior is None:
        return model.nominal, model.default_free, {"optimized_prior": "nominal"}
    p = check_input_file(prior, "--prior")
    record = {"optimized_prior": p.name, "optimized_prior_sha256": sha256_file(p)}
    what = "edge experiments (--inputs 1)" if model.name == "edge" else \
        "corner experiments (--inputs 3)"
    if p.suffix.lower() == ".json":
        from cubli_sysid.fit.estimator import params_from_fit
        from cubli_sysid.io.fit_json import read_fit_json

        doc = read_fit_json(p)
        if doc.get("model_name", "edge") != model.name:
            raise CubliError(f"--prior: {p.name} is a fit of the "
                             f"{doc.get('model_name', 'edge')} model; this --optimize "
                             f"designs {what}")
        free = tuple(n for n, v in doc["parameters"].items() if v.get("free"))
        return params_from_fit(doc), free or model.default_free, record
    if p.suffix.lower() != ".toml":
        raise CubliError(f"--prior: {p.name} is neither a parameter file (.toml) nor a fit "
                         "(.json)")
    if model.name == "edge":
        from cubli_sysid.io.params import read_params

        return read_params(p), model.default_free, record
    from cubli_sysid.io.params import read_params3d

    return read_params3d(p), model.default_free, record


def _read_noise(noise_frf: str | os.PathLike[str] | None, fs: float):
    """The noise level of ``--noise-frf`` (None: the simulator's default) and its record."""
    if noise_frf is None:
        return None, {"optimized_noise_frf": "none (simulator default noise)"}
    from cubli_sysid.io.frf_file import read_frf

    p = check_input_file(noise_frf, "--noise-frf")
    frf = read_frf(p)
    if abs(frf.fs - float(fs)) > 1e-9 * float(fs):
        raise CubliError(f"--noise-frf: {p.name} was measured at fs = {frf.fs:g} Hz, the design "
                         f"has --fs {fs:g} Hz")
    outputs = [o for o in frf.outputs if o in EDGE_MODEL.outputs]
    if not outputs:
        raise CubliError(f"--noise-frf: {p.name} has none of the outputs "
                         f"{', '.join(EDGE_MODEL.outputs)}")
    return noise_from_frf(frf, outputs), {"optimized_noise_frf": p.name,
                                          "optimized_noise_frf_sha256": sha256_file(p)}


def _check_free(free: Sequence[str], model=EDGE_MODEL) -> tuple[str, ...]:  # noqa: ANN001
    free = tuple(free)
    if not free:
        raise CubliError("--free: no parameter given")
    for n in free:
        if n not in model.fit_parameters:
            raise CubliError(f"--free: unknown parameter {n!r}; known: "
                             f"{', '.join(model.fit_parameters)}")
    if len(set(free)) != len(free):
        raise CubliError("--free: parameter listed twice")
    return free


def _check_command(output, export, force, criterion, targets, files, options,
                   exports) -> tuple:  # noqa: ANN001
    """The criterion, the design path, the options (seed checked) and the input files of
    ``design --optimize``, after checking every output (``exports(out)``: the export
    paths of the design path ``out``)."""
    if criterion is not None and targets:
        raise CubliError("give --criterion or --target, not both (--target minimises the "
                         "std of the named parameters)")
    crit = "targets" if targets else (criterion or "D")
    if crit not in ("D", "A", "targets"):
        raise CubliError(f"--criterion must be D or A, got {criterion!r}")
    out = require_suffix(output, DESIGN_SUFFIXES, "a design file")
    if options.get("seed") is not None:
        options = {**options, "seed": check_seed(options["seed"])}
    inputs = [p for p in files if p is not None]
    check_output_path(out, force=force, inputs=inputs)
    for ps in exports(out).values():
        check_output_path(ps[0], force=force, inputs=inputs)
    return crit, out, options, inputs


def make_optimized_design_files(
    output: str | os.PathLike[str],
    export: Sequence[str] = (),
    force: bool = False,
    criterion: str | None = None,
    targets: Sequence[str] = (),
    prior: str | os.PathLike[str] | None = None,
    noise_frf: str | os.PathLike[str] | None = None,
    free: Sequence[str] | None = None,
    **options: object,
) -> OptimizedDesignFiles:
    """Optimize the amplitude spectrum of an edge design and write it (``design --optimize``).

    Parameters
    ----------
    output : path-like
        The HDF5 design file (``-o``).
    export : sequence of {"csv", "c"}
        Exports beside ``output``.
    force : bool
        Replace existing outputs.
    criterion : {"D", "A"}, optional
        Default D; not with ``targets``.
    targets : sequence of str
        Parameters whose summed relative variance is minimised (``--target``).
    prior : path-like, optional
        Parameter TOML or fit JSON of the prior plant (default the nominal parameters).
    noise_frf : path-like, optional
        A previous FRF file: its noise covariance and input amplitudes set the noise level
        (default: the simulator's noise settings).
    free : sequence of str, optional
        Free parameters (default: those of the prior fit, else the model's default).
    **options
        Keyword arguments of :func:`cubli_sysid.excitation.design_multisine` (the lines,
        R, P, phases, ``rms``, ``max_current``, ``seed``).

    Returns
    -------
    OptimizedDesignFiles

    Raises
    ------
    CubliError
        A bad option, input or output; nothing is written then.
    """
    crit, out, options, inputs = _check_command(output, export, force, criterion, targets,
                                                (prior, noise_frf), options,
                                                lambda o: export_paths(o, export, 1))
    params, free_default, record = _read_prior(prior)
    names = _check_free(free if free else free_default)
    noise, noise_record = _read_noise(noise_frf, float(options.get("fs", 50.0)))
    opt = optimal_design(EDGE_MODEL, params, names, noise, crit, tuple(targets),
                         record={**record, **noise_record}, **options)
    files = write_design_files(out, opt.design, export, force, inputs=inputs)
    return OptimizedDesignFiles(opt.design, summarize_design(opt.design), files, opt, params,
                                record["optimized_prior"])


def _read_noise3d(noise_frf: str | os.PathLike[str] | None, fs: float):
    """The equation-error level of a corner ``--noise-frf`` and its record (required: the
    closed form of the simulator's noise misses the low lines' measured noise)."""
    from cubli_sysid.corner.plant import CORNER_MODEL
    from cubli_sysid.fit.design_optimal3d import noise_from_frf3d
    from cubli_sysid.io.frf_file import read_frf

    if noise_frf is None:
        raise CubliError("--optimize --inputs 3 needs --noise-frf: a corner FRF file "
                         "(estimate of a flat corner experiment) sets the noise level")
    p = check_input_file(noise_frf, "--noise-frf")
    frf = read_frf(p)
    if abs(frf.fs - float(fs)) > 1e-9 * float(fs):
        raise CubliError(f"--noise-frf: {p.name} was measured at fs = {frf.fs:g} Hz, the design "
                         f"has --fs {fs:g} Hz")
    if frf.nu != len(CORNER_MODEL.inputs):
        raise CubliError(f"--noise-frf: {p.name} is an FRF of {frf.nu} input(s); --inputs 3 "
                         "needs a corner FRF (inputs u1, u2, u3)")
    outputs = [o for o in frf.outputs if o in CORNER_MODEL.outputs]
    if not outputs:
        raise CubliError(f"--noise-frf: {p.name} has none of the outputs "
                         f"{', '.join(CORNER_MODEL.outputs)}")
    return noise_from_frf3d(frf, outputs), {"optimized_noise_frf": p.name,
                                            "optimized_noise_frf_sha256": sha256_file(p)}


def make_optimized_design3d_files(
    output: str | os.PathLike[str],
    export: Sequence[str] = (),
    force: bool = False,
    criterion: str | None = None,
    targets: Sequence[str] = (),
    prior: str | os.PathLike[str] | None = None,
    noise_frf: str | os.PathLike[str] | None = None,
    free: Sequence[str] | None = None,
    **options: object,
) -> OptimizedDesignFiles:
    """Optimize the per-wheel amplitude spectra of a corner design and write it
    (``design --optimize --inputs 3``, a ``/design3d`` file).

    Parameters
    ----------
    output, export, force, criterion, targets
        As :func:`make_optimized_design_files`.
    prior : path-like, optional
        3D parameter TOML or corner fit JSON of the prior plant (default nominal).
    noise_frf : path-like
        A previous corner FRF file (required): its spectra noise covariances set the
        equation-error level per line.
    free : sequence of str, optional
        Free parameters (default: those of the prior fit, else the corner model's default).
    **options
        Keyword arguments of :func:`cubli_sysid.excitation.orthogonal.design_orthogonal`
        but ``inputs`` (the lines, R, P, phases, ``rms`` per wheel, ``max_current``,
        ``seed``).

    Returns
    -------
    OptimizedDesignFiles
        ``optimal`` is an :class:`~cubli_sysid.fit.design_optimal3d.OptimalDesign3D`.

    Raises
    ------
    CubliError
        A bad option, input or output; nothing is written then.
    """
    from cubli_sysid.corner.plant import CORNER_MODEL
    from cubli_sysid.excitation.orthogonal import summarize_orthogonal
    from cubli_sysid.fit.design_optimal3d import optimal_design3d
    from cubli_sysid.io.export import export_paths_orthogonal, write_orthogonal_design_files

    crit, out, options, inputs = _check_command(output, export, force, criterion, targets,
                                                (prior, noise_frf), options,
                                                lambda o: export_paths_orthogonal(
                                                    o, export, 1, 1))
    params, free_default, record = _read_prior(prior, CORNER_MODEL)
    names = _check_free(free if free else free_default, CORNER_MODEL)
    noise, noise_record = _read_noise3d(noise_frf, float(options.get("fs", 50.0)))
    opt = optimal_design3d(CORNER_MODEL, params, names, noise, crit, tuple(targets),
                           record={**record, **noise_record}, **options)
    files = write_orthogonal_design_files(out, opt.design, export, force, inputs=inputs)
    return OptimizedDesignFiles(opt.design, summarize_orthogonal(opt.design), files, opt,
                                params, record["optimized_prior"])
