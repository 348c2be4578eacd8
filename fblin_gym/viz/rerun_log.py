"""Log an evaluation run to a rerun recording (``fblin-gym evaluate … --rerun FILE.rrd``).

Entity tree (stable; every path is created by one ``log_*`` function below)::

    /signals/realisation_{r}/{v,u,y_meas,y_true,y_ref,error,y_open_loop,y_filt}
    /sine/{agent,open_loop}/{v,u,y_true,y_ref,error,y_filt}
    /spectra/{agent,open_loop}/{excited,odd,even,noise}
    /metadata/summary      Markdown: the record summary (as printed by the CLI)
    /metadata/record       the result record as JSON (spectra left out)

Timelines
---------
``time`` (duration, seconds)
    Signals, sent whole with :func:`rerun.send_columns` (one chunk per signal, no
    per-sample logging).  Following :class:`~fblin_gym.benchmark.rollout.Rollout`,
    ``u[:, t]`` and ``v[:, t]`` (held over ``[t, t+1)``) are stamped ``t·Δt``; ``y_*[:, t]``
    and ``error = y_true − y_ref`` (outputs at ``t+1``) ``(t+1)·Δt``; the agent's filtered
    output ``y_filt[:, t]`` ``t·Δt``.  ``y_open_loop`` is open loop's true output on the
    same seed (the "before").

Spectra
-------
The distortion spectra are static bar charts (:class:`rerun.BarChart`, one per line set,
frequency [Hz] as the abscissa): the levels [dB re 1 m] of the distortion analysis at the
excited, odd and even detection lines and the noise estimate at every line (thinner, grey
bars behind them), up to 1.5× the highest band edge; open loop (before) and the agent
(after).  A bar hangs from 0 dB down to its level, so the bars' lower ends trace the
spectrum.  Static data on no timeline draw as soon as the recording is opened, whatever
timeline the time panel shows: a time-series view always plots against the selected
timeline (rerun-io/rerun#8050), which would leave a spectrum on a frequency timeline empty
until the reader switches to it.

The blueprint puts one tab per realisation (inputs, outputs, tracking error), a sine-test
tab, the two spectrum views and the run summary side by side.

Size: about 21 bytes per logged sample (time stamp, value and rerun's row id); measured
17 MB for the quick protocol (3 × 30 000 samples × 8 signals) and 343 MB in 3.3 s for
the thesis protocol (10 × 200 000 × 8); ``realisations`` and ``stride`` reduce it
(``stride=10``: 32 MB).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from matplotlib.colors import to_rgb

from ..analysis.distortion import power_db
from .style import COLORS

__all__ = ["SPECTRUM_SETS", "TIME_TIMELINE", "build_blueprint", "log_evaluation",
           "log_metadata", "log_signals", "log_sine", "log_spectra", "open_viewer"]

TIME_TIMELINE = "time"
SPECTRUM_SETS = ("noise", "excited", "odd", "even")
"""The line sets of a spectrum view, in drawing order (the noise behind the levels)."""
# bar width as a share of the frequency resolution: the levels over the noise bars
_BAR_WIDTH = {"noise": 0.45, "excited": 0.9, "odd": 0.9, "even": 0.9}
# levels more than this far below the top line are clipped (exact zeros are floored at
# -3000 dB by power_db), as in fblin_gym.viz.distortion
_DB_RANGE = 350.0


def _rgb(name: str) -> list[int]:
    return [round(255 * c) for c in to_rgb(name)]


# Colours: the roles of fblin_gym.viz.style.COLORS (thesis Fig. 3.3: output, odd red, even
# blue, noise grey) in tones readable on the viewer's dark and light themes (black and
# pure blue are not).
# signal name → (legend, colour)
_SIGNAL_STYLE = {
    "v": ("v (outer input)", "tab:green"),
    "u": ("u (plant input)", "tab:blue"),
    "y_meas": ("y measured", "tab:gray"),
    "y_true": ("y true", "tab:blue"),
    "y_ref": ("y_ref (target)", "tab:orange"),
    "y_open_loop": ("y open loop", "tab:purple"),
    "y_filt": ("ŷ (agent's filter)", "tab:cyan"),
    "error": ("y_true − y_ref", "tab:red"),
}
# line set → bar colour (the legend names the entity: excited, odd, even, noise)
_SPECTRUM_COLOUR = {"excited": "goldenrod", "odd": COLORS["odd"], "even": "dodgerblue",
                    "noise": COLORS["noise"]}
_INPUTS = ("v", "u")
_OUTPUTS = ("y_meas", "y_true", "y_ref", "y_open_loop", "y_filt")


def _send_series(rec: rr.RecordingStream, path: str, times: np.ndarray,
                 values: np.ndarray, timeline: str, duration: bool) -> None:
    index = (rr.TimeColumn(timeline, duration=times) if duration
             else rr.TimeColumn(timeline, sequence=times))
    rec.send_columns(path, indexes=[index],
                     columns=rr.Scalars.columns(scalars=np.ascontiguousarray(values,
                                                                           dtype=np.float64)))


def _style_line(rec: rr.RecordingStream, path: str, name: str) -> None:
    legend, colour = _SIGNAL_STYLE[name]
    rec.log(path, rr.SeriesLines(names=legend, colors=_rgb(colour), widths=1.0), static=True)


def _rollout_signals(ro, r: int, sl: slice) -> dict[str, tuple[np.ndarray, int]]:
    """Signal name → (values, time offset in samples) of realisation ``r``."""
    out = {"v": (ro.v[r, sl], 0), "u": (ro.u[r, sl], 0), "y_meas": (ro.y_meas[r, sl], 1),
           "y_true": (ro.y_true[r, sl], 1), "y_ref": (ro.y_ref[r, sl], 1),
           "error": (ro.y_true[r, sl] - ro.y_ref[r, sl], 1)}
    yf = ro.extra.get("y_filt")
    if yf is not None:
        out["y_filt"] = (yf[r, sl], 0)
    return out


def log_signals(rec: rr.RecordingStream, ev, dt: float, realisations, stride: int) -> list[str]:
    """``/signals/realisation_{r}/…``: whole multisine signals of each realisation.

    Parameters
    ----------
    rec : rerun.RecordingStream
    ev : Evaluation
        ``ev.agent_rollout`` (arrays (R, T)); ``ev.open_loop_rollout`` (R, T) or None.
    dt : float
        Agent sample time [s].
    realisations : sequence of int
        Rows of the rollout arrays to log.
    stride : int
        Log every ``stride``-th sample.

    Returns
    -------
    list of str
        The realisation entity paths logged.
    """
    ro, ol = ev.agent_rollout, ev.open_loop_rollout
    T = ro.n_steps
    sl = slice(0, T, stride)
    k = np.arange(T)[sl]
    paths = []
    for r in realisations:
        base = f"/signals/realisation_{r}"
        sig = _rollout_signals(ro, r, sl)
        if ol is not None:
            sig["y_open_loop"] = (ol.y_true[r, sl], 1)
        for name, (values, offset) in sig.items():
            _send_series(rec, f"{base}/{name}", (k + offset) * dt, values, TIME_TIMELINE,
                         duration=True)
            _style_line(rec, f"{base}/{name}", name)
        paths.append(base)
    return paths


def log_sine(rec: rr.RecordingStream, ev, dt: float, stride: int) -> list[str]:
    """``/sine/{agent,open_loop}/…``: the sine test (rollouts of shape (1, T)).

    Returns the entity paths logged (none if the run had no sine test).
    """
    paths = []
    for who, ro in (("agent", ev.sine_rollout), ("open_loop", ev.sine_open_loop)):
        if ro is None:
            continue
        sl = slice(0, ro.n_steps, stride)
        k = np.arange(ro.n_steps)[sl]
        base = f"/sine/{who}"
        for name, (values, offset) in _rollout_signals(ro, 0, sl).items():
            _send_series(rec, f"{base}/{name}", (k + offset) * dt, values, TIME_TIMELINE,
                         duration=True)
            _style_line(rec, f"{base}/{name}", name)
        paths.append(base)
    return paths


def _spectrum_series(analysis, f_max: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Line set → (frequency [Hz], level [dB]) up to ``f_max``; noise at every line."""
    out, noise_f, noise_p = {}, [], []
    for kind in ("excited", "odd", "even"):
        _q, f, level, noise = analysis.line_data(kind, band=(0.0, f_max))
        out[kind] = (f, np.atleast_1d(power_db(level)))
        noise_f.append(f)
        noise_p.append(noise)
    f = np.concatenate(noise_f)
    order = np.argsort(f, kind="stable")
    out["noise"] = (f[order], np.atleast_1d(power_db(np.concatenate(noise_p)[order])))
    return out


