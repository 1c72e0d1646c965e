"""``cubli-sysid estimate``: logs to an FRF file."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cubli_sysid.excitation.multisine import Design
from cubli_sysid.frf.data import OUTPUTS_DEFAULT, FRFData
from cubli_sysid.frf.estimator import (
    _with_detection,
    estimate_frf,
    frf_from_spectra,
    frf_summary,
    realization_spectra,
)


def estimate_logs(
    paths: Sequence[str | Path] | str | Path,
    output: str | Path | None = None,
    design: Design | str | Path | None = None,
    channels: str | Path | None = None,
    input: str = "u",
    outputs: Sequence[str] | None = None,
    reference: str = "r",
    max_dropped: int = 0,
    force: bool = False,
) -> FRFData:
    """Logs -> FRF (and FRF file): :func:`cubli_sysid.io.ingest.load_experiment` then
    :func:`estimate_frf`, then :func:`cubli_sysid.io.hdf5.write_frf` if ``output`` is given.

    The output is checked before any work (it must not exist without ``force`` and may not
    be one of the logs, and must end in .h5 or .hdf5: an FRF file is HDF5). The returned
    FRF's ``quality`` holds the ingest facts and the
    :func:`frf_summary`.
    """
    from cubli_sysid.io.files import check_output_path, require_suffix
    from cubli_sysid.io.frf_file import write_frf
    from cubli_sysid.io.ingest import experiment_stream, load_experiment

    plist = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
    inputs = plist + [Path(x) for x in (design, channels) if isinstance(x, (str, Path))]
    if output is not None:
        require_suffix(output, (".h5", ".hdf5"), "an FRF file")
        check_output_path(output, force=force, inputs=inputs)
    outs = tuple(outputs) if outputs is not None else OUTPUTS_DEFAULT
    frf = None
    if channels is None:
        # experiment HDF5 logs: streamed realization by realization, signal by signal
        with experiment_stream(plist, design=design, input=input, outputs=outs,
                               reference=reference) as st:
            if st is not None:
                Z = []
                Xd: list = []
                for i, rz, Rk in st.realizations():
                    Z.append(realization_spectra(st.design, rz, (input, *outs), reference, i,
                                                 reference_spectrum=Rk, detection_out=Xd))
                    st.record_spectra(i, Z[-1])
                quality = st.quality()
                quality["max_dropped"] = int(max_dropped)
                dsg = st.design
                frf = frf_from_spectra(np.stack(Z), dsg.fs, dsg.samples_per_period,
                                       dsg.lines, outs, input=input, quality=quality)
                frf = _with_detection(frf, dsg, Xd, (input, *outs))
    if frf is None:
        exp = load_experiment(plist, design=design, channels=channels, input=input,
                              outputs=outs, reference=reference, max_dropped=max_dropped)
        quality = dict(exp.metadata.get("quality", {}))
        frf = estimate_frf(exp.design, exp.realizations, outputs=outs, input=input,
                           reference=reference, quality=quality)
        dsg = exp.design
    frf.quality["summary"] = frf_summary(frf)
    if output is not None:
        write_frf(output, frf, force=force, design=dsg, inputs=inputs)
    return frf
