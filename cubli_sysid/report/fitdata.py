"""What the report reads from a fit JSON, checked."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from cubli_sysid.edge.params import NOMINAL, OUTPUTS, PARAM_INFO, EdgeParams, check_plausible
from cubli_sysid.errors import CubliError
from cubli_sysid.frf.data import FRFData
from cubli_sysid.io.hdf5 import MAX_JSON_DEPTH, json_depth, json_kind
from cubli_sysid.report.sections import RATIO_BAND_COVERAGE

FIT_SCHEMA = "cubli-sysid/fit"


# --------------------------------------------------------------------------- computations


def variance_ratio_band(
    realizations: int, periods: int, coverage: float = RATIO_BAND_COVERAGE
) -> tuple[float, float] | None:
    """Central range of ``var_total / var_noise`` for a line without nonlinear distortion.

    With circular complex Gaussian noise, the total variance of ``G_hat`` (scatter of R
    realization means) has ``2 (R - 1)`` real degrees of freedom and the noise variance
    (scatter of the periods) ``2 R (P - 1)``; both estimate the same variance when there is
    no stochastic nonlinear distortion, and they are independent, so their ratio follows an
    F distribution ``F(2 (R - 1), 2 R (P - 1))`` (to first order in the noise).

    Parameters
    ----------
    realizations, periods : int
        R and P of the estimate.
    coverage : float
        Probability inside the range (central).

    Returns
    -------
    (lo, hi) or None
        Linear ratio quantiles; None when R < 2 or P < 2 (no variance estimate).
    """
    from scipy.stats import f as f_dist

    if realizations < 2 or periods < 2:
        return None
    d1, d2 = 2 * (realizations - 1), 2 * realizations * (periods - 1)
    a = 0.5 * (1.0 - coverage)
    lo, hi = f_dist.ppf([a, 1.0 - a], d1, d2)
    return float(lo), float(hi)


def fitted_params(fit: Mapping) -> EdgeParams:
    """The EdgeParams of a fit dict (nominal for any field the fit does not name)."""
    params = fit.get("parameters", {})
    known = {k: float(v["value"]) for k, v in params.items() if k in PARAM_INFO}
    try:
        return check_plausible(NOMINAL.replace(**known), "fit parameters", derived=False)
    except CubliError as exc:
        raise CubliError(f"fit parameters are not a valid edge model: {exc}") from None


def model_frf(fit: Mapping, frf: FRFData) -> dict[str, np.ndarray]:
    """Model FRF of the fitted parameters at the FRF's lines, per FRF output name.

    The sampled-data model (zero-order hold at ``frf.fs``, with the fitted delay ``tau``) is
    used unless the fit's ``model`` string says ``continuous``. Outputs of the FRF that the
    edge model does not have (generic mode) get no model.
    """
    from cubli_sysid.edge.model import frf_continuous, frf_sampled

    p = fitted_params(fit)
    if "continuous" in str(fit.get("model", "")).lower():
        Gm = frf_continuous(p, frf.f)
    else:
        Gm = frf_sampled(p, frf.f, frf.fs)
    return {name: Gm[OUTPUTS.index(name)] for name in frf.outputs if name in OUTPUTS}


# --------------------------------------------------------------------------- fit validation


def _finite_or_none(doc: Mapping, key: str, origin: str):
    v = doc.get(key)
    if v is None:
        return None
    if not _is_number(v):
        raise CubliError(f"{origin}: {key!r} must be a finite number, got {json_kind(v)} "
                         f"{_short_json(v)}")
    return float(v)


def validate_fit(doc, origin: str = "fit") -> dict:
    """Check the parts of a fit dict the report uses; returns it unchanged.

    Raises
    ------
    CubliError
        Wrong schema, or parameters / correlation of the wrong shape or type.
    """
    if not isinstance(doc, dict):
        raise CubliError(f"{origin}: not a JSON object")
    schema = doc.get("schema")
    if schema != FIT_SCHEMA:
        raise CubliError(f"{origin}: not a cubli-sysid fit (schema {schema!r}, "
                         f"expected {FIT_SCHEMA!r})")
    version = doc.get("schema_version", 1)
    if not _is_int(version) or version != 1:
        raise CubliError(f"{origin}: schema_version {version!r} is not one this tool reads")
    params = doc.get("parameters")
    if not isinstance(params, dict) or not params:
        raise CubliError(f"{origin}: 'parameters' must be a non-empty object")
    for name, p in params.items():
        where = f"{origin}: parameters.{name}"
        if not isinstance(p, dict):
            raise CubliError(f"{where} must be an object with 'value'")
        for key in ("value", "std", "nominal"):
            v = p.get(key)
            if key == "value" and v is None:
                raise CubliError(f"{where}: missing 'value'")
            if v is not None and not _is_number(v):
                raise CubliError(f"{where}.{key} must be a finite number, got {json_kind(v)} "
                                 f"{_short_json(v)}")
        for key, want in (("free", bool), ("unit", str)):
            if p.get(key) is not None and not isinstance(p[key], want):
                raise CubliError(f"{where}.{key} must be {_KIND_TEXT[want]}, got "
                                 f"{json_kind(p[key])}")
    for key in ("cost", "expected_cost", "cost_std"):
        _finite_or_none(doc, key, origin)
    _check_fields(doc, _FIT_FIELDS, origin)
    for key, fields in (("validation", _VALIDATION_FIELDS), ("uncertainty", _UNCERTAINTY_FIELDS)):
        if isinstance(doc.get(key), dict):
            _check_fields(doc[key], fields, origin, prefix=f"{key}.")
    corr = doc.get("correlation")
    if corr is not None:
        _check_correlation(corr, origin)
    if json_depth(doc) > MAX_JSON_DEPTH:
        raise CubliError(f"{origin}: nests deeper than {MAX_JSON_DEPTH} levels")
    return doc


def _check_correlation(corr, origin: str) -> None:
    """``correlation``: ``names`` (strings) and a square finite ``matrix`` of their size."""
    if not isinstance(corr, dict):
        raise CubliError(f"{origin}: 'correlation' must be an object")
    names = corr.get("names", [])
    matrix = corr.get("matrix", [])
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise CubliError(f"{origin}: correlation.names must be an array of strings")
    if not isinstance(matrix, list):
        raise CubliError(f"{origin}: correlation.matrix must be an array of rows")
    try:
        M = np.asarray(matrix, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise CubliError(f"{origin}: correlation.matrix is not numeric") from None
    if names and M.shape != (len(names), len(names)):
        raise CubliError(f"{origin}: correlation.matrix has shape {M.shape} for "
                         f"{len(names)} names")
    if not np.all(np.isfinite(M)):
        raise CubliError(f"{origin}: correlation.matrix has non-finite entries")


def _is_number(v) -> bool:
    """A finite JSON number (not a boolean)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:  # an integer beyond float range
        return False


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_str_list(v) -> bool:
    return isinstance(v, list) and all(isinstance(x, str) for x in v)