def log_spectra(rec: rr.RecordingStream, ev, f_max: float) -> list[str]:
    """``/spectra/{agent,open_loop}/{excited,odd,even,noise}``: static bar charts.

    Parameters
    ----------
    rec : rerun.RecordingStream
    ev : Evaluation
        ``ev.agent_analysis`` and ``ev.open_loop_analysis`` (DistortionAnalysis or None).
    f_max : float
        Highest frequency logged [Hz].

    Returns
    -------
    list of str
        The spectrum entity paths logged.
    """
    paths = []
    for who, an in (("open_loop", ev.open_loop_analysis), ("agent", ev.agent_analysis)):
        if an is None:
            continue
        series = _spectrum_series(an, f_max)
        top = max(float(np.max(lv)) for _, lv in series.values() if lv.size)
        for kind in SPECTRUM_SETS:
            f, level = series[kind]
            if f.size == 0:
                continue
            colour = _SPECTRUM_COLOUR[kind]
            rec.log(f"/spectra/{who}/{kind}",
                    rr.BarChart(np.maximum(level, top - _DB_RANGE), abscissa=f,
                                widths=np.full(f.shape, _BAR_WIDTH[kind] * float(an.f_res)),
                                color=_rgb(colour)),
                    static=True)
        paths.append(f"/spectra/{who}")
    return paths


