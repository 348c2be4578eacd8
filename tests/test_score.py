"""The noise-normalised linearisation score (fblin_gym.benchmark.score)."""

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest

from fblin_gym.analysis import distortion_analysis, summarise
from fblin_gym.benchmark import score as sc
from fblin_gym.benchmark.metrics import get_metric
from fblin_gym.signals import multisine, odd_lines

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "leaderboards" / "results"
C = 10.0 / math.log(10.0)


def _load(name):
    return json.loads((RESULTS / name).read_text())


# -- synthetic multisine data with known noise: the independent truth ----------------------

N, FS, F_MAX, R, P, N_TR = 256, 256.0, 60.0, 4, 5, 1
BAND = (0.0, F_MAX)
LINES = odd_lines(N, FS, np.random.default_rng(0), f_max=F_MAX)
U1 = multisine(LINES, 1.0, np.random.default_rng(1), n_realisations=R)
U = np.repeat(U1[:, None, :], P, axis=1)  # (R, P, N), periodic input


def _summary(y, scale):
    s = summarise(distortion_analysis(U * scale, y * scale, LINES, n_transient=N_TR), BAND)
    return s.to_dict()


def _figures(a3, noise_std, rng, scale):
    y = U + a3 * U ** 3 + noise_std * rng.standard_normal(U.shape)
    return _summary(y, scale)


def _score(agent, open_loop, convention="power mean"):
    return sc.band_score(agent, open_loop, R, P - N_TR, convention)


@pytest.mark.parametrize("scale", [1.0, 1e-5])
@pytest.mark.parametrize("a_agent", [0.0, 0.004])
def test_uncertainty_matches_monte_carlo(scale, a_agent):
    noise, a_open, n_mc = 0.01, 0.05, 500
    rng = np.random.default_rng(12)
    runs = {"power mean": [], "line-dB mean": []}
    pred = {"power mean": [], "line-dB mean": []}
    for _ in range(n_mc):
        ag = _figures(a_agent, noise, rng, scale)
        ol = _figures(a_open, noise, rng, scale)
        for conv in runs:
            s, u = _score(ag, ol, conv)
            runs[conv].append(s)
            pred[conv].append(u)
    for conv, tol in (("power mean", 0.15), ("line-dB mean", 0.2)):
        mc_std = float(np.std(runs[conv], ddof=1))
        u = float(np.mean(pred[conv]))
        assert u > 0
        assert abs(u / mc_std - 1.0) < tol, (conv, u, mc_std)
    # the power-mean score is unbiased to a small share of its uncertainty: truth from the
    # noiseless figures and the known noise variance of the period average
    ag0, ol0 = _figures(a_agent, 0.0, rng, scale), _figures(a_open, 0.0, rng, scale)
    var = (noise * scale) ** 2 / (N * (P - N_TR))
    L = lambda p: 10 * math.log10(p)  # noqa: E731
    pd_a, pd_o = ag0["p_det"] + var, ol0["p_det"] + var
    truth = 100 * (L(pd_o) - L(ol0["p_exc"]) - L(pd_a) + L(ag0["p_exc"])) / (L(pd_o) - L(var))
    u = float(np.mean(pred["power mean"]))
    assert abs(np.mean(runs["power mean"]) - truth) < 0.2 * u + 4 * u / math.sqrt(n_mc)


def test_figure_variance_is_the_noise_variance_of_the_line_powers():
    # pure noise (ρ = 1): Var|N|² = σ⁴ -> relative variance 1/(M R)
    assert sc.figure_variance(0.0, 10, 4) == pytest.approx(C ** 2 / 40, rel=1e-12)
    # ρ = 10: (σ⁴ + 2|G|²σ²)/p² = (1 + 18)/100
    assert sc.figure_variance(10.0, 1, 1) == pytest.approx(C ** 2 * 19 / 100, rel=1e-12)
    with pytest.raises(ValueError, match="n_lines"):
        sc.figure_variance(0.0, 0, 4)


def test_open_loop_scores_zero():
    for name in ("Duffing-v0__open-loop.json", "Beam-v0__open-loop.json",
                 "DuffingIdeal-v0__open-loop.json"):
        s = sc.record_scores(_load(name))
        assert abs(s["score"]) < 0.5 and abs(s["score_dbmean"]) < 0.5


def test_duffing_top_entry_is_on_the_floor():
    rec = _load("Duffing-v0__mpc-ukf-robust.json")
    s = sc.record_scores(rec)
    assert 90.0 <= s["score"] <= 110.0
    assert 90.0 <= s["score_dbmean"] <= 110.0
    # by hand from the record: 100 · suppression / open-loop dist./noise
    f = rec["summary"]["scoring"]
    assert s["score"] == pytest.approx(100 * f["suppression_tot"] / f["open_loop"]["dnr_tot"],
                                       rel=1e-12)
    assert 0.0 < s["score_std"] < 1.0


