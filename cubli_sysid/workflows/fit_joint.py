"""``cubli-sysid fit-joint``: the edge FRFs (and a corner FRF) to one fit of the 3D
parameters (fit JSON with the corner parameter names, and a 3D parameter file)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cubli_sysid.errors import CubliError
from cubli_sysid.fit.joint import corner_term, edge_term, fit_joint
from cubli_sysid.fit.joint_result import JointFitResult
from cubli_sysid.workflows.fit import NUMERICAL_ERRORS, is_numerical_failure, write_fit_outputs


def parse_edges(text: str | Sequence[int] | None, n_edge_files: int) -> list[int]:
    """The edge (1, 2 or 3: along ``B e_k``) of each edge FRF, in the order of the files.

    Raises
    ------
    CubliError
        Missing, malformed, repeated, or a count that differs from the edge FRFs.
    """
    if text is None:
        raise CubliError(f"--edges: say which edge each of the {n_edge_files} edge FRF(s) "
                         "was measured on (e.g. --edges 1,2,3: the edges along B e1, e2, "
                         "e3); an FRF file does not record it")
    items = [t.strip() for t in text.split(",")] if isinstance(text, str) else list(text)
    try:
        edges = [int(t) for t in items if str(t) != ""]
    except ValueError:
        raise CubliError(f"--edges: expected edge numbers 1, 2, 3 separated by commas, got "
                         f"{text!r}") from None
    bad = [e for e in edges if e not in (1, 2, 3)]
    if bad:
        raise CubliError(f"--edges: edge {bad[0]} does not exist; the edges are 1, 2, 3 "
                         "(along B e1, e2, e3)")
    if len(set(edges)) != len(edges):
        raise CubliError(f"--edges: edge listed twice in {text}; give each edge's FRF once")
    if len(edges) != n_edge_files:
        raise CubliError(f"--edges: {len(edges)} edge(s) for {n_edge_files} edge FRF file(s); "
                         "give one edge per single-input FRF, in the order of the files")
    return edges


def run_fit_joint(
    frf_paths: Sequence[str | Path],
    out_path: str | Path,
    edges: str | Sequence[int] | None = None,
    params_path: str | Path | None = None,
    params_out: str | Path | None = None,
    force: bool = False,
    **kwargs: Any,
) -> JointFitResult:
    """Read the FRF files (single-input ones are edge FRFs, one per ``edges`` entry in
    order; a 3-input one is the corner FRF), fit them jointly (:func:`fit_joint` keyword
    arguments), write the fit JSON and optionally a 3D parameter file.

    Raises
    ------
    CubliError
        Bad files or options (checked before the fit), an unidentifiable free set.
    """
    from cubli_sysid.io.files import (
        check_input_file,
        check_output_path,
        require_suffix,
        sha256_file,
    )
    from cubli_sysid.io.frf_file import read_frf
    from cubli_sysid.io.params import load_nominal3d, read_params3d
    from cubli_sysid.models import get_model

    if not frf_paths:
        raise CubliError("fit-joint: no FRF file given")
    paths = [check_input_file(p, "FRF file") for p in frf_paths]
    inputs = paths + ([params_path] if params_path else [])
    require_suffix(out_path, (".json",), "a fit file")
    check_output_path(out_path, force=force, inputs=inputs)
    if params_out is not None:
        require_suffix(params_out, (".toml",), "a parameter file (--params-out)")
        check_output_path(params_out, force=force, inputs=inputs)
        if Path(params_out).resolve() == Path(out_path).resolve():
            raise CubliError("--params-out must differ from -o/--output")
    frfs = [read_frf(p) for p in paths]
    single = [i for i, f in enumerate(frfs) if f.nu == 1]
    multi = [i for i, f in enumerate(frfs) if f.nu != 1]
    if len(multi) > 1:
        raise CubliError(f"fit-joint: {len(multi)} multi-input FRFs "
                         f"({', '.join(Path(paths[i]).name for i in multi)}); give at most "
                         "one corner FRF")
    edge_of = dict(zip(single, parse_edges(edges, len(single)), strict=True))
    terms = []
    for i, (p, frf) in enumerate(zip(paths, frfs, strict=True)):
        info = {"frf_file": Path(p).name, "frf_sha256": sha256_file(p)}
        if i in edge_of:
            terms.append(edge_term(frf, edge_of[i], **info))
        else:
            terms.append(corner_term(frf, **info))
    start = read_params3d(params_path) if params_path else load_nominal3d()
    try:
        result = fit_joint(terms, start=start, nominal=start, **kwargs)
    except NUMERICAL_ERRORS as exc:
        if not is_numerical_failure(exc):
            raise
        raise CubliError(f"the joint fit failed numerically ({type(exc).__name__}: {exc}); "
                         "check the start values (--params) and --fix values") from exc
    write_fit_outputs(out_path, params_out,
                      json.dumps(result.to_json_dict(), indent=1, allow_nan=False) + "\n",
                      result, get_model("corner"), "fit-joint",
                      ", ".join(t.frf_file or t.label for t in result.terms), force, inputs)
    return result
