"""Figures a user reads first: the identification figures' title and units, the sweep axes."""

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.text import Text

from fblin_gym.viz.identification import plot_bla, plot_validation
from fblin_gym.viz.sweep import plot_sweep


def _report(**units) -> dict:
    f = np.linspace(0.1, 20.0, 200)
    g = 1.0 / (500.0 - (2 * np.pi * f) ** 2 + 2j * np.pi * f)
    t = np.arange(400) / 100.0
    y = 1e-4 * np.sin(2 * np.pi * t)
    return {"freqs": f, "G_bla": g * 1.01, "G_param": g, "sigma_total": 0.01 * np.abs(g),
            "sigma_noise": 0.001 * np.abs(g), "err_bla_pct": 12.0, "err_nl_pct": 1.0,
            "validation": {"t": t, "y": y, "y_lin": 0.9 * y, "y_nl": 0.99 * y}, **units}


def _extent(fig, text: str):
    FigureCanvasAgg(fig).draw()
    renderer = fig.canvas.get_renderer()
    (artist,) = [a for a in fig.findobj(Text) if a.get_text() == text and a.get_visible()]
    return artist.get_window_extent(renderer), renderer


def test_bla_legend_does_not_cover_the_title():
    fig = plot_bla(_report(), title="fblin_gym/Duffing-v0: BLA")
    title, renderer = _extent(fig, "fblin_gym/Duffing-v0: BLA")
    (ax,) = fig.axes
    legend = ax.get_legend().get_window_extent(renderer)
    assert not title.overlaps(legend), (title, legend)
    assert title.y0 >= legend.y1 - 1.0  # the title above the legend
    fig_box = fig.bbox
    assert fig_box.x0 <= title.x0 and title.x1 <= fig_box.x1 and title.y1 <= fig_box.y1


def test_user_data_figures_carry_no_plant_unit():
    """Measured data carry no units: the labels say dB, never the Duffing's m/N."""
    fig = plot_bla(_report())
    assert fig.axes[0].get_ylabel() == "magnitude [dB]"
    fig = plot_validation(_report(), fs=100.0)
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert labels == ["output", "level [dB]"]


@pytest.mark.parametrize(("inp", "out"), [("N", "m"), ("V", "m")])
def test_task_figures_carry_the_plant_units(inp, out):
    fig = plot_bla(_report(input_unit=inp, output_unit=out))
    assert fig.axes[0].get_ylabel() == f"magnitude [dB re 1 {out}/{inp}]"
    fig = plot_validation(_report(input_unit=inp, output_unit=out), fs=100.0)
    assert [ax.get_ylabel() for ax in fig.axes] == [f"output [{out}]", f"level [dB re 1 {out}]"]


def test_identify_task_reports_the_plant_units():
    """``identify_task`` hands the plant's units to the figures (Beam: V in, m out)."""
    from fblin_gym import env_spec
    from fblin_gym.benchmark.identification import identify_task

    _, rep, _ = identify_task("fblin_gym/Beam-v0", quick=True, n_realisations=3, n_periods=3,
                              n_points=env_spec("fblin_gym/Beam-v0").np_max * 100, max_nfev=1)
    assert (rep["input_unit"], rep["output_unit"]) == ("V", "m")
    assert plot_bla(rep).axes[0].get_ylabel() == "magnitude [dB re 1 m/V]"


def _rows(env_id: str) -> list[dict]:
    rows = []
    for kc in (8e7, 1e8, 1.2e8):
        for noise in (1e-6, 3.8e-6):
            rows.append({"env_id": env_id, "agent": "fl-physics", "model": None, "config": "",
                         "status": "ok", "kc": kc, "noise_std": noise,
                         "d_tot_db": -40.0 - kc / 1e8, "d_tot_open_loop_db": -20.0})
    return rows


@pytest.mark.parametrize(("env_id", "xkey", "xlabel"),
                         [("fblin_gym/Duffing-v0", "kc", "kc [N/m³]"),
                          ("fblin_gym/Beam-v0", "kc", "kc [V/m³]"),
                          ("fblin_gym/Duffing-v0", "noise_std", "noise_std [m]")])
def test_sweep_axes_carry_units(env_id, xkey, xlabel):
    other = "noise_std" if xkey == "kc" else "kc"
    fig = plot_sweep(_rows(env_id), [xkey, other])
    (ax,) = fig.axes
    assert ax.get_xlabel() == xlabel
    assert ax.get_ylabel().startswith("D_tot [dBc]")