def test_monotone_in_d_agent():
    ol = {"d_tot": -15.0, "dnr_tot": 50.0, "n_odd": 70, "n_even": 280}
    vals = [sc.band_score({"d_tot": d, "dnr_tot": d + 65.0, "n_odd": 70, "n_even": 280}, ol,
                          10, 4)[0] for d in np.linspace(-70.0, -10.0, 25)]
    assert np.all(np.diff(vals) < 0)
    assert sc.band_score({"d_tot": -65.0, "dnr_tot": 0.0}, ol, 10, 4)[0] == pytest.approx(100)
    assert sc.band_score({"d_tot": -15.0, "dnr_tot": 50.0}, ol, 10, 4)[0] == pytest.approx(0)


def test_undefined_without_open_loop_above_its_floor():
    assert sc.band_score({"d_tot": -20.0, "dnr_tot": 1.0}, {"d_tot": -20.0, "dnr_tot": 0.0},
                         10, 4) == (None, None)
    assert sc.band_score({"d_tot": -20.0}, None, 10, 4) == (None, None)
    with pytest.raises(ValueError, match="convention"):
        sc.band_score({}, {}, 10, 4, "median")


def test_forged_stored_score_is_ignored_and_refused():
    rec = _load("Duffing-v0__mpc-ukf-robust.json")
    honest = sc.record_scores(rec)
    forged = copy.deepcopy(rec)
    forged["summary"]["scoring"]["score"] = 250.0
    assert sc.record_scores(forged) == honest          # recomputed, the field is not read
    assert get_metric("score").value(forged) == pytest.approx(honest["score"])
    with pytest.raises(ValueError, match=r"summary\.scoring\.score"):
        sc.check_stored(forged, "forged.json")
    from fblin_gym.benchmark.leaderboard import validate_record

    with pytest.raises(ValueError, match=r"forged\.json: stored"):
        validate_record(forged, "forged.json")  # the leaderboard refuses it
    ok = copy.deepcopy(rec)
    ok["summary"]["scoring"].update({k: honest[k] for k in ("score", "score_std")})
    sc.check_stored(ok)


def test_robustness_scores_per_plant_and_worst_case():
    rec = _load("DuffingPerturbed-v0__mpc-ukf-robust.json")
    ref = _load("DuffingPerturbed-v0__open-loop.json")
    s = sc.record_scores(rec, reference=ref)
    assert len(s["plants"]) == len(rec["plants"])
    by_hand = [100 * p["scoring"]["suppression_tot"] / q["scoring"]["dnr_tot"]
               for p, q in zip(rec["plants"], ref["plants"], strict=True)]
    assert [p["score"] for p in s["plants"]] == pytest.approx(by_hand, rel=1e-12)
    assert s["score"] == pytest.approx(min(by_hand))
    assert s["worst_plant"] == rec["plants"][int(np.argmin(by_hand))]["name"]
    assert sc.record_scores(ref, reference=ref)["score"] == pytest.approx(0.0, abs=1e-12)
    # a record without its own per-plant open-loop blocks is scored against the reference,
    # which must hold the same plants with the same open-loop D_tot
    bare = copy.deepcopy(rec)
    for p in bare["plants"]:
        p.pop("open_loop", None)
    assert [p["score"] for p in sc.record_scores(bare, reference=ref)["plants"]] == \
        pytest.approx(by_hand, rel=1e-9)
    bad = copy.deepcopy(ref)
    bad["plants"][0]["scoring"]["d_tot"] += 1.0
    with pytest.raises(ValueError, match="open-loop D_tot"):
        sc.record_scores(bare, reference=bad)


# -- pages: shared ranks, worst seed, suite ----------------------------------------------

def _row(score, u, flagged=False):
    from fblin_gym.benchmark.leaderboard import Row

    stats = {get_metric("score").path: (score, None, 1), "score_uncertainty": (u, None, 1)}
    return Row(env_id="e", protocol="thesis", label=f"r{score}", agent="a", configuration="",
               files=(), stats=stats, flags=("effort",) if flagged else (), records=())


