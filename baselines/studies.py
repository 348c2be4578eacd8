"""Thesis studies beyond the leaderboard: Table 3.3 and the direct-feedthrough study.

Run ``python -m baselines.studies [--quick]``: records and the page go to
``runs/studies/``.  ``--update`` writes the committed ones instead: every figure in
``leaderboards/studies.md`` comes from a record in ``leaderboards/studies/`` written by
``python -m baselines.studies --update`` (thesis figures are quoted beside them).

* Table 3.3 (thesis 3.2.3, 3.3.1, 3.3.2): MPC+UKF on ``fblin_gym/Duffing-v0`` with the
  committed identified model — complete (quadratic + cubic), cubic-only (first column
  of E zeroed) and extrapolated (multisine RMS 0.22 N instead of 0.12 N) — for the
  thesis' baseline and the robust one (``mpc-ukf-robust``).
* Direct feedthrough (thesis 3.1.2): the oracle MPC on ``fblin_gym/DuffingFeedthrough-v0``
  (D = 2e-4 m/N) with D ignored or included in the model, at the registered 1 kHz and
  at 2 kHz (as the thesis had to), for both output conventions of the MPC predictions
  ("thesis": y(i) = C x(i) + D u(i) with (A.6); "sampled": the environment's sampled
  output C x(i) + D u(i−1)).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from fblin_gym import env_spec
from fblin_gym.analysis import summarise, suppression
from fblin_gym.benchmark.protocol import evaluate
from fblin_gym.benchmark.results import read_json, write_json_atomic

from .cli import ArgumentParser
from .mpc_ukf import make_mpc_ukf, make_oracle
from .mpc_ukf_robust import make_mpc_ukf_robust

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "leaderboards" / "studies"
COMMITTED_PAGE = ROOT / "leaderboards" / "studies.md"
OUT = Path("runs") / "studies"

TABLE_3_3_THESIS = {  # measured output RMS [m], MPC error %, UKF error %
    "complete": (3.82e-4, 0.0581, 2.98),
    "cubic-only": (4.14e-4, 0.0548, 6.38),
    "extrapolated": (6.51e-4, 0.0363, 3.26),
}
FEEDTHROUGH_RATES = {"1 kHz": {}, "2 kHz": {"dt": 5e-4, "np_max": 20}}


def _cubic_only(spec):
    """The task's model with its y² column zeroed (thesis 3.3.1)."""
    from .mpc_ukf import load_model_arg

    m = load_model_arg(None, spec)
    E = np.array(m.E)
    E[:, [j for j, t in enumerate(m.basis) if t.kind == "pow" and t.p == 2]] = 0.0
    return m.replace(E=E, meta={**m.meta, "variant": "cubic-only"})


def _factory(agent: str, cubic_only: bool):
    def make(spec, n):
        if agent == "mpc-ukf":
            return make_mpc_ukf(spec, n, cubic_only=cubic_only)
        return make_mpc_ukf_robust(spec, n, model=_cubic_only(spec) if cubic_only else None)
    return make


def table_3_3(quick: bool, out: Path) -> None:
    """Evaluate the three Table 3.3 cases, fixed and robust baseline, and write the records."""
    env = "fblin_gym/Duffing-v0"
    cases = {"complete": (False, {}), "cubic-only": (True, {}),
             "extrapolated": (False, {"rms": 0.22})}
    for agent, suffix in (("mpc-ukf", ""), ("mpc-ukf-robust", "__robust")):
        for name, (cubic, proto_kw) in cases.items():
            proto = env_spec(env).protocol("quick" if quick else "thesis", **proto_kw)
            cfg = {"cubic_only": True} if cubic else {}
            ev = evaluate(_factory(agent, cubic), env, proto,
                          agent_info={"name": agent, "config": cfg, "study": "table_3_3",
                                      "case": name}, sine=False,
                          command=[sys.executable, "-m", "baselines.studies", *sys.argv[1:]])
            write_json_atomic(ev.record, out / f"table_3_3__{name}{suffix}.json")
            t = ev.record["metrics"]["table_3_3"]
            print(f"Table 3.3 {name:12s} {agent:15s}: measured output RMS "
                  f"{t['measured_output_rms_m']:.3e} m, MPC error {t['mpc_error_pct']:.4f} %, "
                  f"UKF error {t['ukf_error_pct']:.2f} %")


def feedthrough(quick: bool, out: Path) -> None:
    """Evaluate the feedthrough configurations at 1 and 2 kHz and write their records."""
    for rate, kw in FEEDTHROUGH_RATES.items():
        env = env_spec("fblin_gym/DuffingFeedthrough-v0").with_overrides(**kw)
        for ignore in (True, False):
            for conv in (("thesis",) if ignore else ("thesis", "sampled")):
                cfg = {"ignore_D": ignore, "feedthrough": conv}
                ev = evaluate(lambda spec, n, cfg=cfg: make_oracle(spec, n, **cfg),
                              env, "quick" if quick else "thesis", sine=False,
                              agent_info={"name": "mpc-oracle", "config": cfg,
                                          "study": "feedthrough", "rate": rate},
                              command=[sys.executable, "-m", "baselines.studies",
                                       *sys.argv[1:]])
                s5 = suppression(summarise(ev.open_loop_analysis, (0, 5)),
                                 summarise(ev.agent_analysis, (0, 5)))
                ev.record["summary"]["up_to_5_hz"] = {"band": [0, 5], **{
                    f"suppression_{k}": v for k, v in s5.items()}}
                tag = f"{rate.replace(' ', '')}__{'D-ignored' if ignore else 'D-' + conv}"
                write_json_atomic(ev.record, out / f"feedthrough__{tag}.json")
                print(f"feedthrough {rate}, D {'ignored' if ignore else 'included'}, "
                      f"{conv} convention: suppression up to 5 Hz odd "
                      f"{s5['odd']:.1f} dB, even {s5['even']:.1f} dB")


