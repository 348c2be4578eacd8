"""The figures of a run, written into its output set (``fblin-gym evaluate``/``identify``)."""

from __future__ import annotations

from pathlib import Path

from .distortion import plot_distortion, plot_distortion_comparison, save_figure
from .identification import plot_bla, plot_validation
from .timeseries import plot_sine_test

__all__ = ["save_evaluation_plots", "save_identification_plots"]


def save_evaluation_plots(ev, run, title: str, analyse_only: bool = False) -> list[Path]:
    """Distortion (per band) and sine-test figures of an evaluation into ``run``.

    Parameters
    ----------
    ev : Evaluation
    run : RunOutput
        The run's output set (:mod:`fblin_gym.benchmark.outputs`); each figure is registered
        as an artefact.
    title : str
    analyse_only : bool
        Only the agent's distortion figure (``fblin-gym analyse``).
    """
    written = []
    proto = ev.record["protocol"]
    bands = {"scoring": proto["band"]}
    for k, key in (("extended", "extended_band"), ("resonance", "resonance_band")):
        if proto.get(key) is not None:
            bands[k] = proto[key]
    if ev.agent_analysis is not None:
        unit = ev.spec.plant.output_unit if ev.spec is not None else "m"
        if analyse_only:
            fig = plot_distortion(ev.agent_analysis, band=(0, 1.5 * bands["scoring"][1]),
                                  title=title, unit=unit, score_band=bands["scoring"])
            path = save_figure(fig, run.artefact_path("distortion"))
            run.add_artefact("distortion", path)
            written.append(path)
        elif ev.open_loop_analysis is not None:
            for name, band in bands.items():
                fig = plot_distortion_comparison(ev.open_loop_analysis, ev.agent_analysis,
                                                 band=(0, 1.5 * band[1]),
                                                 suptitle=f"{title} ({name} band)",
                                                 unit=unit, score_band=band)
                path = save_figure(fig, run.artefact_path(f"distortion_{name}"))
                run.add_artefact(f"distortion_{name}", path)
                written.append(path)
    if ev.sine_rollout is not None and ev.spec is not None:
        spec = ev.spec
        fig = plot_sine_test(ev.sine_rollout, ev.sine_open_loop, dt=spec.dt,
                             seconds=2.0 / spec.task.sine_frequency, title=title + " — sine test",
                             input_unit=spec.plant.input_unit,
                             output_unit=spec.plant.output_unit)
        path = save_figure(fig, run.artefact_path("sine"))
        run.add_artefact("sine", path)
        written.append(path)
    return written


def save_identification_plots(report: dict, fs: float, folder, stem: str,
                              title: str) -> list[Path]:
    """BLA (Figure 3.8 style) and validation (Figure 3.9 style) figures, ``<stem>_*.png``."""
    folder = Path(folder)
    return [save_figure(plot_bla(report, title=f"{title}: BLA"), folder / f"{stem}_bla.png"),
            save_figure(plot_validation(report, fs, title=f"{title}: validation"),
                        folder / f"{stem}_validation.png")]
