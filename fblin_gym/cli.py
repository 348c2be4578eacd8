"""The ``fblin-gym`` command line.

Subcommands
-----------
``list``        registered environments and agents
``analyse``     distortion analysis of one agent (default open loop) — thesis Fig. 3.3a
``evaluate``    score an agent against open loop: record, plots, optional rerun log
``identify``    data-driven identification (BLA → subspace → PNLSS) through an env
``leaderboard`` render the leaderboards from the committed result records
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["main"]


def _agent_factory(name: str, env_id: str, model: str | None, config: dict):
    from baselines.registry import make_agent

    # validate once (clear errors before any rollout)
    make_agent(name, env_id, 1, model=model, **config)
    return lambda n: make_agent(name, env_id, n, model=model, **config)


def _parse_config(items: list[str] | None) -> dict:
    out = {}
    for item in items or []:
        if "=" not in item:
            raise SystemExit(f"--config takes KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def _fmt(x, spec="8.2f"):
    return "     n/a" if x is None else format(x, spec)


def format_record(rec: dict) -> str:
    """Human-readable summary table of a result record."""
    lines = [f"{rec['env_id']}  agent={rec['agent'].get('name')}  "
             f"protocol={rec['protocol']['name']} (R={rec['protocol']['n_realisations']}, "
             f"P={rec['protocol']['n_periods']})"]
    for bname, s in rec["summary"].items():
        lo, hi = s["band"]
        lines.append(f"  band {bname} ({lo:g}, {hi:g}] Hz")
        lines.append("                      D_odd   D_even    D_tot  dist/noise")
        lines.append("                       dBc      dBc      dBc       dB")
        ol = s.get("open_loop")
        if ol is not None:
            lines.append(f"    open loop       {_fmt(ol['d_odd'])} {_fmt(ol['d_even'])} "
                         f"{_fmt(ol['d_tot'])} {_fmt(ol['dnr_tot'])}")
        lines.append(f"    agent           {_fmt(s['d_odd'])} {_fmt(s['d_even'])} "
                     f"{_fmt(s['d_tot'])} {_fmt(s['dnr_tot'])}")
        if "suppression_tot" in s:
            lines.append(f"    suppression     {_fmt(s['suppression_odd'])} "
                         f"{_fmt(s['suppression_even'])} {_fmt(s['suppression_tot'])}")
        lines.append(f"    linear-dynamics deviation {s['linear_dynamics_deviation_db']:.2f} dB")
    m = rec["metrics"]
    lines.append(f"  linear tracking error {m['linear_tracking_error_pct']:.4g} %   "
                 f"output RMS {m['output_rms_m']:.3e} m   effort RMS(u)/RMS(v) "
                 f"{m['effort_rms_ratio']:.3f}   max|u| {m['u_max_abs']:.3g}")
    if "table_3_3" in m:
        t = m["table_3_3"]
        lines.append(f"  Table 3.3 row: measured output {t['measured_output_rms_m']:.3e} m, "
                     f"MPC error {t['mpc_error_rms_m']:.3e} m ({t['mpc_error_pct']:.4f} %), "
                     f"UKF error {t['ukf_error_rms_m']:.3e} m ({t['ukf_error_pct']:.2f} %)")
    lines.append(f"  agent {m['agent_us_per_step']:.2f} µs per plant-step; "
                 f"wall {rec['wall_seconds']:.1f} s")
    if "sine" in rec:
        s = rec["sine"]
        extra = ""
        if "filtered_tracking_error_pct" in s:
            extra = f", filtered − ref {s['filtered_tracking_error_pct']:.4g} %"
        lines.append(f"  sine test {s['amplitude']:g} @ {s['frequency']:g} Hz: tracking error "
                     f"{s['tracking_error_pct']:.4g} %{extra} (open loop "
                     f"{s.get('open_loop', {}).get('tracking_error_pct', float('nan')):.4g} %)")
    return "\n".join(lines)


def _default_out(env_id: str, agent: str, quick: bool) -> Path:
    return Path("runs") / f"{env_id.split('/')[-1]}_{agent}{'_quick' if quick else ''}"


def env_table_markdown() -> str:
    """Markdown table of the registered environments, generated from their specs."""
    from .envs import ENVS, env_spec

    rows = ["| id | plant | observes | agent / outer rate | noise σ | action bound | "
            "reward scale | default task |",
            "|---|---|---|---|---|---|---|---|"]
    for env_id in sorted(ENVS):
        s = env_spec(env_id)
        t = s.task
        unit = s.plant.input_unit if hasattr(s.plant, "input_unit") else "V"
        obs = "y + noise" if s.noise_std > 0 else "y (noiseless)"
        if s.ideal:
            obs += f", true state ({s.plant.order})"
        d = getattr(s.plant, "D", 0.0)
        plant = f"{s.plant.name}" + (f", D = {d:g} m/{unit}" if d else "")
        rows.append(
            f"| `{env_id}` | {plant} | {obs} | {1 / s.dt:g} Hz / {t.fs_outer:g} Hz "
            f"(Np_max = {s.np_max}) | {s.noise_std:g} m | ±{s.u_max:g} {unit} | "
            f"{s.y_scale:g} m | odd multisine {t.rms:g} {unit} RMS, {t.n_points} points/period "
            f"({t.n_points / t.fs_outer:g} s), {t.n_periods} period(s) |")
    return "\n".join(rows)


def cmd_list(args) -> int:
    from baselines.registry import AGENTS

    from .envs import ENVS, env_spec

    if args.markdown:
        print(env_table_markdown())
        return 0
    print("environments:")
    for env_id in sorted(ENVS):
        s = env_spec(env_id)
        print(f"  {env_id:34s} agent {1 / s.dt:g} Hz, outer {s.task.fs_outer:g} Hz, "
              f"noise σ={s.noise_std:g} m, obs {s.obs_dim}, |u| ≤ {s.u_max:g}")
    print("agents:")
    for name, (_, desc, needs_model) in sorted(AGENTS.items()):
        print(f"  {name:30s} {desc}{'  (needs --model)' if needs_model else ''}")
    return 0


def cmd_evaluate(args, analyse_only: bool = False) -> int:
    from .benchmark.protocol import evaluate, get_protocol
    from .benchmark.results import write_json_atomic
    from .envs import env_spec

    config = _parse_config(args.config)
    factory = _agent_factory(args.agent, args.env_id, args.model, config)
    proto = get_protocol(args.env_id, "quick" if args.quick else "thesis",
                         **({"seed": args.seed} if args.seed is not None else {}))
    info = {"name": args.agent, "model": args.model, "config": config}
    ev = evaluate(factory, args.env_id, proto, agent_info=info,
                  open_loop=not analyse_only, sine=not analyse_only,
                  progress=not args.no_progress, command=["fblin-gym", *sys.argv[1:]])
    rec = ev.record
    if analyse_only:
        rec["analysis"] = ev.agent_analysis.to_dict()
    out = Path(args.out) if args.out else _default_out(args.env_id, args.agent, args.quick)
    json_path = out if out.suffix == ".json" else out / "record.json"
    plot_dir = json_path.parent
    write_json_atomic(rec, json_path)
    print(format_record(rec))
    from .viz import plot_distortion, plot_distortion_comparison, plot_sine_test, save_figure

    band = rec["summary"]["scoring"]["band"]
    title = f"{args.env_id} — {args.agent}"
    if analyse_only:
        fig = plot_distortion(ev.agent_analysis, band=(0, 1.5 * band[1]), title=title)
        save_figure(fig, plot_dir / "distortion.png")
    else:
        for name, blk in rec["summary"].items():
            hi = blk["band"][1]
            fig = plot_distortion_comparison(ev.open_loop_analysis, ev.agent_analysis,
                                             band=(0, 1.5 * hi),
                                             suptitle=f"{title} ({name} band)")
            save_figure(fig, plot_dir / f"distortion_{name}.png")
        spec = env_spec(args.env_id)
        fig = plot_sine_test(ev.sine_rollout, ev.sine_open_loop, dt=spec.dt,
                             seconds=2.0 / spec.task.sine_frequency, title=title + " — sine test")
        save_figure(fig, plot_dir / "sine.png")
    if getattr(args, "rerun", None):
        from .viz.rerun_log import log_evaluation

        log_evaluation(ev, args.rerun, spawn=args.spawn, stride=args.rerun_stride)
        print(f"rerun recording: {args.rerun}")
    print(f"record: {json_path}\nplots:  {plot_dir}/")
    return 0


def cmd_identify(args) -> int:
    from .benchmark.identification import run_identify

    return run_identify(args)


def cmd_leaderboard(args) -> int:
    from .benchmark.leaderboard import run_leaderboard

    return run_leaderboard(args)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fblin-gym``."""
    p = argparse.ArgumentParser(prog="fblin-gym", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    sl0 = sub.add_parser("list", help="registered environments and agents")
    sl0.add_argument("--markdown", action="store_true",
                     help="print the environment table of the README")
    sl0.set_defaults(func=cmd_list)

    def agent_args(sp, default_agent):
        sp.add_argument("env_id", help="registered environment id, e.g. fblin_gym/Duffing-v0")
        sp.add_argument("--agent", default=default_agent, help="agent name (fblin-gym list)")
        sp.add_argument("--model", help="model file of a model-based agent")
        sp.add_argument("--config", nargs="*", metavar="KEY=VALUE",
                        help="agent configuration overrides (JSON values)")
        sp.add_argument("--quick", action="store_true",
                        help="reduced protocol (3 realisations × 3 periods) for tests")
        sp.add_argument("--seed", type=int, help="base seed (default 0)")
        sp.add_argument("--out", help="output folder, or a .json path for the record")
        sp.add_argument("--no-progress", action="store_true", help="no progress bars")

    sa = sub.add_parser("analyse", help="distortion analysis of one agent (default open loop)")
    agent_args(sa, "open-loop")
    sa.set_defaults(func=lambda a: cmd_evaluate(a, analyse_only=True))
    se = sub.add_parser("evaluate", help="score an agent against open loop")
    agent_args(se, "mpc-ukf")
    se.add_argument("--rerun", metavar="FILE.rrd", help="also log the run to a rerun file")
    se.add_argument("--spawn", action="store_true", help="open the rerun viewer")
    se.add_argument("--rerun-stride", type=int, default=10, metavar="K",
                    help="log every K-th sample of the time series (default 10: the "
                         "thesis protocol is ~32 MB instead of ~340 MB; 1 logs all)")
    se.set_defaults(func=cmd_evaluate)
    si = sub.add_parser("identify", help="identify a PNLSS model from open-loop data")
    si.add_argument("env_id")
    si.add_argument("--out", required=True, help="model file to write (.json)")
    si.add_argument("--quick", action="store_true", help="reduced protocol for tests")
    si.add_argument("--seed", type=int, default=0)
    si.add_argument("--plots", help="folder for the BLA/validation figures "
                                    "(default: beside the model file)")
    si.add_argument("--no-progress", action="store_true")
    si.set_defaults(func=cmd_identify)
    sl = sub.add_parser("leaderboard", help="render leaderboards from result records")
    sl.add_argument("--results", default="leaderboards/results")
    sl.add_argument("--out", default="leaderboards")
    sl.add_argument("--rerun", action="store_true",
                    help="re-evaluate every agent first (baselines/run_all.py)")
    sl.add_argument("--quick", action="store_true", help="with --rerun: quick protocol")
    sl.set_defaults(func=cmd_leaderboard)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``fblin-gym`` console script."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as e:  # bad input: a clear message, not a traceback
        print(f"fblin-gym: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
