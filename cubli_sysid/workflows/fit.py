"""``cubli-sysid fit``: FRF file to fit JSON (and parameter file)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from cubli_sysid.edge.params import check_plausible_value
from cubli_sysid.errors import CubliError
from cubli_sysid.fit.estimator import fit_frf
from cubli_sysid.fit.result import FitResult
from cubli_sysid.io.files import atomic_outputs
from cubli_sysid.io.fit_json import fit_json_text
from cubli_sysid.io.params import load_model_nominal, read_model_params
from cubli_sysid.models import get_model, model_for


def run_fit(
    frf_path: str | Path,
    out_path: str | Path,
    params_path: str | Path | None = None,
    params_out: str | Path | None = None,
    force: bool = False,
    **kwargs: Any,
) -> FitResult:
    """Read an FRF file, fit it (:func:`fit_frf` keyword arguments), write the fit JSON
    and optionally the fitted parameter file. Used by ``cubli-sysid fit``.

    The model is ``model`` (a name or :class:`cubli_sysid.models.PlantModel`) or the one
    whose inputs and outputs the FRF has; ``params_path`` is a parameter file of it
    (default its shipped nominal file).
    """
    from cubli_sysid.io.files import (
        check_input_file,
        check_output_path,
        require_suffix,
        sha256_file,
    )
    from cubli_sysid.io.frf_file import read_frf

    frf_path = check_input_file(frf_path, "FRF file")
    inputs = [frf_path] + ([params_path] if params_path else [])
    require_suffix(out_path, (".json",), "a fit file")
    check_output_path(out_path, force=force, inputs=inputs)
    if params_out is not None:
        require_suffix(params_out, (".toml",), "a parameter file (--params-out)")
        check_output_path(params_out, force=force, inputs=inputs)
        if Path(params_out).resolve() == Path(out_path).resolve():
            raise CubliError("--params-out must differ from -o/--output")
    frf = read_frf(frf_path)
    model = kwargs.pop("model", None)
    model = get_model(model) if isinstance(model, str) else model
    model = model_for(frf.inputs, frf.outputs) if model is None else model
    start = (read_model_params(model, params_path) if params_path
             else load_model_nominal(model))
    if model.name == "edge":
        for name, value in (kwargs.get("fixed") or {}).items():
            check_plausible_value(name, float(value), "--fix")
    try:
        result = fit_frf(frf, start=start, nominal=start, frf_file=Path(frf_path).name,
                         frf_sha256=sha256_file(frf_path), model=model, **kwargs)
    except NUMERICAL_ERRORS as exc:
        if not is_numerical_failure(exc):
            raise
        raise CubliError(f"the fit of {Path(frf_path).name} failed numerically "
                         f"({type(exc).__name__}: {exc}); check the start values (--params) "
                         "and --fix values") from exc
    write_fit_outputs(out_path, params_out, fit_json_text(result), result, model, "fit",
                      Path(frf_path).name, force, inputs)
    return result


def write_fit_outputs(out_path, params_out, json_text: str, result, model,  # noqa: ANN001
                      command: str, source: str, force: bool, inputs) -> None:  # noqa: ANN001
    """Write a fit JSON and, with ``params_out``, the fitted parameter file of ``model``:
    both files or neither, renamed into place together once both are written.

    ``result`` has ``params``, ``free``, ``std`` and ``verdict``; ``command`` and
    ``source`` (the FRF files) are quoted in the parameter file's description.
    """
    texts = [json_text]
    if params_out is not None:
        desc = (f"fitted by cubli-sysid {command} from {source} "
                f"(free: {', '.join(result.free)}; verdict: {result.verdict})")
        sources = {n: f"{command}, std {result.std[n]:.3g} {model.param_info[n].unit}"
                   for n in result.free}
        texts.append(model.format(result.params, desc, sources))
    outputs = [out_path] + ([params_out] if params_out is not None else [])
    with atomic_outputs(outputs, force=force, inputs=inputs) as tmps:
        for tmp, text in zip(tmps, texts, strict=True):
            tmp.write_text(text, encoding="utf-8")


#: Exceptions of the numerical libraries that extreme (but accepted) values can raise;
#: commands report them as one-line errors naming the step (see
#: :func:`is_numerical_failure`).
NUMERICAL_ERRORS = (np.linalg.LinAlgError, OverflowError, FloatingPointError, ValueError,
                    ZeroDivisionError)


def is_numerical_failure(exc: BaseException) -> bool:
    """True for a failure of the numerics (overflow, a singular or non-finite matrix), not
    a programming error: every :data:`NUMERICAL_ERRORS` but a ValueError, and a ValueError
    only when it is about non-finite numbers (scipy's "array must not contain infs or
    NaNs", "Residuals are not finite")."""
    if not isinstance(exc, NUMERICAL_ERRORS):
        return False
    if type(exc) is ValueError:
        text = str(exc).lower()
        return any(w in text for w in ("inf", "nan", "finite", "overflow", "singular"))
    return True