def log_metadata(rec: rr.RecordingStream, record: dict) -> None:
    """``/metadata/summary`` (Markdown) and ``/metadata/record`` (JSON), static.

    Also names the recording ``"<env_id> — <agent>"``.
    """
    from ..benchmark.results import format_record

    agent = record.get("agent", {})
    title = f"{record.get('env_id')} — {agent.get('label') or agent.get('name')}"
    prov = record.get("provenance", {})
    md = "\n".join([
        f"# {title}", "",
        f"protocol **{record['protocol']['name']}**, commit `{prov.get('git_commit')}`"
        f"{' (dirty)' if prov.get('git_dirty') else ''}, {prov.get('date')}", "",
        "```", format_record(record), "```", "",
        f"command: `{' '.join(map(str, prov.get('command') or []))}`"])
    rec.log("/metadata/summary", rr.TextDocument(md, media_type=rr.MediaType.MARKDOWN),
            static=True)
    slim = {k: v for k, v in record.items() if k != "spectra"}
    rec.log("/metadata/record", rr.TextDocument(json.dumps(slim, indent=1, default=repr),
                                                media_type=rr.MediaType.TEXT), static=True)
    rec.send_recording_name(title)


def _signal_views(base: str, name: str) -> rrb.Vertical:
    def view(title: str, names) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(name=title, origin=base,
                                  contents=[f"$origin/{n}" for n in names],
                                  plot_legend=rrb.PlotLegend(visible=True))

    return rrb.Vertical(view("inputs [N]", _INPUTS), view("outputs [m]", _OUTPUTS),
                        view("tracking error [m]", ("error",)), name=name)


def build_blueprint(signal_paths: list[str], sine_paths: list[str],
                    spectra_paths: list[str]) -> rrb.Blueprint:
    """Layout: signal tabs (per realisation, sine test) | spectra and run summary.

    Parameters
    ----------
    signal_paths, sine_paths, spectra_paths : list of str
        Entity paths of the realisations, sine-test rollouts and spectra logged.
    """
    tabs = [_signal_views(p, f"realisation {p.rsplit('_', 1)[-1]}") for p in signal_paths]
    tabs += [_signal_views(p, f"sine test, {p.rsplit('/', 1)[-1].replace('_', ' ')}")
             for p in sine_paths]
    right = [rrb.BarChartView(
        name=f"spectrum, {p.rsplit('/', 1)[-1].replace('_', ' ')} [dB re 1 m] vs "
             "frequency [Hz]", origin=p,
        plot_legend=rrb.PlotLegend(visible=True)) for p in spectra_paths]
    right.append(rrb.TextDocumentView(name="run summary", origin="/metadata/summary"))
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Tabs(*tabs, active_tab=0, name="signals"),
                       rrb.Vertical(*right, name="analysis"), column_shares=[3, 2]),
        # no TimePanel(timeline=…): the viewer can read the blueprint before the data, and
        # a panel naming a timeline it has not seen yet warns `Timeline "time" not found`;
        # the recording has only that timeline, so the viewer selects it by itself
        collapse_panels=False)


