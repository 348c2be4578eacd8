"""Rerun logging of an evaluation: write an .rrd headless, read it back, check contents."""

import dataclasses

import numpy as np
import pytest

pytest.importorskip("rerun")

from rerun.chunk import RrdReader

from fblin_gym.agents import make_agent
from fblin_gym.benchmark.protocol import evaluate, get_protocol
from fblin_gym.envs import env_spec
from fblin_gym.viz.rerun_log import (
    SPECTRUM_SETS,
    TIME_TIMELINE,
    log_evaluation,
    open_viewer,
)

ENV = "fblin_gym/Duffing-v0"


@pytest.fixture(scope="module")
def ev():
    # MPC + UKF records its filtered output (y_filt); with open loop and the sine test every
    # branch of the entity tree is logged.  Shorter than "quick": 3 × 3 periods of 4 s.
    proto = get_protocol(ENV, "quick", n_realisations=3, n_points=400, sine_seconds=1.0,
                         sine_transient_seconds=0.5)
    return evaluate(lambda spec, n: make_agent("mpc-ukf", spec, n), ENV, proto)


def _read(path):
    """Entity path → list of (is_static, timelines, record batch) of every chunk."""
    out = {}
    for c in RrdReader(path).stream().to_chunks():
        out.setdefault(c.entity_path, []).append((c.is_static, c.timeline_names,
                                                  c.to_record_batch()))
    return out


def _series(chunks, timeline):
    """Index values and scalars of the temporal chunks of one entity, sorted by index."""
    idx, val = [], []
    for static, timelines, rb in chunks:
        if static:
            continue
        assert timelines == [timeline]
        idx.append(rb.column(timeline).cast("int64").to_numpy())
        val.append(rb.column("Scalars:scalars").flatten().to_numpy())
    idx, val = np.concatenate(idx), np.concatenate(val)
    order = np.argsort(idx, kind="stable")
    return idx[order], val[order]


def _bar_chart(chunks):
    """Abscissa, values and widths of the static bar chart of one entity."""
    for static, timelines, rb in chunks:
        if static and "BarChart:values" in rb.schema.names:
            assert timelines == []
            freq, values = (np.asarray(rb.column(name)[0].as_py()[0]["buffer"], dtype=float)
                            for name in ("BarChart:abscissa", "BarChart:values"))
            widths = np.asarray(rb.column("BarChart:widths")[0].as_py(), dtype=float)
            return freq, values, widths
    raise AssertionError("no static bar chart")


def _static_text(chunks):
    for static, _, rb in chunks:
        if static and "TextDocument:text" in rb.schema.names:
            return rb.column("TextDocument:text").flatten()[0].as_py()
    raise AssertionError("no static text document")


