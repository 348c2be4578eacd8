"""The README's "What the baseline reaches" table, rendered from committed files.

``python -m baselines.readme`` prints the blocks; ``--update`` rewrites them in ``README.md``
(between ``<!-- results:start -->`` and ``<!-- results:end -->``, and the same for
``versions``: the package versions that made the committed records) and in ``docs/rl.md``
(``rl-runs``: one row per committed trained policy, from its ``config.json``); ``--check``
exits with status 1 if a block differs from a fresh rendering (a test runs the check).

Every figure is read from a file a command of this repository wrote: the leaderboard
records (``fblin-gym leaderboard --rerun``), the study records (``python -m
baselines.studies --update``) and the identification report inside the committed model
files (``fblin-gym identify``).  The thesis' figures beside them are quoted from the thesis
(section, figure or table named in each row).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fblin_gym._atomic import atomic_output
from fblin_gym.benchmark.conditions import kept_base
from fblin_gym.benchmark.leaderboard import get_field, group_rows, load_records, shared_ranks
from fblin_gym.benchmark.metrics import get_metric
from fblin_gym.benchmark.results import read_json

from .cli import ArgumentParser

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
BLOCKS = ("results", "frontier", "versions")  # <!-- NAME:start --> … <!-- NAME:end -->
FILE_BLOCKS = {"README.md": BLOCKS, "docs/rl.md": ("rl-results", "rl-runs", "rl-curves"),
               "docs/benchmarks.md": ("nmpc",),
               "docs/protocol.md": ("frontier-results",)}
"""Which generated blocks each file holds (paths relative to the repository root)."""
_TRAINED = "baselines/trained"

_RESULTS = "leaderboards/results"
_STUDIES = "leaderboards/studies"
_MODELS = "fblin_gym/data/models"


def _p(name: str, band: str | None = None) -> str:
    """Record path of the registry metric ``name`` (in ``band`` of the summary if given)."""
    m = get_metric(name)
    return m.path if band is None else m.in_band(band)


def _k(name: str) -> str:
    """Key of the registry metric ``name`` inside its block (validation, quick check)."""
    return get_metric(name).key


def _f(x, spec: str) -> str:
    return "n/a" if x is None else format(x, spec)


def _link(path: str) -> str:
    return f"[`{Path(path).name}`]({path})"


def _pair(rec, a: str, b: str, spec: str = ".1f") -> str:
    return f"{_f(get_field(rec, a, None), spec)} / {_f(get_field(rec, b, None), spec)}"


def _sci(x) -> str:
    """``2.16·10⁻⁴`` style for small percentages."""
    if x is None:
        return "n/a"
    m, e = f"{x:.2e}".split("e")
    sup = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")
    return f"{m}·10{str(int(e)).translate(sup)}"


def _identification_rows(root: Path) -> list[str]:
    rows = []
    for name, plant in (("duffing_pnlss.json", "Duffing"), ("beam_pnlss.json", "Beam")):
        path = f"{_MODELS}/{name}"
        model = read_json(root / path)
        rep = model["meta"]["report"]
        err, th = rep["validation_error_pct"], rep["thesis_validation_error_pct"]
        # the thesis' own model on the same data (report["reference_model"] names it)
        ref = err.get("reference_model")
        extra = ("" if ref is None or rep.get("reference_model") != "table_b1" else
                 f" (the thesis' Table B.1 model on the same data: {ref:.1f} %)")
        rows.append(f"| {plant}: identification, validation error BLA → PNLSS (thesis "
                    f"{'3.2.1' if plant == 'Duffing' else '4.1'}) | {th['bla']} % → "
                    f"{th['pnlss']} % | {err['bla']:.1f} % → {err['pnlss']:.2f} %{extra} | "
                    f"{_link(path)} |")
    return rows


def _best_learned(records: dict, env_id: str):
    rows = [r for r in group_rows(records) if r.env_id == env_id and r.protocol == "thesis"]
    learned = [r for r in rows if any(rec.get("training") for rec in r.records)]
    return (rows, learned[0]) if learned else (rows, None)


def render_results(root: Path = ROOT) -> str:
    """The results table (without the markers)."""
    root = Path(root)
    recs = load_records(root / _RESULTS)

    def rec(name: str) -> dict:
        if name not in recs:
            raise FileNotFoundError(f"{_RESULTS}/{name} is missing: run `fblin-gym "
                                    "leaderboard --rerun`")
        return recs[name]

    def src(name: str) -> str:
        return _link(f"{_RESULTS}/{name}")

    sc = "summary.scoring"
    lines = ["| experiment | thesis | here | record |", "|---|---|---|---|",
             *_identification_rows(root)]

    o = rec("DuffingIdeal-v0__mpc-oracle.json")
    lines += [
        f"| Ideal Duffing, exact model and true state (`mpc-oracle`): odd / even distortion "
        f"suppression, (0, 14] Hz, line-dB mean (power mean) (thesis 3.1.1, Fig. 3.3) | "
        f"≈ 100 dB | {_pair(o, _p('suppression_odd_dbmean'), _p('suppression_even_dbmean'))}"
        f" dB ({_pair(o, _p('suppression_odd'), _p('suppression_even'))} dB) | "
        f"{src('DuffingIdeal-v0__mpc-oracle.json')} |",
        f"| the same, 0.5 N / 2 Hz sine: std(y − y_ref) / std(y) (thesis 3.1.1, Fig. 3.4) | "
        f"2.16·10⁻⁴ % | {_sci(get_field(o, _p('sine_tracking_error_pct'), None))} % | "
        f"{src('DuffingIdeal-v0__mpc-oracle.json')} |"]

    m = rec("Duffing-v0__mpc-ukf.json")
    lines.append(
        f"| Realistic Duffing, identified model + UKF (`mpc-ukf`): odd / even suppression, "
        f"line-dB mean (power mean); distortions above the noise floor, line-dB mean "
        f"(thesis 3.2.3, Fig. 3.13) | \"pushed to the noise floor\", residuals ≥ 50 dB below "
        f"the output | {_pair(m, _p('suppression_odd_dbmean'), _p('suppression_even_dbmean'))}"
        f" dB ({_pair(m, _p('suppression_odd'), _p('suppression_even'))} dB); "
        f"{_f(get_field(m, _p('dnr_tot_dbmean'), None), '.1f')} dB above the noise, "
        f"{_f(-get_field(m, _p('d_tot_dbmean')), '.1f')} dB below the output | "
        f"{src('Duffing-v0__mpc-ukf.json')} |")
    st = root / _STUDIES / "table_3_3__complete.json"
    if st.is_file():
        t = read_json(st, "fblin_gym.result")["metrics"]["table_3_3"]
        lines.append(
            f"| the same: MPC error (filtered − reference) / UKF error (filtered − true), "
            f"% of the output RMS (thesis Table 3.3) | 0.0581 % / 2.98 % | "
            f"{t['mpc_error_pct']:.4f} % / {t['ukf_error_pct']:.2f} % | "
            f"{_link(f'{_STUDIES}/table_3_3__complete.json')} |")

    b = rec("Beam-v0__mpc-ukf.json")
    res = "summary.resonance"
    band = get_field(b, f"{res}.band", None)
    band_txt = "" if band is None else f" ({band[0]:g}, {band[1]:g}] Hz"
    lines.append(
        f"| Beam, identified model + UKF (`mpc-ukf`): odd suppression around the first "
        f"resonance{band_txt}, line-dB mean; distortions above the noise floor, "
        f"({get_field(b, f'{sc}.band')[0]:g}, {get_field(b, f'{sc}.band')[1]:g}] Hz "
        f"(thesis 4.3, Fig. 4.11) | > 30 dB; within 10 dB of the noise floor | "
        f"{_f(get_field(b, _p('suppression_odd_dbmean', 'resonance'), None), '.1f')} dB; "
        f"{_f(get_field(b, _p('dnr_tot_dbmean'), None), '.1f')} dB | "
        f"{src('Beam-v0__mpc-ukf.json')} |")

    for env in ("DuffingPerturbed-v0", "BeamPerturbed-v0"):
        fixed, robust = f"{env}__mpc-ukf.json", f"{env}__mpc-ukf-robust.json"
        if fixed in recs and robust in recs:
            n = len(recs[fixed].get("plants", ()))
            lines.append(
                f"| `{env}`, worst of {n} perturbed plants: odd suppression, line-dB mean "
                f"(power mean), `mpc-ukf` → `mpc-ukf-robust` (not in the thesis) | — | "
                f"{_f(get_field(recs[fixed], _p('suppression_odd_dbmean'), None), '.1f')} → "
                f"{_f(get_field(recs[robust], _p('suppression_odd_dbmean'), None), '.1f')}"
                f" dB ({_f(get_field(recs[fixed], _p('suppression_odd'), None), '.1f')} → "
                f"{_f(get_field(recs[robust], _p('suppression_odd'), None), '.1f')} dB) | "
                f"{src(fixed)}, {src(robust)} |")

    for env in ("fblin_gym/Duffing-v0", "fblin_gym/DuffingIdeal-v0", "fblin_gym/Beam-v0",
                "fblin_gym/DuffingPerturbed-v0", "fblin_gym/BeamPerturbed-v0"):
        rows, best = _best_learned(recs, env)
        if best is None:
            continue
        ranked = [r for r in rows if not r.flagged]
        cells = shared_ranks(rows)  # "=k": shares rank k within the score's uncertainty
        place = (f"rank {cells[rows.index(best)]} of {len(ranked)}" if best in ranked
                 else f"not ranked ({', '.join(best.flags)})")
        top = ranked[0] if ranked else None
        d = best.stats[_p("d_tot")][0]
        n = best.stats[_p("d_tot")][2]
        short = env.split("/")[-1]
        what = ("D_tot, worst case over the perturbed plants"
                if best.records[0].get("kind") == "robustness" else "D_tot")
        lines.append(
            f"| `{short}`, best learned agent (`{best.label}`, mean of {n} training "
            f"seed(s)): {what}, and the leaderboard's top entry (not in the thesis) | — | "
            f"{_f(d, '.1f')} dBc (score {_f(best.score[0], '.1f')}), {place}; top: "
            f"`{top.label}` {_f(top.stats[_p('d_tot')][0], '.1f')} dBc (score "
            f"{_f(top.score[0], '.1f')}) | "
            f"[{short}.md](leaderboards/{short}.md) |")
    return "\n".join(lines) + "\n"


def render_versions(root: Path = ROOT) -> str:
    """The versions of Python and the packages the committed records were made with."""
    recs = list(load_records(Path(root) / _RESULTS).values())
    if not recs:
        raise FileNotFoundError(f"no records in {_RESULTS}: run `fblin-gym leaderboard "
                                "--rerun`")
    combos = {}
    for r in recs:
        prov = r["provenance"]
        key = (prov["python"], tuple(sorted(prov["versions"].items())),
               prov["machine"]["platform"], prov["machine"]["cpu_count"])
        combos[key] = combos.get(key, 0) + 1
    lines = []
    for (py, versions, plat, ncpu), n in sorted(combos.items(), key=lambda kv: -kv[1]):
        pkgs = ", ".join(f"{k} {v}" for k, v in versions)
        lines.append(f"- {n} of the {len(recs)} committed leaderboard records: Python {py}, "
                     f"{pkgs}; {plat}, {ncpu} CPU(s).")
    return "\n".join(lines) + "\n"


def render_rl_runs(root: Path = ROOT) -> str:
    """One row per committed trained policy (``baselines/trained/*/config.json``).

    The budget and wall time of the training, the validation that selected the saved
    policy (``keep_best``) against step 0 (the base law of a zero-initialised residual
    run), and the quick-protocol score of the saved policy (``final_eval_quick``).  A run
    still being trained (``status`` not ``"done"``) is left out, as the leaderboard leaves
    out its entries, so rendering during a training never writes a half-filled row.
    """
    rows = ["| run | env | base law | observer | steps | train wall [min] | steps/s | "
            "selected at step | validation D_tot, step 0 → selected [dBc] | "
            "quick D_tot [dBc] | quick lin. tracking error [%] | quick lin.-dyn. "
            "deviation [dB] |",
            "|---|---|---|---|---:|---:|---:|---:|---|---:|---:|---:|"]
    for cfg_path in sorted((Path(root) / _TRAINED).glob("*/config.json")):
        cfg = read_json(cfg_path)
        if cfg.get("status") != "done":
            continue
        args = cfg.get("args") or {}
        evals = cfg.get("evaluations") or []
        first = next((e for e in evals if e.get("step") == 0), None)
        sel = cfg.get("selected") or {}
        q = cfg.get("final_eval_quick") or {}
        base = (cfg.get("base") or {}).get("agent") or "— (u = v + scale·a)"
        base_cfg = (cfg.get("base") or {}).get("config") or {}
        if base_cfg:
            base += " (" + ", ".join(f"{k}={v}" for k, v in sorted(base_cfg.items())) + ")"
        obs = (cfg.get("observer") or {}).get("kind") or "—"
        steps = max((e.get("step", 0) for e in evals), default=args.get("total_timesteps"))
        d = _k("d_tot")
        val = (f"{_f(first[d], '.2f')} → " if first else "") + _f(sel.get(d), ".2f")
        rows.append(
            f"| `{cfg_path.parent.name}` | {cfg['env_id'].split('/')[-1]} | {base} | {obs} | "
            f"{steps:,} | {_f((cfg.get('train_seconds') or float('nan')) / 60, '.1f')} | "
            f"{_f(cfg.get('steps_per_second'), ',.0f')} | {sel.get('step', '—')} | {val} | "
            f"{_f(q.get(d), '.2f')} | {_f(q.get(_k('linear_tracking_error_pct')), '.2f')} | "
            f"{_f(q.get(_k('linear_dynamics_deviation_db')), '.2f')} |")
    return "\n".join(rows) + "\n"


def render_rl_curves(root: Path = ROOT) -> str:
    """Per training configuration (its runs but the seed): whether its curves still rose.

    For each seed, from ``evaluations`` in its ``config.json`` (the rankable ones, those
    the selection may keep): whether its best validation D_tot is its last one, and the
    gain of the budget's last quarter (the best D_tot over every validation against the
    best over the validations up to three quarters of the budget, in dB; positive: the
    last quarter improved on what came before).  A configuration whose seeds are mostly
    still improving is one whose budget was too short.
    """
    import re

    groups: dict[str, list[dict]] = {}
    for cfg_path in sorted((Path(root) / _TRAINED).glob("*/config.json")):
        cfg = read_json(cfg_path)
        if cfg.get("status") != "done" or not cfg.get("evaluations"):
            continue
        groups.setdefault(re.sub(r"_s\d+$", "", cfg_path.parent.name), []).append(cfg)
    d = _k("d_tot")
    rows = ["| configuration | env | algorithm | steps | seeds | best validation is the last "
            "| gain of the last quarter per seed [dB] |",
            "|---|---|---|---:|---:|---:|---|"]
    for name, cfgs in groups.items():
        last_best, gains, steps = 0, [], []
        for cfg in cfgs:
            # the validations the selection may keep (keep_best skips unrankable ones)
            last = max(e["step"] for e in cfg["evaluations"])
            ev = [e for e in cfg["evaluations"]
                  if e.get(d) is not None and e.get("rankable", True)]
            steps.append(last)
            best = min(ev, key=lambda e: e[d])
            last_best += best["step"] == last
            early = [e[d] for e in ev if e["step"] <= 0.75 * last]
            gains.append(min(early) - best[d] if early else None)
        budget = f"{max(steps):,}" if len(set(steps)) == 1 else \
            " / ".join(f"{s:,}" for s in steps)
        rows.append(f"| `{name}` | {cfgs[0]['env_id'].split('/')[-1]} | "
                    f"{cfgs[0].get('algo', 'n/a')} | {budget} | {len(cfgs)} | "
                    f"{last_best} of {len(cfgs)} | "
                    + " / ".join(_f(g, ".2f") for g in gains) + " |")
    return "\n".join(rows) + "\n"


def _base_agent(root: Path, rec: dict) -> dict | None:
    """The base law of a learned record's policy, from its run's ``config.json``.

    ``{"agent", "model", "config"}``, or None for a residual on ``v``.
    """
    run_cfg = (rec.get("training") or {}).get("run_config")
    path = Path(root) / run_cfg if run_cfg else None
    if path is None or not path.is_file():
        return None
    base = read_json(path).get("base") or {}
    return base if base.get("agent") else None


def is_base_record(rec: dict, base: dict) -> bool:
    """Whether a (non-learned) record scores ``base``.

    The same agent, configuration and, where the base names one, model file.
    """
    agent = rec.get("agent") or {}
    if agent.get("name") != base["agent"] or (agent.get("config") or {}) != (
            base.get("config") or {}):
        return False
    model = base.get("model")
    return not model or Path(str(agent.get("model") or "")).name == Path(model).name


def render_rl_results(root: Path = ROOT) -> str:
    """Each learned leaderboard row (thesis protocol) against its own base law.

    On a perturbed id the figures are the worst case over the drawn plants (the page's
    ranking key).  "gain" is the base law's ``D_tot`` minus the learned one's (positive:
    the learned policy distorts less), for the seeds' mean and for the best seed.  "rank"
    is the row's rank cell on its page (``—``: not ranked, the reason beside it), the
    base law's beside it; "kept base law" counts the seeds whose evaluation equals the
    base law's record (:func:`fblin_gym.benchmark.conditions.kept_base`).
    """
    recs = load_records(Path(root) / _RESULTS)
    rows = [r for r in group_rows(recs) if r.protocol == "thesis"]
    ranks = {}
    for env in {r.env_id for r in rows}:
        erows = [r for r in rows if r.env_id == env]
        ranks.update({id(r): c for r, c in zip(erows, shared_ranks(erows), strict=True)})
    out = ["| env | learned agent | seeds × steps | D_tot [dBc], mean ± std (best seed) | "
           "base law | base law D_tot [dBc] | gain over the base law, mean (best seed) "
           "[dB] | seeds that kept the base law | rank (base law's rank) | ranked |",
           "|---|---|---|---|---|---:|---|---:|---|---|"]
    key = _p("d_tot")
    for r in rows:
        members = [recs[f] for f in r.files]
        if not any(m.get("training") for m in members):
            continue
        mean, std, n = r.stats[key]
        vals = [get_field(m, key, None) for m in members]
        best = min(v for v in vals if v is not None)
        steps = (members[0].get("training") or {}).get("total_timesteps")
        # a residual on v (u = v + s·a) has the open loop as its base law
        base = _base_agent(root, members[0]) or {"agent": "open-loop", "config": {}}
        base_row = next((b for b in rows if b.env_id == r.env_id and not any(
            recs[f].get("training") for f in b.files) and all(
            is_base_record(recs[f], base) for f in b.files)), None)
        if base_row is not None:
            bd = base_row.stats[key][0]
            gain = f"{_f(bd - mean, '+.1f')} ({_f(bd - best, '+.1f')})"
            bd_txt = _f(bd, ".2f")
        else:
            gain, bd_txt = "—", "—"
        std_txt = "" if std is None else f" ± {std:.2f}"
        ranked = "no (" + ", ".join(r.flags) + ")" if r.flagged else "yes"
        kept = kept_base(recs, members)
        kept_txt = "—" if kept is None else f"{kept[0]} of {kept[1]}"
        base_rank = ranks[id(base_row)] if base_row is not None else "—"
        out.append(f"| {r.env_id.split('/')[-1]} | `{r.label}` | {n} × "
                   f"{_f(steps, ',d') if isinstance(steps, int) else '—'} | "
                   f"{_f(mean, '.2f')}{std_txt} ({_f(best, '.2f')}) | "
                   f"`{base_row.label if base_row is not None else base['agent']}` | "
                   f"{bd_txt} | {gain} | {kept_txt} | {ranks[id(r)]} ({base_rank}) | "
                   f"{ranked} |")
    return "\n".join(out) + "\n"


_PEERS = (("mpc-oracle", "nmpc-oracle"), ("mpc-ukf", "nmpc"))
"""(linearising MPC, its nonlinear-MPC peer): the same model and observer, another law."""


def _rank_cells(rows) -> dict:
    """Entry label → rank cell on its task's page, per task."""
    out = {}
    for env in dict.fromkeys(r.env_id for r in rows):
        on = [r for r in rows if r.env_id == env]
        out.update({(env, r.label): c for r, c in zip(on, shared_ranks(on), strict=True)})
    return out


def _thesis_rows(root: Path) -> list:
    """Leaderboard rows of the committed records, thesis protocol (ranking order)."""
    return [r for r in group_rows(load_records(Path(root) / _RESULTS)) if r.protocol == "thesis"]


def render_nmpc(root: Path = ROOT) -> str:
    """Nonlinear MPC against linearising MPC on every task where both have an entry."""
    rows = _thesis_rows(root)
    cells = _rank_cells(rows)
    by = {(r.env_id, r.label): r for r in rows}
    out = ["| task | linearising → nonlinear MPC | D_tot [dBc] | dist./noise [dB] | "
           "score | rank on the page |", "|---|---|---:|---:|---:|---:|"]

    def cell(r, path, spec=".1f"):
        v = r.score[0] if path == "score" else r.stats[_p(path)][0]
        return _f(v, spec) + (" ⚠" if r.flagged else "")

    for env in dict.fromkeys(r.env_id for r in rows):
        for lin, non in _PEERS:
            a, b = by.get((env, lin)), by.get((env, non))
            if a is None or b is None:
                continue
            worst = " (worst plant)" if a.records[0].get("kind") == "robustness" else ""
            out.append(
                f"| `{env.split('/')[-1]}`{worst} | `{lin}` → `{non}` | "
                f"{cell(a, 'd_tot')} → {cell(b, 'd_tot')} | "
                f"{cell(a, 'dnr_tot')} → {cell(b, 'dnr_tot')} | "
                f"{cell(a, 'score')} → {cell(b, 'score')} | "
                f"{cells[(env, lin)]} → {cells[(env, non)]} |")
    return "\n".join(out) + "\n"


def _frontier_ids() -> list[str]:
    from fblin_gym import env_spec, registered_ids
    return [i for i in registered_ids() if env_spec(i).track == "frontier"]


def render_frontier(root: Path = ROOT) -> str:
    """Per frontier task: open loop, the best ranked entry, and its headroom."""
    rows = _thesis_rows(root)
    out = ["| task | open loop D_tot [dBc] | best ranked entry | D_tot [dBc] | "
           "suppression [dB] | dist./noise (headroom) [dB] | score |",
           "|---|---:|---|---:|---:|---:|---:|"]
    for env in _frontier_ids():
        on = [r for r in rows if r.env_id == env]
        ranked = [r for r in on if not r.flagged and r.label != "open-loop"]
        ol = next((r for r in on if r.label == "open-loop"), None)
        if not ranked or ol is None:
            continue
        b = ranked[0]
        out.append(
            f"| [`{env.split('/')[-1]}`](leaderboards/{env.split('/')[-1]}.md) | "
            f"{_f(ol.stats[_p('d_tot')][0], '.1f')} | `{b.label}` | "
            f"{_f(b.stats[_p('d_tot')][0], '.1f')} | "
            f"{_f(b.stats[_p('suppression_tot')][0], '.1f')} | "
            f"{_f(b.stats[_p('dnr_tot')][0], '.1f')} | {_f(b.score[0], '.1f')} |")
    return "\n".join(out) + "\n"


_PHYSICS_LAWS = ("fl-physics", "fl-physics-ukf", "fl-io")  # the FL laws on the plant's physics


def render_frontier_results(root: Path = ROOT) -> str:
    """Per frontier task, each agent family's best entry: D_tot, dist./noise, suppression.

    A family's best entry is its first row in the page's order (ranked rows first); ⚠ marks
    a row that breaks a ranking rule, and a label other than the family's name is given.
    """
    rows = _thesis_rows(root)
    families = (("`mpc-ukf`", lambda r: r.label == "mpc-ukf"),
                ("`mpc-ukf-robust`", lambda r: r.agent == "mpc-ukf-robust"),
                ("`nmpc`", lambda r: r.label == "nmpc"),
                ("best FL law", lambda r: r.agent in _PHYSICS_LAWS),
                ("best learned entry", lambda r: r.records[0].get("training") is not None))
    out = ["| task | open loop D_tot [dBc] | " + " | ".join(n for n, _ in families) + " |",
           "|---|---:|" + "---|" * len(families)]

    def cell(r, family: str) -> str:
        if r is None:
            return "—"
        v = " / ".join(_f(r.stats[_p(k)][0], ".1f") for k in ("d_tot", "dnr_tot",
                                                                 "suppression_tot"))
        name = "" if f"`{r.label}`" == family else f" (`{r.label}`)"
        return v + (" ⚠" if r.flagged else "") + name

    for env in _frontier_ids():
        on = [r for r in rows if r.env_id == env]
        ol = next((r for r in on if r.label == "open-loop"), None)
        if ol is None:
            continue
        cells = [cell(next((r for r in on if pick(r)), None), name) for name, pick in families]
        out.append(f"| [`{env.split('/')[-1]}`](../leaderboards/{env.split('/')[-1]}.md) | "
                   f"{_f(ol.stats[_p('d_tot')][0], '.1f')} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


RENDER = {"results": render_results, "versions": render_versions,
          "rl-runs": render_rl_runs, "rl-results": render_rl_results, "rl-curves": render_rl_curves,
          "nmpc": render_nmpc, "frontier": render_frontier,
          "frontier-results": render_frontier_results}


def render(root: Path = ROOT, names=BLOCKS) -> dict:
    """Blocks ``names``: name → Markdown (without the markers)."""
    return {name: RENDER[name](root) for name in names}


def block_span(text: str, name: str) -> tuple[int, int]:
    """Start and end offsets of block ``name``'s content in the README text."""
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    i, j = text.find(start), text.find(end)
    if i < 0 or j < i:
        raise ValueError(f"no {start} … {end} block in the file")
    return i + len(start), j


def updated(text: str, blocks: dict) -> str:
    """The README text with every block replaced."""
    for name, content in blocks.items():
        i, j = block_span(text, name)
        text = f"{text[:i]}\n{content}{text[j:]}"
    return text


def main(argv=None) -> int:
    """Command line: print, ``--update`` or ``--check`` the generated blocks."""
    p = ArgumentParser(prog="python -m baselines.readme", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--update", action="store_true", help="rewrite the generated blocks")
    g.add_argument("--check", action="store_true", help="exit 1 if a generated block is stale")
    args = p.parse_args(argv)
    status = 0
    for rel, names in FILE_BLOCKS.items():
        path = ROOT / rel
        blocks = render(ROOT, names)
        if not (args.update or args.check):
            for name, content in blocks.items():
                sys.stdout.write(f"<!-- {name} ({rel}) -->\n{content}")
            continue
        text = path.read_text(encoding="utf-8")
        new = updated(text, blocks)
        if args.check:
            if new != text:
                print(f"{path}: a generated block is stale: run `python -m baselines.readme "
                      "--update`", file=sys.stderr)
                status = 1
            continue
        if new != text:
            with atomic_output(path, "w") as f:
                f.write(new)
            print(f"wrote {path}")
    return status


if __name__ == "__main__":
    sys.exit(main())