def test_ranks_are_shared_within_the_combined_uncertainty():
    from fblin_gym.benchmark.leaderboard import shared_ranks

    # 100 vs 99.5: |Δ| = 0.5 > √(0.3² + 0.3²) = 0.42, distinct; 99.5 vs 99.3 shared
    rows = [_row(100.0, 0.3), _row(99.5, 0.3), _row(99.3, 0.3), _row(98.0, 0.3),
            _row(97.9, None), _row(50.0, 0.1, flagged=True)]
    assert shared_ranks(rows) == ["1", "=2", "=2", "4", "5", "—"]
    # the leader of a rank decides: 99.6 is within 0.5 of 100, 99.2 is not (chain broken)
    rows = [_row(100.0, 0.35), _row(99.6, 0.35), _row(99.2, 0.35)]
    assert shared_ranks(rows) == ["=1", "=1", "3"]


def test_committed_duffing_page_shows_score_worst_seed_and_shared_ranks():
    page = (ROOT / "leaderboards" / "Duffing-v0.md").read_text()
    head = next(ln for ln in page.splitlines() if ln.startswith("| rank"))
    assert "| score | worst seed |" in head
    assert "| 1 | [mpc-ukf-robust]" in page and "101.8 ± 0.2" in page
    assert "| =2 | [mpc-ukf-model-ref]" in page and "| =2 | [mpc-ukf]" in page
    assert "= shared rank" in page
    # a seed group: its lowest-scoring seed is named
    assert "(seed " in page


def test_worst_seed_names_a_seed_that_alone_breaks_a_rule():
    from fblin_gym.benchmark.leaderboard import load_records, render

    recs = load_records(RESULTS)
    page = render({k: v for k, v in recs.items() if k.startswith("DuffingPerturbed-v0__")})[
        "DuffingPerturbed-v0.md"]
    row = next(ln for ln in page.splitlines() if ln.startswith("| 4 | [sac-res-fl-physics-ukf]"))
    assert "⚠ seed 1: lin.-dyn." in row  # the mean passes, seed 1 alone does not


def test_suite_aggregates_are_the_median_and_iqm_with_intervals():
    from fblin_gym.benchmark.suite import aggregate

    runs = {"a": [70.0, 75.0, 80.0], "b": [20.0, 30.0, 25.0], "c": [50.0, 52.0, 60.0],
            "d": [90.0, 95.0, 91.0]}
    agg = aggregate(runs)
    means = [np.mean(v) for v in runs.values()]
    assert agg["median"].point == pytest.approx(np.median(means))
    allv = np.sort(np.concatenate(list(runs.values())))
    assert agg["iqm"].point == pytest.approx(np.mean(allv[3:9]))  # middle half of 12 runs
    for a in agg.values():
        assert a.low <= a.point <= a.high and a.low < a.high
    one = aggregate({"a": [70.0], "b": [20.0]})
    assert one["median"] == (45.0, 45.0, 45.0)
    with pytest.raises(ValueError, match="finite"):
        aggregate({"a": [math.nan]})


def test_suite_page_shows_missing_tasks_as_missing():
    page = (ROOT / "leaderboards" / "suite.md").read_text()
    lines = page.splitlines()
    header = [c.strip() for c in next(ln for ln in lines if ln.startswith("| agent |"))
              .strip("|").split("|")]
    row = next(ln for ln in lines if ln.startswith("| mpc-oracle |"))
    cells = dict(zip(header, (c.strip() for c in row.strip("|").split("|")), strict=True))
    tasks = [h for h in header if "(" in h]
    assert cells["Duffing-v0 (thesis)"] == "—"
    assert cells["DuffingIdeal-v0 (thesis)"].startswith("[88.9]") and cells["tasks"] == "1"
    assert sum(cells[t] == "—" for t in tasks) == len(tasks) - 1
    assert not any(cells[t].startswith("[0.0]") for t in tasks)
    assert (ROOT / "leaderboards" / "suite_profile.png").is_file()
    assert "[suite.md](suite.md)" in (ROOT / "leaderboards" / "README.md").read_text()


def test_task_track_is_validated():
    from fblin_gym.envs.registration import env_spec

    assert env_spec("fblin_gym/Duffing-v0").track == "thesis"
    assert env_spec("fblin_gym/DuffingPerturbed-v0").track == "robustness"
    with pytest.raises(ValueError, match="track must be one of"):
        env_spec("fblin_gym/Duffing-v0").replace(track="arcade")


def test_the_printed_summary_shows_the_score():
    """`fblin-gym evaluate` prints the band's score with its uncertainty in both conventions."""
    from fblin_gym.benchmark.results import format_record

    rec = copy.deepcopy(json.loads((RESULTS / "Duffing-v0__mpc-ukf-robust.json").read_text()))
    scores = sc.record_scores(rec)
    rec["summary"]["scoring"].update(scores)
    text = format_record(rec)
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("score "))
    assert f"{scores['score']:.1f} ± {scores['score_std']:.1f} (power mean)" in line
    assert 90 <= scores["score"] <= 110
