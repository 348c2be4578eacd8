"""The static leaderboard site (``fblin-gym leaderboard --html DIR``), in a real browser.

The site is built once from a few committed records (a seed group, robustness records) by
the CLI; the page checks run in headless Chromium (Debian's package, Selenium): every page
loads with no console error, a table holds one row per entry, clicking a header sorts,
pictures load and a screenshot is not blank.
"""

import html.parser
import io
import json
import shutil
import urllib.parse
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("markdown_it")
pytest.importorskip("rliable")  # the suite page's aggregates

from fblin_gym.cli import main

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "leaderboards" / "results"
RECORDS = {
    "Duffing-v0": ["open-loop", "fl-physics", "fl-inverse", "mpc-ukf", "ppo-s0", "ppo-s1",
                   "ppo-s2"],
    "BeamPerturbed-v0": ["open-loop", "mpc-ukf"],
}
# entries (rows): the three PPO seeds share one row
ROWS = {"Duffing-v0": ["open-loop", "fl-physics", "fl-inverse", "mpc-ukf", "ppo"],
        "BeamPerturbed-v0": ["open-loop", "mpc-ukf"]}
PAGES = ["index.html", "Duffing-v0.html", "BeamPerturbed-v0.html", "suite.html"]


TRACED = "Duffing-v0__mpc-ukf"  # the record whose sine test the fixture re-runs for a trace


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("site")
    res = tmp / "results"
    res.mkdir()
    for env, labels in RECORDS.items():
        for label in labels:
            shutil.copy(RESULTS / f"{env}__{label}.json", res)
    pages = tmp / "pages"  # the learning curves as committed; the traces made here
    shutil.copytree(ROOT / "leaderboards" / "curves", pages / "curves")
    assert main(["leaderboard", "--results", str(res), "--out", str(pages), "--sine-traces",
                 "--only", TRACED]) == 0
    out = tmp / "html"
    assert main(["leaderboard", "--results", str(res), "--out", str(pages),
                 "--html", str(out)]) == 0
    return out