def open_viewer(path) -> bool:
    """Open ``path`` in the rerun viewer (detached); ``False`` with a message if impossible.

    Needs the ``rerun`` executable (installed with rerun-sdk) and, on Linux, a display.
    """
    exe = shutil.which("rerun")
    if exe is None:
        print("rerun viewer not found on PATH; open the file with `rerun FILE.rrd`",
              file=sys.stderr)
        return False
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                 or os.environ.get("WAYLAND_DISPLAY")):
        print(f"no display (DISPLAY/WAYLAND_DISPLAY unset): not opening the viewer; run "
              f"`rerun {path}` where a display is available", file=sys.stderr)
        return False
    subprocess.Popen([exe, str(path)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                     stderr=subprocess.DEVNULL, start_new_session=True)
    return True


def log_evaluation(ev, path, spawn: bool = False, realisations=None, stride: int = 1,
                   recording_id: str | None = None) -> Path:
    """Write an :class:`~fblin_gym.benchmark.protocol.Evaluation` to a rerun ``.rrd`` file.

    Parameters
    ----------
    ev : Evaluation
        Record, rollouts (arrays (n_envs, T)) and distortion analyses of a run.
    path : str or Path
        Output file (``.rrd``); its folder is created.
    spawn : bool
        Afterwards open the file in the rerun viewer if one can be started
        (:func:`open_viewer`; skipped with a message otherwise).
    realisations : sequence of int, optional
        Realisations to log (default: all).
    stride : int
        Log every ``stride``-th sample of the time signals (1: whole signals).
    recording_id : str, optional
        Recording id (default: a random UUID).

    Returns
    -------
    Path
        The file written.
    """
    path = Path(path)
    if path.suffix != ".rrd":
        raise ValueError(f"path must end in .rrd, got {str(path)!r}")
    if not isinstance(stride, int | np.integer) or stride < 1:
        raise ValueError(f"stride must be an integer >= 1, got {stride!r}")
    R = ev.agent_rollout.u.shape[0]
    reals = list(range(R)) if realisations is None else [int(r) for r in realisations]
    bad = [r for r in reals if not 0 <= r < R]
    if bad or not reals:
        raise ValueError(f"realisations must be a non-empty subset of 0…{R - 1}, got "
                         f"{realisations!r}")
    dt = ev.spec.dt
    proto = ev.record["protocol"]
    bands = [b[1] for b in (proto["band"], proto.get("extended_band"),
                            proto.get("resonance_band")) if b is not None]
    f_max = 1.5 * max(bands)

    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("fblin_gym", recording_id=recording_id or str(uuid.uuid4()),
                             send_properties=False)
    has_sine = [who for who, ro in (("agent", ev.sine_rollout),
                                    ("open_loop", ev.sine_open_loop)) if ro is not None]
    has_spec = [who for who, an in (("open_loop", ev.open_loop_analysis),
                                    ("agent", ev.agent_analysis)) if an is not None]
    blueprint = build_blueprint([f"/signals/realisation_{r}" for r in reals],
                                [f"/sine/{w}" for w in has_sine],
                                [f"/spectra/{w}" for w in has_spec])
    rec.save(path)
    try:
        log_metadata(rec, ev.record)
        log_signals(rec, ev, dt, reals, int(stride))
        log_sine(rec, ev, dt, int(stride))
        log_spectra(rec, ev, f_max)
        rec.send_blueprint(blueprint, make_active=True, make_default=True)
        rec.flush()
    finally:
        rec.disconnect()
    if spawn:
        open_viewer(path)
    return path