def _is_line_list(v) -> bool:
    return isinstance(v, list) and all(_is_int(x) and 0 <= x < 2**62 for x in v)


#: Types of the optional top-level fields the report reads: ``key: (test, description)``;
#: null is accepted for each (absent).
_FIT_FIELDS = {
    "outputs": (_is_str_list, "an array of output names"),
    "lines": (_is_line_list, "an array of DFT bins (integers >= 0)"),
    "converged": (lambda v: isinstance(v, bool), "true or false"),
    "verdict": (lambda v: isinstance(v, str), "a string"),
    "model": (lambda v: isinstance(v, str), "a string"),
    "model_name": (lambda v: isinstance(v, str), "a string"),
    "message": (lambda v: isinstance(v, str), "a string"),
    "warnings": (_is_str_list, "an array of strings"),
    "validation": (lambda v: isinstance(v, dict), "an object"),
    "uncertainty": (lambda v: isinstance(v, dict), "an object"),
    "settings": (lambda v: isinstance(v, dict), "an object"),
    "frf_sha256": (lambda v: isinstance(v, str), "a string"),
    "frf_file": (lambda v: isinstance(v, str), "a string"),
    "tool_version": (lambda v: isinstance(v, str), "a string"),
}

_VALIDATION_FIELDS = {
    "within_nonlinear": (lambda v: isinstance(v, bool), "true or false"),
    "detail": (lambda v: isinstance(v, str), "a string"),
}

_UNCERTAINTY_FIELDS = {
    "t95": (lambda v: _is_number(v) and v > 0, "a positive number"),
    "dof": (lambda v: _is_int(v) and 0 <= v < 2**31, "an integer >= 0"),
    "method": (lambda v: isinstance(v, str), "a string"),
}

_KIND_TEXT = {bool: "true or false", str: "a string"}


def _check_fields(doc: dict, fields: dict, origin: str, prefix: str = "") -> None:
    """Each present, non-null ``doc[key]`` passes its test of ``fields``."""
    for key, (test, text) in fields.items():
        v = doc.get(key)
        if v is not None and not test(v):
            raise CubliError(f"{origin}: '{prefix}{key}' must be {text}, got {json_kind(v)} "
                             f"{_short_json(v)}")


def _short_json(v) -> str:
    text = json.dumps(v, default=str)
    return text if len(text) <= 40 else text[:40] + "..."


def _no_constant(name: str):
    """``parse_constant`` of :func:`json.loads`: NaN and Infinity are not JSON."""
    raise CubliError(f"{name} is not a JSON number (a fit file holds null for a missing "
                     "value)")


def read_fit(path: str | Path) -> dict:
    """Read and check a fit JSON file (see :func:`validate_fit`)."""
    from cubli_sysid.io.files import check_input_file

    p = check_input_file(path, "fit")
    try:
        doc = json.loads(p.read_text(encoding="utf-8"), parse_constant=_no_constant)
    except UnicodeDecodeError:
        raise CubliError(f"{p}: not a UTF-8 text file (expected a fit JSON)") from None
    except json.JSONDecodeError as exc:
        raise CubliError(f"{p}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except RecursionError:
        raise CubliError(f"{p}: not a fit JSON (nested too deeply)") from None
    except CubliError as exc:  # NaN or Infinity
        raise CubliError(f"{p}: {exc}") from None
    validate_fit(doc, str(p))
    try:
        fitted_params(doc)
    except CubliError as exc:
        raise CubliError(f"{p}: {exc}") from None
    return doc