class _Refs(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.refs, self.ids = [], set()

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "id" in a:
            self.ids.add(a["id"])
        for k in ("href", "src"):
            if a.get(k):
                self.refs.append((tag, a[k]))


def _parse(path):
    p = _Refs()
    p.feed(path.read_text(encoding="utf-8"))
    return p


def test_site_is_self_contained_and_every_link_resolves(site):
    for page in PAGES:
        assert (site / page).is_file()
    for env, labels in RECORDS.items():
        for label in labels:  # records copied byte for byte
            name = f"{env}__{label}.json"
            assert (site / "results" / name).read_bytes() == (RESULTS / name).read_bytes()
    n_links = 0
    for page in site.glob("*.html"):
        parsed = _parse(page)
        for tag, ref in parsed.refs:
            parts = urllib.parse.urlsplit(ref)
            if ref.startswith("data:"):
                continue
            assert not parts.scheme and not parts.netloc, f"{page.name}: {tag} {ref} leaves"
            if parts.path:
                target = site / urllib.parse.unquote(parts.path)
                assert target.exists(), f"{page.name}: {ref} does not exist"
                n_links += 1
            if parts.fragment and (not parts.path or parts.path.endswith(".html")):
                ids = _parse(target).ids if parts.path else parsed.ids
                assert parts.fragment in ids, f"{page.name}: no anchor for {ref}"
    assert n_links > 50


def test_tables_hold_the_records_figures(site):
    # independent truth: the D_tot and score of mpc-ukf straight from its JSON record
    rec = json.loads((RESULTS / "Duffing-v0__mpc-ukf.json").read_text())
    text = (site / "Duffing-v0.html").read_text(encoding="utf-8")
    d_tot = f"{rec['summary']['scoring']['d_tot']:.2f}"
    row = text[text.index('href="#mpc-ukf-thesis"'):]
    row = row[:row.index("</tr>")]
    assert "<td" in row and d_tot in row
    # every record with spectra has its spectra and sine-test figures on its task's page: a
    # time plot for the record with a trace, the labelled bar chart for the others
    for label in RECORDS["Duffing-v0"]:
        traced = f"Duffing-v0__{label}" == TRACED
        for kind in ("spectra", "sine" if traced else "sine_bars"):
            src = f"figures/Duffing-v0__{label}.{kind}.png"
            assert src in text and (site / src).stat().st_size > 5000
        assert (f"figures/Duffing-v0__{label}.sine.png" in text) is traced
        assert (f"traces/Duffing-v0__{label}.sine.json" in text) is traced
    assert text.count('<figure class="sine_bars">') == len(RECORDS["Duffing-v0"]) - 1
    assert text.count('<figure class="sine">') == 1
    beam = (site / "BeamPerturbed-v0.html").read_text(encoding="utf-8")
    assert "figures/BeamPerturbed-v0__mpc-ukf.plants.png" in beam


def _console_errors(drv):
    return [e for e in drv.get_log("browser") if e["level"] == "SEVERE"]


def _column(drv, table, col):
    return drv.execute_script(
        "return Array.from(arguments[0].tBodies[0].rows, r => r.cells[arguments[1]]"
        ".textContent.trim());", table, col)


def _headers(drv, table):
    return drv.execute_script(
        "return Array.from(arguments[0].tHead.rows[0].cells, c => c.textContent.trim());",
        table)


def _number(cell):
    return float(cell.split()[0].lstrip("="))


def test_pages_load_sort_and_draw_in_chromium(site, chromium):
    from selenium.webdriver.common.by import By

    drv = chromium
    drv.get_log("browser")  # drop anything before the first page
    for page in PAGES:
        drv.get((site / page).as_uri())
        assert drv.title, page
        assert drv.find_elements(By.CSS_SELECTOR, "table.sortable"), page
        # every picture loaded (a broken one has naturalWidth 0)
        broken = drv.execute_script(
            "return Array.from(document.images).filter(i => !(i.complete && i.naturalWidth"
            " > 0)).map(i => i.getAttribute('src'));")
        assert broken == [], (page, broken)
        assert _console_errors(drv) == [], page

    # one row per entry: the first table of each task page lists its entries
    for env, labels in ROWS.items():
        drv.get((site / f"{env}.html").as_uri())
        table = drv.find_elements(By.CSS_SELECTOR, "table.sortable")[0]
        col = _headers(drv, table).index("agent")
        assert sorted(_column(drv, table, col)) == sorted(labels)

    # sorting: by the agent label (text), then by D_tot (numbers), both ways
    drv.get((site / "Duffing-v0.html").as_uri())
    table = drv.find_elements(By.CSS_SELECTOR, "table.sortable")[0]
    head = _headers(drv, table)
    ths = table.find_elements(By.CSS_SELECTOR, "thead th")
    col = head.index("agent")
    before = _column(drv, table, col)
    ths[col].click()
    after = _column(drv, table, col)
    assert after == sorted(before) and after != before  # the ranked order is not alphabetic
    assert ths[col].get_attribute("aria-sort") == "ascending"
    ths[col].click()
    assert _column(drv, table, col) == sorted(before, reverse=True)
    d = head.index("D_tot [dBc]")
    ths[d].click()
    vals = [_number(c) for c in _column(drv, table, d)]
    assert vals == sorted(vals) and len(vals) == len(ROWS["Duffing-v0"])
    ths[d].click()
    assert [_number(c) for c in _column(drv, table, d)] == sorted(vals, reverse=True)
    assert _console_errors(drv) == []

    # the traced record's sine test is a time plot (loaded), the others' the labelled bars
    drv.get((site / "Duffing-v0.html").as_uri())
    shown = drv.execute_script(
        "return Array.from(document.querySelectorAll('section.record'), s => [s.dataset.record,"
        " Array.from(s.querySelectorAll('figure'), f => [f.className, f.querySelector('img')"
        ".naturalWidth > 0, f.querySelector('figcaption').textContent])]);")
    assert len(shown) == len(RECORDS["Duffing-v0"])
    for record, figs in shown:
        kinds = {k: (ok, cap) for k, ok, cap in figs}
        if record == f"{TRACED}.json":
            assert kinds["sine"][0] and "time plot" in kinds["sine"][1]
            assert "sine_bars" not in kinds
        else:
            assert kinds["sine_bars"][0] and "no time trace" in kinds["sine_bars"][1]
            assert "sine" not in kinds

    # a screenshot of an entry's figures is not blank
    drv.get((site / "Duffing-v0.html").as_uri() + "#mpc-ukf-thesis")
    from matplotlib.image import imread

    img = imread(io.BytesIO(drv.get_screenshot_as_png()), format="png")[..., :3]
    ink = (img.mean(axis=2) < 0.8).mean()  # share of non-background pixels
    assert img.std() > 0.1 and 0.02 < ink < 0.9
    assert np.unique((img * 255).astype(np.uint8).reshape(-1, 3), axis=0).shape[0] > 50


def test_record_spectra_plot_shows_the_stored_levels():
    from fblin_gym.viz.distortion import plot_record_spectra
    from fblin_gym.viz.site import plot_record_sine

    rec = json.loads((RESULTS / "Duffing-v0__mpc-ukf.json").read_text())
    fig = plot_record_spectra(rec)
    before, after = fig.axes[:2]
    for ax, who in ((before, "open_loop"), (after, "agent")):
        lines = {ln.get_label(): ln for ln in ax.get_lines()}
        for kind, label in (("odd", "odd detection"), ("excited", "output (excited)")):
            stored = rec["spectra"][who][kind]
            np.testing.assert_allclose(lines[label].get_xdata(), stored["freq"])
            np.testing.assert_allclose(lines[label].get_ydata(), stored["level_db"],
                                       atol=1e-9)
    # the scoring band's edge is marked
    assert any(ln.get_label().startswith("scoring band edge (14 Hz)")
               for ln in before.get_lines())
    assert plot_record_sine(rec) is not None
    robust = json.loads((RESULTS / "BeamPerturbed-v0__mpc-ukf.json").read_text())
    assert plot_record_spectra(robust) is None and plot_record_sine(robust) is None


def test_sine_trace_is_the_records_sine_test(site):
    """The trace re-run for the site reproduces the record's sine test, its series give the
    record's tracking error, and the time plot draws exactly its series."""
    from fblin_gym.benchmark.traces import RTOL, check_trace, figures_match
    from fblin_gym.viz.site import plot_sine_trace

    rec = json.loads((RESULTS / f"{TRACED}.json").read_text())
    trace = check_trace(site / "traces" / f"{TRACED}.sine.json")
    assert figures_match(trace, rec) == []
    assert trace["figures"]["tracking_error_pct"] == pytest.approx(
        rec["sine"]["tracking_error_pct"], rel=RTOL)
    # one period at 2 Hz, 1 kHz: 500 samples, every 3rd kept
    assert (trace["period_samples"], trace["stride"]) == (500, 3)
    assert len(trace["agent"]["y"]) == 167 and trace["t0"] == pytest.approx(9.5)
    # independent truth: the record's error is std(y - y_ref) / std(y) over the last 5 s; the
    # last period of the (periodic, settled) response gives it within a few per cent
    y, y_ref = np.array(trace["agent"]["y"]), np.array(trace["agent"]["y_ref"])
    assert 100 * np.std(y - y_ref) / np.std(y) == pytest.approx(
        rec["sine"]["tracking_error_pct"], rel=0.1)
    y_ol = np.array(trace["open_loop"]["y"])
    assert 100 * np.std(y_ol - y_ref) / np.std(y_ol) == pytest.approx(
        rec["sine"]["open_loop"]["tracking_error_pct"], rel=0.1)
    assert max(np.abs(trace["agent"]["u"])) <= rec["sine"]["u_max_abs"]
    fig = plot_sine_trace(trace)
    ax_y, ax_u = fig.axes[:2]
    lines = {ln.get_label(): ln for ln in ax_y.get_lines()}
    np.testing.assert_array_equal(lines["y, agent"].get_ydata(), y)
    np.testing.assert_array_equal(lines["y_ref (linear target)"].get_ydata(), y_ref)
    t = lines["y, agent"].get_xdata()
    assert t[0] == pytest.approx(9.5 + 1e-3) and t[1] - t[0] == pytest.approx(3e-3)
    ulines = {ln.get_label(): ln for ln in ax_u.get_lines()}
    np.testing.assert_array_equal(ulines["u, agent"].get_ydata(), trace["agent"]["u"])


def test_committed_sine_traces_belong_to_their_records():
    """Every committed trace is valid and named after its record; one made for the record
    file as it is carries the record's sine-test figures (no re-run: fblin-gym leaderboard
    --sine-traces made them).  A trace whose record was replaced since is not current: the
    site ignores it until --sine-traces makes it again."""
    import warnings

    from fblin_gym.benchmark.traces import check_trace, figures_match, trace_is_current

    traces = sorted((ROOT / "leaderboards" / "traces").glob("*.sine.json"))
    if not traces:
        pytest.skip("no committed sine traces")
    stale = []
    for path in traces:
        trace = check_trace(path)
        record = RESULTS / trace["source"]["record"]
        assert path.name == record.stem + ".sine.json"
        if not trace_is_current(trace, record):
            stale.append(path.name)
            continue
        assert figures_match(trace, json.loads(record.read_text())) == [], path.name
    if stale:
        warnings.warn(f"{len(stale)} sine trace(s) older than their records (fblin-gym "
                      "leaderboard --sine-traces makes them again): " + ", ".join(stale),
                      stacklevel=1)
