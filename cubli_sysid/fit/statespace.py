"""The fitted model of a fit as a state-space model, and as a python-control ``StateSpace``.

:func:`fit_statespace` takes a :class:`~cubli_sysid.fit.result.FitResult` or a fit JSON
document and returns the :class:`~cubli_sysid.edge.statespace.StateSpaceModel` of its
fitted parameters: discrete (the sampled-data model the fit used, whose frequency response
is the fit's model FRF) or continuous. :func:`to_statespace` converts it to python-control
(the optional extra ``cubli-sysid[control]``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from cubli_sysid.edge.statespace import StateSpaceModel, edge_statespace
from cubli_sysid.errors import CubliError
from cubli_sysid.fit.estimator import params_from_fit


def _params_fs(fit: Any) -> tuple[str, Any, float | None]:
    """Model name, fitted parameters and sample rate of a FitResult or a fit dict."""
    if isinstance(fit, Mapping):
        name = str(fit.get("model_name", "edge"))
        fs = fit.get("fs")
        return name, params_from_fit(fit), (float(fs) if fs is not None else None)
    model = getattr(fit, "model", None)
    if model is None or not hasattr(fit, "params"):
        raise CubliError(f"not a fit: {type(fit).__name__} (give a FitResult or a fit JSON "
                         "document)")
    return model.name, fit.params, float(fit.fs)


def fit_statespace(fit: Any, discrete: bool = True) -> StateSpaceModel:
    """State-space model of the fitted parameters.

    Parameters
    ----------
    fit : FitResult or dict
        A fit result, or a fit JSON document (``read_fit_json``).
    discrete : bool
        The sampled-data (zero-order hold) model at the fit's ``fs``, whose frequency
        response is the fit's model FRF, the input delay included as delay states; or the
        continuous model with the delay as ``input_delay``.

    Returns
    -------
    StateSpaceModel

    Raises
    ------
    CubliError
        A fit of a model other than the edge, or a discrete model without ``fs``.
    """
    name, params, fs = _params_fs(fit)
    if name != "edge":
        raise CubliError(f"state-space export covers the edge model; this fit is of {name!r}")
    if discrete and fs is None:
        raise CubliError("the fit records no sample rate 'fs': a discrete model needs one")
    return edge_statespace(params, fs, discrete=discrete)


def to_statespace(fit: Any, discrete: bool = True):
    """The fitted model as a python-control ``StateSpace`` (needs ``cubli-sysid[control]``).

    Parameters
    ----------
    fit : FitResult or dict
        See :func:`fit_statespace`.
    discrete : bool
        Discrete (``dt`` = the fit's sample time) or continuous. A continuous model with a
        fitted or fixed input delay ``tau > 0`` is refused: a ``StateSpace`` holds no
        delay (use the discrete model, exact, or ``control.pade`` on the delay).

    Returns
    -------
    control.StateSpace
        Named states, inputs and outputs (``sys.state_labels`` ...).

    Raises
    ------
    CubliError
        python-control is not installed, or the continuous model has a delay.
    """
    try:
        import control
    except ImportError:
        raise CubliError("to_statespace needs python-control: pip install "
                         "'cubli-sysid[control]'") from None
    m = fit_statespace(fit, discrete=discrete)
    if m.input_delay:
        raise CubliError(f"the continuous model has an input delay tau = {m.input_delay:g} s, "
                         "which a StateSpace cannot hold; use discrete=True (exact) or "
                         "control.pade")
    return control.ss(m.A, m.B, m.C, m.D, m.dt if m.discrete else 0,
                      states=list(m.state_names), inputs=list(m.input_names),
                      outputs=list(m.output_names), name="cubli_edge_fit")
