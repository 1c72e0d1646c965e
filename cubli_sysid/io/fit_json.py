"""The fit JSON file: writer and reader."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from cubli_sysid.errors import CubliError
from cubli_sysid.fit.result import SCHEMA, SCHEMA_VERSION, FitResult
from cubli_sysid.models import MODELS

# --------------------------------------------------------------------------- files


def write_fit_json(path: str | Path, result: FitResult, force: bool = False,
                   inputs: Sequence[str | Path] = ()) -> Path:
    """Write the fit JSON atomically (refuses an existing file without ``force``)."""
    from cubli_sysid.io.files import atomic_output

    text = fit_json_text(result)
    with atomic_output(path, force=force, inputs=inputs) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def fit_json_text(result: FitResult) -> str:
    """The text of a fit JSON file (strict JSON: a NaN or infinity is a ValueError)."""
    return json.dumps(result.to_json_dict(), indent=1, allow_nan=False) + "\n"


def read_fit_json(path: str | Path) -> dict:
    """Read and check a fit JSON file; returns the document as a dict.

    ``model_name`` names the model fitted (files without it are edge fits).

    Raises
    ------
    CubliError
        Missing file, not JSON, wrong schema, missing keys or malformed parameters.
    """
    p = Path(path)
    if not p.is_file():
        raise CubliError(f"fit file not found: {p}")
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CubliError(f"{p}: not a valid JSON file: {exc}") from None
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise CubliError(f"{p}: not a fit file (schema is not {SCHEMA!r})")
    if doc.get("schema_version") != SCHEMA_VERSION:
        raise CubliError(
            f"{p}: fit schema_version {doc.get('schema_version')!r}, expected {SCHEMA_VERSION}"
        )
    for key in ("parameters", "correlation", "cost", "expected_cost", "outputs", "lines",
                "converged", "verdict", "weight"):
        if key not in doc:
            raise CubliError(f"{p}: missing key {key!r}")
    params = doc["parameters"]
    if not isinstance(params, dict):
        raise CubliError(f"{p}: 'parameters' must be an object")
    name = doc.get("model_name", "edge")
    if not isinstance(name, str) or name not in MODELS:
        raise CubliError(f"{p}: unknown model_name {name!r}; known: {', '.join(MODELS)}")
    known = MODELS[name].param_info
    for name, entry in params.items():
        if name not in known:
            raise CubliError(f"{p}: unknown parameter {name!r}")
        if not isinstance(entry, dict) or not isinstance(entry.get("value"), (int, float)):
            raise CubliError(f"{p}: parameter {name} has no numeric 'value'")
    return doc
