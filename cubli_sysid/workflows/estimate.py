"""``cubli-sysid estimate``: logs to an FRF file."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cubli_sysid.errors import CubliError
from cubli_sysid.excitation.multisine import Design
from cubli_sysid.frf.data import OUTPUTS_DEFAULT, FRFData
from cubli_sysid.frf.estimator import (
    TRANSIENT,
    _with_detection,
    estimate_frf,
    frf_from_lpm,
    frf_from_period_stats,
    frf_summary,
    lpm_realization_spectra,
    period_scatter,
    realization_spectra,
    with_transient_check,
)


def estimate_logs(
    paths: Sequence[str | Path] | str | Path,
    output: str | Path | None = None,
    design: Design | str | Path | None = None,
    channels: str | Path | None = None,
    input: str = "u",
    outputs: Sequence[str] | None = None,
    reference: str | None = "r",
    max_dropped: int = 0,
    force: bool = False,
    salvage: bool = False,
    order: Sequence[int] | str | None = None,
    starts: Sequence[float] | None = None,
    transient: str = "lpm",
) -> FRFData:
    """Logs -> FRF (and FRF file): :func:`cubli_sysid.io.ingest.load_experiment` then
    :func:`estimate_frf`, then :func:`cubli_sysid.io.hdf5.write_frf` if ``output`` is given.

    The output is checked before any work (it must not exist without ``force`` and may not
    be one of the logs, and must end in .h5 or .hdf5: an FRF file is HDF5). The returned
    FRF's ``quality`` holds the ingest facts and the
    :func:`frf_summary`. ``reference=None`` (no reference logged), ``salvage``, ``order``
    and ``starts`` are those of :func:`cubli_sysid.io.ingest.load_experiment`;
    ``transient`` (``"lpm"`` or ``"skip"``) that of :func:`estimate_frf`.
    """
    from cubli_sysid.io.files import check_output_path, refuse_special_file, require_suffix
    from cubli_sysid.io.frf_file import write_frf

    if transient not in TRANSIENT:
        raise CubliError(f"--transient: unknown method {transient!r}; choose "
                         f"{', '.join(TRANSIENT)}")
    plist = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
    inputs = plist + [Path(x) for x in (design, channels) if isinstance(x, (str, Path))]
    if output is not None:
        require_suffix(output, (".h5", ".hdf5"), "an FRF file")
        check_output_path(output, force=force, inputs=inputs)
    for p in plist:  # a FIFO or a device as a log would block or never end
        refuse_special_file(p, "log")
    from cubli_sysid.io.corner_ingest import estimate_corner_logs, is_corner_request

    if is_corner_request(plist, design, channels):  # multi-input logs (docs/corner.md)
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            dsg3: list = []
            frf = estimate_corner_logs(plist, design, channels, outputs, max_dropped,
                                       transient=transient, design_out=dsg3)
            check_signals(frf)  # a dead or overflowing channel, by name
        if output is not None:  # with the design it used as /design3d (corner logs)
            write_frf(output, frf, force=force, design=dsg3[0] if dsg3 else None,
                      inputs=inputs)
        return frf
    outs = tuple(outputs) if outputs is not None else OUTPUTS_DEFAULT
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        # overflow and 0/0 warnings of a dead or overflowing signal: refused below, by name
        warnings.simplefilter("ignore", RuntimeWarning)
        frf, dsg = _estimate(plist, design, channels, input, outs, reference, max_dropped,
                             {"salvage": salvage, "order": order, "starts": starts},
                             transient=transient)
        check_signals(frf)
    frf.quality["summary"] = frf_summary(frf)
    if output is not None:
        write_frf(output, frf, force=force, design=dsg, inputs=inputs)
    return frf


def _estimate(plist: list[Path], design, channels, input: str, outs: tuple[str, ...],  # noqa: ANN001
              reference: str | None, max_dropped: int, opts: dict | None = None,
              transient: str = "lpm") -> tuple[FRFData, Design]:
    """The FRF of the logs and the design it was estimated with (see :func:`estimate_logs`)."""
    from cubli_sysid.io.ingest import experiment_stream, load_experiment

    opts = {k: v for k, v in (opts or {}).items() if v}
    frf = None
    if channels is None and reference is not None and not opts:
        # experiment HDF5 logs: streamed realization by realization, signal by signal
        with experiment_stream(plist, design=design, input=input, outputs=outs,
                               reference=reference) as st:
            if st is not None:
                Z = []
                Xd: list = []
                check: list = []
                sigs = (input, *outs)
                for i, rz, Rk in st.realizations():
                    if transient == "lpm":
                        per: list = []
                        Z.append(lpm_realization_spectra(
                            st.design, rz, sigs, reference, i, reference_spectrum=Rk,
                            detection_out=Xd, period_out=per))
                        st.record_spectra(i, per[-1])
                    else:  # the periods' mean and scatter kept, not their spectra
                        Zi = realization_spectra(st.design, rz, sigs, reference, i,
                                                 reference_spectrum=Rk, detection_out=Xd,
                                                 transient_out=check)
                        st.record_spectra(i, Zi)
                        Z.append(period_scatter(Zi))
                quality = st.quality()
                quality["max_dropped"] = int(max_dropped)
                dsg = st.design
                if transient == "lpm":
                    frf = frf_from_lpm(Z, dsg, outs, input=input, quality=quality)
                else:
                    frf = frf_from_period_stats(Z, dsg.periods, dsg.fs,
                                                dsg.samples_per_period, dsg.lines, outs,
                                                input=input, quality=quality)
                    frf = with_transient_check(frf, dsg, check, sigs)
                frf = _with_detection(frf, dsg, Xd, sigs)
    if frf is None:
        exp = load_experiment(plist, design=design, channels=channels, input=input,
                              outputs=outs, reference=reference, max_dropped=max_dropped,
                              **opts)
        quality = dict(exp.metadata.get("quality", {}))
        # without a logged reference the realizations are aligned on the measured input
        frf = estimate_frf(exp.design, exp.realizations, outputs=outs, input=input,
                           reference=reference if reference is not None else input,
                           quality=quality, transient=transient)
        dsg = exp.design
    return frf, dsg


#: Largest spectrum magnitude accepted: its squares and cross products (variances,
#: covariances) must stay below the float64 limit (1.8e308) with room for sums.
_HUGE = 1e150


def check_signals(frf: FRFData) -> None:
    """Refuse an FRF that its own readers would refuse or the fit could not weight, naming
    the signal: values that overflow in the spectra (non-finite spectra, FRFs or
    variances), or a dead signal (no response at all, or zero variance at excited lines).

    Raises
    ------
    CubliError
        ``signal omega_w: ...`` with what is wrong and at how many lines.
    """
    spectra = [(n, frf.U_R[j]) for j, n in enumerate(frf.inputs)] + \
        [(n, frf.Y_R[i]) for i, n in enumerate(frf.outputs)]
    for name, X in spectra:  # first the signal whose values are too large, by its spectrum
        with np.errstate(invalid="ignore"):
            big = ~(np.abs(X) < _HUGE)
        if big.any():
            raise CubliError(f"signal {name}: values too large, its spectrum reaches "
                             f"{np.nanmax(np.abs(np.where(big, X, 0))):.3g} at {int(big.sum())} "
                             "line(s) and overflows in the variances; check the channel's "
                             "scale or unit")
    for i, name in enumerate(frf.outputs):
        parts = {"spectrum": frf.Y_R[i], "FRF": frf.G[i], "total variance": frf.var_total[i],
                 "noise variance": frf.var_noise[i]}
        for what, a in parts.items():
            bad = ~np.isfinite(a)
            if bad.any():
                raise CubliError(
                    f"signal {name}: its {what} is not finite at {int(bad.sum())} of "
                    f"{a.size} line(s) (values too large: they overflow in the spectra; "
                    "check the channel's scale or unit)")
        if not np.any(frf.Y_R[i]):
            raise CubliError(f"signal {name}: no response at any excited line (constant or "
                             "all zero: a dead sensor or a wrong channel?)")
        for what in ("total variance", "noise variance"):
            zero = parts[what] <= 0
            if zero.any():
                raise CubliError(
                    f"signal {name}: zero {what} at {int(zero.sum())} of {zero.size} "
                    "line(s) (a dead, constant or too coarsely quantized signal, or values "
                    "so small that they underflow); the fit could not weight it")
    for what, label in (("cov_total", "total"), ("cov_noise", "noise")):
        if not np.all(np.isfinite(getattr(frf, what))):
            raise CubliError(f"the FRF's {label} covariances are not finite (signals too "
                             "large for the spectra; check the channels' scales)")
    if frf.detection is not None:
        det = frf.detection
        for j, name in enumerate(det.signals):
            if not (np.all(np.isfinite(det.power[j])) and np.all(np.isfinite(det.noise[j]))):
                raise CubliError(f"signal {name}: its detection-line spectra overflow "
                                 "(values too large; check the channel's scale or unit)")