def _f(x, spec):
    return "n/a" if x is None else format(x, spec)


def render(folder: Path = COMMITTED) -> str:
    """The Markdown page, from the records in ``folder``."""
    OUT = Path(folder)
    lines = ["# Thesis studies", "",
             "Generated by `python -m baselines.studies` from the records in "
             "[`studies/`](studies/); do not edit by hand.", "",
             "## Table 3.3: MPC and UKF errors (fblin_gym/Duffing-v0, MPC + UKF)", "",
             "The thesis' baseline (`mpc-ukf`) beside the robust one (`mpc-ukf-robust`: the "
             "joint UKF also estimates the scale of each nonlinearity column and matched "
             "corrections of the linear part). Suppression in both conventions of "
             "docs/protocol.md: mean of per-line dB / power mean.", "",
             "| case | agent | measured output RMS [m] (thesis) | MPC error filtered − ref "
             "(thesis) | UKF error filtered − true (thesis) | odd / even suppression, "
             "(0, 14] Hz, line-dB mean | the same, power mean |",
             "|---|---|---|---|---|---|---|"]
    for name, (o, mpc, ukf) in TABLE_3_3_THESIS.items():
        for agent, suffix in (("mpc-ukf", ""), ("mpc-ukf-robust", "__robust")):
            p = OUT / f"table_3_3__{name}{suffix}.json"
            if not p.exists():
                continue
            r = read_json(p, "fblin_gym.result")
            t = r["metrics"]["table_3_3"]
            s = r["summary"]["scoring"]
            lines.append(
                f"| {name} | `{agent}` | {t['measured_output_rms_m']:.3e} ({o:.2e}) | "
                f"{t['mpc_error_rms_m']:.2e} m = {t['mpc_error_pct']:.4f} % ({mpc} %) | "
                f"{t['ukf_error_rms_m']:.2e} m = {t['ukf_error_pct']:.2f} % ({ukf} %) | "
                f"{_f(s.get('suppression_odd_dbmean'), '.1f')} / "
                f"{_f(s.get('suppression_even_dbmean'), '.1f')} dB | "
                f"{s['suppression_odd']:.1f} / {s['suppression_even']:.1f} dB |")
    lines += ["", "Protocol: the record's (`protocol` key); cubic-only zeroes the first column "
              "of E (thesis 3.3.1); extrapolated excites with 0.22 N RMS (thesis 3.3.2).", "",
              "## Direct feedthrough (fblin_gym/DuffingFeedthrough-v0, D = 2e-4 m/N, oracle MPC)",
              "", "Thesis (Figure 3.6): with D disregarded, ≈ 40 dB reduction up to and "
              "including 5 Hz; including D improves the whole range; the MPC had to run at "
              "2 kHz.", "",
              "| MPC rate | model D | prediction convention | odd / even suppression (0, 5] Hz "
              "| odd / even suppression (0, 14] Hz | effort RMS(u)/RMS(v) |",
              "|---|---|---|---|---|---|"]
    for p in sorted(OUT.glob("feedthrough__*.json")):
        r = read_json(p, "fblin_gym.result")
        a, s, s5 = r["agent"], r["summary"]["scoring"], r["summary"]["up_to_5_hz"]
        cfg = a["config"]
        lines.append(f"| {a['rate']} | {'ignored' if cfg['ignore_D'] else 'included'} | "
                     f"{cfg['feedthrough']} | {_f(s5['suppression_odd'], '.1f')} / "
                     f"{_f(s5['suppression_even'], '.1f')} dB | "
                     f"{_f(s['suppression_odd'], '.1f')} / {_f(s['suppression_even'], '.1f')} dB "
                     f"| {r['metrics']['effort_rms_ratio']:.2f} |")
    prov = None
    for p in sorted(OUT.glob("*.json")):
        prov = read_json(p)["provenance"]
        break
    if prov:
        lines += ["", f"Commit `{prov['git_commit']}`, versions {prov['versions']}, "
                      f"protocol seeds 0…R−1 (see each record)."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    """Run the studies and render the page."""
    ap = ArgumentParser(prog="python -m baselines.studies", description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="quick protocol (for tests)")
    ap.add_argument("--only", choices=("table_3_3", "feedthrough"), help="one study")
    ap.add_argument("--render-only", action="store_true", help="re-render from records")
    ap.add_argument("--update", action="store_true",
                    help="write the committed records and page (leaderboards/studies*) "
                         "instead of runs/studies/")
    args = ap.parse_args(argv)
    out = COMMITTED if args.update else OUT
    page = COMMITTED_PAGE if args.update else OUT / "studies.md"
    out.mkdir(parents=True, exist_ok=True)
    if not args.render_only:
        if args.only in (None, "table_3_3"):
            table_3_3(args.quick, out)
        if args.only in (None, "feedthrough"):
            feedthrough(args.quick, out)
    from fblin_gym._atomic import atomic_output

    with atomic_output(page) as fh:
        fh.write(render(out))
    print(f"records: {out}/\npage:    {page}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