def test_rrd_round_trip_entity_tree_and_whole_signals(ev, tmp_path):
    path = log_evaluation(ev, tmp_path / "sub" / "run.rrd", recording_id="test-run")
    assert path.is_file()
    reader = RrdReader(path)
    assert [s.recording_id for s in reader.recordings()] == ["test-run"]
    assert len(reader.blueprints()) == 1  # the default blueprint travels with the file
    ents = _read(path)
    R, T = ev.agent_rollout.u.shape
    dt = env_spec(ENV).dt
    for r in range(R):
        for name in ("v", "u", "y_meas", "y_true", "y_ref", "error", "y_open_loop", "y_filt"):
            assert f"/signals/realisation_{r}/{name}" in ents
    for who in ("agent", "open_loop"):
        for kind in ("excited", "odd", "even", "noise"):
            assert f"/spectra/{who}/{kind}" in ents
        assert f"/sine/{who}/y_true" in ents
    assert "/metadata/summary" in ents and "/metadata/record" in ents

    # whole signals, exact values, outputs stamped (t+1)·dt and inputs t·dt
    t_ns, y = _series(ents["/signals/realisation_1/y_true"], TIME_TIMELINE)
    assert t_ns.size == T
    np.testing.assert_array_equal(y, ev.agent_rollout.y_true[1])
    np.testing.assert_allclose(t_ns, (np.arange(T) + 1) * dt * 1e9, rtol=0, atol=1.0)
    t_ns, u = _series(ents["/signals/realisation_1/u"], TIME_TIMELINE)
    np.testing.assert_array_equal(u, ev.agent_rollout.u[1])
    np.testing.assert_allclose(t_ns, np.arange(T) * dt * 1e9, rtol=0, atol=1.0)
    _, e = _series(ents["/signals/realisation_2/error"], TIME_TIMELINE)
    np.testing.assert_array_equal(e, ev.agent_rollout.y_true[2] - ev.agent_rollout.y_ref[2])
    _, yol = _series(ents["/signals/realisation_0/y_open_loop"], TIME_TIMELINE)
    np.testing.assert_array_equal(yol, ev.open_loop_rollout.y_true[0])
    n_sine = ev.sine_rollout.n_steps
    assert _series(ents["/sine/agent/y_ref"], TIME_TIMELINE)[0].size == n_sine

    # spectra: static bar charts (on no timeline: they draw whatever timeline is shown),
    # one bar per odd detection line up to 1.5× the scoring band edge, in dB
    f_max = 1.5 * ev.record["summary"]["scoring"]["band"][1]
    _, f, level, noise = ev.open_loop_analysis.line_data("odd", band=(0.0, f_max))
    freq, db, widths = _bar_chart(ents["/spectra/open_loop/odd"])
    np.testing.assert_allclose(freq, f, rtol=1e-12)
    np.testing.assert_allclose(db, 10 * np.log10(level), rtol=1e-12)
    np.testing.assert_allclose(widths, 0.9 * ev.open_loop_analysis.f_res, rtol=1e-6)
    # the noise estimate at every line: at the odd lines the analysis' own noise
    nf, ndb, _ = _bar_chart(ents["/spectra/open_loop/noise"])
    at_odd = np.isin(np.round(nf, 9), np.round(f, 9))
    assert at_odd.sum() == f.size
    np.testing.assert_allclose(ndb[at_odd], 10 * np.log10(noise), rtol=1e-12)
    for kind in SPECTRUM_SETS:
        assert all(static for static, _, _ in ents[f"/spectra/agent/{kind}"])
    assert ev.record["env_id"] in _static_text(ents["/metadata/summary"])
    assert '"d_tot"' in _static_text(ents["/metadata/record"])


def test_subset_stride_and_analyse_only_run(ev, tmp_path):
    bare = dataclasses.replace(ev, open_loop_rollout=None, open_loop_analysis=None,
                               sine_rollout=None, sine_open_loop=None)
    path = log_evaluation(bare, tmp_path / "run.rrd", realisations=[2], stride=7)
    ents = _read(path)
    T = ev.agent_rollout.n_steps
    assert not any(p.startswith(("/signals/realisation_0", "/signals/realisation_1", "/sine",
                                 "/spectra/open_loop")) for p in ents)
    assert "/signals/realisation_2/y_open_loop" not in ents
    _, y = _series(ents["/signals/realisation_2/y_meas"], TIME_TIMELINE)
    assert y.size == -(-T // 7)
    np.testing.assert_array_equal(y, ev.agent_rollout.y_meas[2, ::7])
    assert "/spectra/agent/even" in ents


@pytest.mark.parametrize("kw, match", [({"path": "run.txt"}, "rrd"),
                                       ({"stride": 0}, "stride"),
                                       ({"realisations": [5]}, "realisations"),
                                       ({"realisations": []}, "realisations")])
def test_bad_arguments_raise(ev, tmp_path, kw, match):
    args = {"path": "run.rrd", **kw}
    args["path"] = tmp_path / args["path"]
    with pytest.raises(ValueError, match=match):
        log_evaluation(ev, **args)


def test_spawn_without_display_is_skipped_with_a_message(ev, tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    assert open_viewer(tmp_path / "x.rrd") is False
    assert "viewer" in capsys.readouterr().err
    path = log_evaluation(ev, tmp_path / "run.rrd", spawn=True, realisations=[0], stride=50)
    assert path.is_file()
