"""The fblin-gym command line: list tasks and agents, analyse, evaluate, identify, render.

Every command takes environment ids as registered with Gymnasium, including your own
(``fblin_gym.register_env``) and the ``module:id`` form, which imports ``module`` first.
User errors (an unknown id, agent or option, a bad value, a missing or corrupt file) print
one line on stderr and exit with status 2 (set ``FBLIN_GYM_DEBUG=1`` for the traceback);
nothing is computed before the inputs and the output location have been checked.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

from ._files import check_depth

__all__ = ["build_parser", "env_table_markdown", "main"]

_EPILOG = """\
examples:
  fblin-gym list                                             # tasks and agents
  fblin-gym evaluate fblin_gym/Duffing-v0                    # MPC + UKF, thesis protocol
  fblin-gym evaluate fblin_gym/Duffing-v0 --env kc=1.2e8 --quick
  fblin-gym analyse fblin_gym/Beam-v0                        # distortions of the open loop
  fblin-gym identify fblin_gym/Duffing-v0 --quick            # BLA -> subspace -> PNLSS
  fblin-gym identify --data measured.npz --order 2 --basis "y^2,y^3"
  fblin-gym leaderboard                                      # render leaderboards/ pages

'fblin-gym COMMAND --help' describes each command and its options.
"""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``prog: error: …``) and exit status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class UserError(ValueError):
    """A problem with what the user asked for (reported in one line, exit status 2)."""


# -- parsing helpers -------------------------------------------------------------------


def _parse_kv(items: list[str] | None, option: str) -> dict:
    """``KEY=VALUE`` pairs; values are JSON (``1e-5``, ``true``, ``"text"``) or plain text."""
    out: dict = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise UserError(f"{option} takes KEY=VALUE, got {item!r}")
        if key in out:
            raise UserError(f"{option} {key} given twice")
        try:
            out[key] = json.loads(text)
        except json.JSONDecodeError:
            out[key] = text  # plain text, e.g. reference=model
        except RecursionError:
            raise UserError(f"{option} {key}: the value is nested too deeply") from None
        try:
            check_depth(out[key], f"{option} {key}")
        except ValueError as e:
            raise UserError(str(e)) from None
    return out


def _spec(env_id: str):
    from .envs import env_spec

    try:
        return env_spec(env_id)
    except ValueError as e:
        raise UserError(f"environment id: {e}") from None
    except ModuleNotFoundError as e:
        raise UserError(f"environment id {env_id!r}: {e}") from None


def _overridden(spec, env_kw: dict):
    try:
        return spec.with_overrides(**env_kw)
    except (TypeError, ValueError) as e:
        raise UserError(f"--env: {e}") from None


# -- list --------------------------------------------------------------------------------


def env_table_markdown() -> str:
    """Markdown table of the registered fblin_gym tasks, generated from their specs."""
    from .envs import env_spec, registered_ids

    rows = ["| id | plant | observes | agent / outer rate | noise σ | action bound | "
            "reward scale | default task |",
            "|---|---|---|---|---|---|---|---|"]
    for env_id in sorted(i for i in registered_ids() if i.startswith("fblin_gym/")):
        s = env_spec(env_id)
        t = s.task
        unit = s.input_unit
        obs = "y + noise" if s.noise_std > 0 else "y (noiseless)"
        if s.ideal:
            obs += f", true state ({s.plant.order})"
        d = getattr(s.plant, "D", 0.0)
        plant = f"{s.plant.name}" + (f", D = {d:g} m/{unit}" if d else "")
        if s.perturbation is not None:
            plant += ", drawn per reset: " + ", ".join(
                f"{k} ±{100 * (hi - 1):.0f} %" for k, (lo, hi) in s.perturbation.ranges.items())
        rows.append(
            f"| `{env_id}` | {plant} | {obs} | {1 / s.dt:g} Hz / {t.fs_outer:g} Hz "
            f"(Np_max = {s.np_max}) | {s.noise_std:g} m | ±{s.u_max:g} {unit} | "
            f"{s.y_scale:g} m | odd multisine {t.rms:g} {unit} RMS, {t.n_points} points/period "
            f"({t.n_points / t.fs_outer:g} s), {t.n_periods} period(s) |")
    return "\n".join(rows)


def cmd_list(args) -> int:
    """``fblin-gym list``."""
    from .agents import agent_names, get_agent
    from .envs import env_spec, registered_ids

    if args.markdown:
        print(env_table_markdown())
        return 0
    print("environments (plant parameters are --env keywords):")
    for env_id in registered_ids(args.tag):
        s = env_spec(env_id)
        tags = ",".join(sorted(s.tags))
        print(f"  {env_id:34s} {s.description or s.plant.name}  [{tags}]")
        fam = f"; plant {s.family.describe(s.plant_params)}" if s.family is not None else ""
        print(f"  {'':34s} agent {1 / s.dt:g} Hz, outer {s.task.fs_outer:g} Hz, noise "
              f"σ={s.noise_std:g} m, |u| ≤ {s.u_max:g} {s.input_unit}{fam}")
    print("agents (--agent NAME; --config KEY=VALUE keys in brackets):")
    for name in agent_names():
        e = get_agent(name)
        try:
            keys = e.config_keys()
        except ImportError as exc:  # an optional dependency is missing
            keys = None
            note = f" (unavailable: {exc})"
        else:
            note = ""
        k = "" if keys is None else f" [{', '.join(keys)}]" if keys else ""
        print(f"  {name:16s} {e.description}{'  (needs --model)' if e.needs_model else ''}"
              f"{k}{note}")
    return 0


# -- analyse / evaluate --------------------------------------------------------------------


def _load_model_arg(model: str | None, allow_unstable: bool):
    """A ``--model`` value: PNLSS model files are loaded (validated) here, others passed on."""
    if model is None:
        return None, None
    p = Path(model)
    if not p.exists():
        raise UserError(f"--model {model}: the model file does not exist (the environment id "
                        "is fine)")
    if p.suffix.lower() == ".json":
        from .ident.io import load_model

        try:
            return load_model(p, allow_unstable=allow_unstable), p
        except ValueError as e:
            raise UserError(f"--model: {e}") from None
    return str(p), p


def _settings(spec, agent, config, model_path, proto) -> dict:
    from .benchmark.outputs import file_sha256
    from .benchmark.sweep import cell_settings  # the hash input a sweep cell has

    mp = Path(model_path) if model_path else None
    if mp is not None and mp.is_dir():  # a trained policy's run folder: its model.zip
        mp = mp / "model.zip"
    return cell_settings(spec, agent, config,
                         file_sha256(mp) if mp is not None and mp.exists() else None, proto)


def _check_rerun_path(path: str | None):
    if path is None:
        return None
    p = Path(path)
    if p.suffix != ".rrd":
        raise UserError(f"--rerun must end in .rrd, got {path!r}")
    from ._extras import require

    require("rerun", "--rerun")  # before the evaluation, not after it
    from .benchmark.outputs import prepare_output

    prepare_output(p.with_suffix(".json"), force=True, what="--rerun")
    return p


def _check_video_path(args):
    """``evaluate --video FILE``: an .mp4 path (checked before any work), or None."""
    path = getattr(args, "video", None)
    if path is None:
        return None
    if getattr(args, "robustness", False):
        raise UserError("--video records the sine test, which --robustness does not run")
    from .viz.video import check_video_path

    try:
        return check_video_path(path)
    except ValueError as e:
        raise UserError(str(e)) from None


def _add_ray_options(sp, gate: str, what: str) -> None:
    """``--ray``, ``--address``, ``--max-parallel`` and the cluster options, for ``what``.

    The cluster options are :func:`_add_cluster_options`' (the same for every command).
    """
    sp.add_argument("--ray", action="store_true",
                    help=f"with {gate}: run the {what} as Ray tasks (a local Ray with all "
                         "cores, or the cluster at --address; needs the scale extra)")
    sp.add_argument("--address", metavar="ADDR",
                    help="with --ray: join this Ray cluster ('auto' or HOST:PORT)")
    sp.add_argument("--max-parallel", type=int, metavar="N",
                    help=f"with --ray: at most N {what} at once")
    _add_cluster_options(sp, "with --ray", what)


def _add_cluster_options(sp, when: str, what: str) -> None:
    """``--retries``, ``--runtime-env`` and ``--allow-mixed``: how Ray runs the tasks.

    Every command that runs on Ray takes them; :func:`_cluster_options` reads them.
    """
    from .benchmark.executor import DEFAULT_RETRIES

    sp.add_argument("--retries", type=int, metavar="N",
                    help=f"{when}: run one of the {what} whose worker or node died up to N "
                         f"more times (default {DEFAULT_RETRIES}; errors of the task itself "
                         "are not retried)")
    sp.add_argument("--runtime-env", metavar="FILE",
                    help=f"{when}: JSON/YAML runtime_env for the workers (working_dir, pip, "
                         "py_modules, env_vars)")
    sp.add_argument("--allow-mixed", action="store_true",
                    help=f"{when}: run even if nodes import another fblin_gym version or "
                         "commit than this process (default: refuse)")


def _given_cluster_options(args) -> list[str]:
    """The cluster options (:func:`_add_cluster_options`) given on the command line."""
    return [o for o, v in (("--retries", args.retries is not None),
                           ("--runtime-env", args.runtime_env),
                           ("--allow-mixed", args.allow_mixed)) if v]


def _cluster_options(args) -> dict:
    """The cluster options as ``run_tasks`` keywords (``retries``, ``runtime_env``, …).

    Checked, and the runtime_env file read, here: before any work.
    """
    from .benchmark.executor import DEFAULT_RETRIES, load_runtime_env

    if args.retries is not None and args.retries < 0:
        raise UserError(f"--retries must be an integer >= 0, got {args.retries}")
    return {"retries": DEFAULT_RETRIES if args.retries is None else args.retries,
            "runtime_env": load_runtime_env(args.runtime_env) if args.runtime_env else None,
            "allow_mixed": bool(args.allow_mixed)}


def _check_ray_options(args, gated: bool, gate: str) -> dict:
    """Check :func:`_add_ray_options`' flags before any work; the executor's keywords.

    Returns ``parallel``, ``address``, ``max_parallel``, ``retries``, ``runtime_env`` and
    ``allow_mixed`` of :func:`fblin_gym.benchmark.executor.run_tasks`.
    """
    cluster = _given_cluster_options(args)
    if (args.ray or args.address or args.max_parallel is not None or cluster) and not gated:
        raise UserError(f"--ray, --address, --max-parallel, --retries, --runtime-env and "
                        f"--allow-mixed only apply with {gate}")
    need = [o for o, v in (("--address", args.address),
                           ("--max-parallel", args.max_parallel is not None)) if v] + cluster
    if need and not args.ray:
        raise UserError(f"options {', '.join(need)} need --ray")
    if args.max_parallel is not None and args.max_parallel < 1:
        raise UserError(f"--max-parallel must be >= 1, got {args.max_parallel}")
    if args.ray:
        from .benchmark.executor import RAY_INSTALL_HINT, ray_available

        if not ray_available():
            raise UserError(f"--ray: Ray is not installed: {RAY_INSTALL_HINT}")
    return {"parallel": bool(args.ray), "address": args.address,
            "max_parallel": args.max_parallel, **_cluster_options(args)}


def cmd_evaluate(args, analyse_only: bool = False) -> int:
    """``fblin-gym evaluate`` and ``fblin-gym analyse``."""
    from .agents import check_config, get_agent, make_agent
    from .benchmark.outputs import RunOutput, default_run_dir, prepare_output
    from .benchmark.protocol import evaluate
    from .benchmark.results import format_record, to_jsonable

    spec = _spec(args.env_id)
    env_kw = _parse_kv(args.env, "--env")
    spec_o = _overridden(spec, env_kw)
    config = _parse_kv(args.config, "--config")
    entry = get_agent(args.agent)
    check_config(args.agent, config)
    model, model_path = _load_model_arg(args.model, args.allow_unstable)
    if entry.needs_model and model is None:
        raise UserError(f"agent {args.agent!r} needs --model FILE")
    try:  # validate the agent once on the env it will act on (clear errors before any work)
        make_agent(args.agent, spec_o, 1, model=model, **config)
    except (TypeError, ValueError) as e:
        raise UserError(f"agent {args.agent!r}: {e}") from None
    proto = spec_o.protocol("quick" if args.quick else "thesis",
                            **({"seed": args.seed} if args.seed is not None else {}))
    video = _check_video_path(args)  # before anything is written
    out = args.out or default_run_dir("evaluate", spec.env_id, args.agent,
                                      _settings(spec_o, args.agent, config, model_path, proto))
    rerun = _check_rerun_path(getattr(args, "rerun", None))
    # --rerun on a configuration already evaluated: log it, keep the record (same seeds)
    keep = rerun is not None and not args.force and not getattr(args, "robustness", False) \
        and _holds_record(out)
    out_path, is_file = prepare_output(out, force=args.force or keep)
    if rerun is not None and args.rerun_stride < 1:
        raise UserError(f"--rerun-stride must be an integer >= 1, got {args.rerun_stride}")
    if getattr(args, "robustness", False) and spec_o.robustness is None:
        raise UserError(f"--robustness: {spec.env_id} is not a perturbed task (try "
                        "fblin_gym/DuffingPerturbed-v0 or fblin_gym/BeamPerturbed-v0)")
    if not analyse_only:
        executor = _check_ray_options(args, args.robustness, "--robustness")
    info = {"name": args.agent, "model": str(model_path) if model_path else None,
            "config": config}

    def factory(spec_, n):
        return make_agent(args.agent, spec_, n, model=model, **config)

    from .benchmark.warmup import warm_up

    warm_up(factory, spec_o)  # compile first (with a note if slow): honest progress bars
    if getattr(args, "robustness", False):
        return _robustness(args, spec, factory, info, out_path, is_file, executor)
    print(f"{'analysing' if analyse_only else 'evaluating'} {args.agent} on {spec.env_id} "
          f"({proto.name} protocol: {proto.n_realisations} realisations × {proto.n_periods} "
          f"periods) …", flush=True)
    ev = evaluate(factory, spec_o, proto, agent_info=info, open_loop=not analyse_only,
                  sine=not analyse_only, progress=not args.no_progress,
                  command=["fblin-gym", *sys.argv[1:]])
    rec = ev.record
    if analyse_only and ev.agent_analysis is not None:
        rec["analysis"] = ev.agent_analysis.to_dict()
    if keep:
        return _log_only(ev, rec, rerun, args, out_path if is_file else out_path / "record.json")
    run = RunOutput(out_path, is_file, force=args.force)
    try:
        _save_artefacts(ev, run, f"{spec.env_id} — {args.agent}", not args.no_plots,
                        analyse_only)
        rec["artefacts"] = run.manifest()
        text = json.dumps(to_jsonable(rec), indent=1, allow_nan=False) + "\n"
        record_path = run.commit(text)
    except BaseException:
        run.abort()
        raise
    print(format_record(rec))
    if rerun is not None:
        from .viz.rerun_log import log_evaluation

        log_evaluation(ev, rerun, spawn=args.spawn, stride=args.rerun_stride)
        print(f"rerun recording: {rerun}")
    if video is not None and ev.sine_rollout is not None:
        from .viz.video import write_rollout_video

        n = write_rollout_video(ev.sine_rollout, ev.spec, video)
        print(f"video:  {video} (sine test, {n} frames)")
    print(f"record: {record_path}")
    for kind, a in rec["artefacts"].items():
        print(f"{'trace:' if kind == 'sine_trace' else 'plot: '} {record_path.parent / a['file']}")
    return 0


def _save_artefacts(ev, run, title: str, plots: bool, analyse_only: bool) -> None:
    """An evaluation's figures (with ``plots``) and its sine test's trace, staged in ``run``."""
    if plots:
        from .viz.report import save_evaluation_plots

        save_evaluation_plots(ev, run, title=title, analyse_only=analyse_only)
    if ev.sine_rollout is not None:  # the sine test's last period, for the site
        from .benchmark.traces import sine_trace, write_trace

        trace = sine_trace(ev.record["sine"], ev.sine_rollout, ev.sine_open_loop, ev.spec)
        run.add_artefact("sine_trace", write_trace(
            trace, run.artefact_path("sine_trace", ".json")))


def _holds_record(out) -> bool:
    """Whether ``--out`` already holds a result record (a run folder's or a .json file)."""
    p = Path(out)
    return (p / "record.json").is_file() if p.suffix.lower() != ".json" else p.is_file()


def _log_only(ev, rec, rerun: Path, args, record_path: Path) -> int:
    """``evaluate --rerun`` where the record exists: the rerun recording only."""
    from .benchmark.results import format_record
    from .viz.rerun_log import log_evaluation

    print(format_record(rec))
    log_evaluation(ev, rerun, spawn=args.spawn, stride=args.rerun_stride)
    print(f"rerun recording: {rerun}")
    print(f"record: {record_path} (kept: it holds this configuration's result; --force "
          "replaces it)")
    return 0


def _robustness(args, spec, factory, info, out_path, is_file, executor: dict) -> int:
    """``evaluate --robustness``: the task's fixed set of perturbed plants.

    ``executor``: the Ray options, from :func:`_check_ray_options`.
    """
    from .benchmark.outputs import RunOutput
    from .benchmark.results import to_jsonable
    from .benchmark.robustness import evaluate_robustness

    if spec.robustness is None:
        raise UserError(f"--robustness: {spec.env_id} is not a perturbed task (try "
                        "fblin_gym/DuffingPerturbed-v0 or fblin_gym/BeamPerturbed-v0)")
    rp = spec.robustness
    base = "quick" if args.quick else rp.base
    print(f"robustness protocol of {spec.env_id}: {rp.n_random} drawn plants + "
          f"{len(rp.corners)} corners, {base} protocol each …", flush=True)
    rec = evaluate_robustness(factory, spec, base=base, agent_info=info,
                              progress=not args.no_progress,
                              command=["fblin-gym", *sys.argv[1:]], **executor)
    run = RunOutput(out_path, is_file, force=args.force)
    try:
        path = run.commit(json.dumps(to_jsonable(rec), indent=1, allow_nan=False) + "\n")
    except BaseException:
        run.abort()
        raise
    print(_plants_table(rec))
    print(f"record: {path}")
    return 0


def _plants_table(rec: dict) -> str:
    """The per-plant figures (the registry's ``plants`` metrics) and their worst case."""
    from .benchmark.leaderboard import get_field
    from .benchmark.metrics import view
    from .benchmark.robustness import plant_value

    def f(x, fmt):
        return "n/a" if x is None else format(x, fmt)

    cols = view("plants")
    widths = [max(10, len(m.header)) for m in cols]
    lines = [f"  {'plant':22s} " + " ".join(f"{m.header:>{w}s}"
                                             for m, w in zip(cols, widths, strict=True))]
    for p in rec["plants"]:
        lines.append(f"  {p['name']:22s} " + " ".join(
            f"{f(plant_value(p, m), m.fmt):>{w}s}" for m, w in zip(cols, widths, strict=True)))
    worst = ", ".join(f"{m.label} {f(get_field(rec, m.path, None), m.fmt)}"
                      + (f" {m.unit}" if m.unit else "") for m in cols)
    lines.append(f"  worst case: {worst} (worst D_tot: plant {rec['summary']['worst_plant']}); "
                 f"wall {rec['wall_seconds']:.0f} s")
    return "\n".join(lines)


# -- identify ------------------------------------------------------------------------------


def _basis_arg(args):
    from .systems.basis import Basis

    if args.basis and args.exponents:
        raise UserError("give --basis or --exponents, not both")
    try:
        if args.basis:
            return Basis.parse(args.basis)
        if args.exponents:
            return Basis.parse(args.exponents)
    except (TypeError, ValueError) as e:
        raise UserError(f"--basis: {e}") from None
    return None


def _print_identification(stats: dict, rep: dict, validation: str) -> None:
    ve = stats["validation_error_pct"]
    th = stats.get("thesis_validation_error_pct") or {}
    print(f"\nvalidation error std(y − ŷ)/std(y), last period of {validation}:")
    print(f"  {'model':38s} {'ours':>9s} {'thesis':>9s}")
    rows = [("parametric BLA", ve["bla"], th.get("bla")),
            ("PNLSS (this fit)", ve["pnlss"], th.get("pnlss"))]
    if ve.get("reference_model") is not None:
        rows.append((f"thesis model ({stats['reference_model']}), same data",
                     ve["reference_model"], None))
    for name, ours, ref in rows:
        print(f"  {name:38s} {ours:8.2f}% {'' if ref is None else f'{ref:8.2f}%':>9s}")
    ch = rep["choices"]
    lead = ch.get("lead", {})
    print(f"choices: {ch['n_excited']} excited lines ({ch['excited_from']}), "
          f"{ch['n_transient']} transient period(s) dropped ({ch['n_transient_from']}), "
          f"simulation lead {lead.get('lead_periods', '?')} period(s) ({lead.get('from')})")
    res = rep["resonance"]
    print(f"resonance: BLA peak {res['f_bla_peak']:.4f} Hz (9-line smoothed "
          f"{res['f_bla_peak_smooth']:.4f} Hz), parametric BLA modes "
          f"{', '.join(f'{f:.4f}' for f in np.atleast_1d(res['f_modes']))} Hz")
    t = rep["timing"]
    stages = [k for k in ("collect", "bla", "subspace", "lm_linear", "pnlss", "validation")
              if k in t]
    print("time: " + ", ".join(f"{k} {t[k]:.2f} s" for k in stages) +
          f"; total {t['total']:.2f} s")


def _identify_from_data(args, basis):
    from .ident import identify, load_data

    spec = _spec(args.env_id) if args.env_id else None
    try:
        data = load_data(args.data, fs=args.fs, period=args.period)
    except FileNotFoundError as e:
        raise UserError(f"--data: {e}") from None
    except (TypeError, ValueError) as e:
        raise UserError(f"--data: {e}") from None
    if args.order is not None:
        from ._validate import as_int

        as_int("--order", args.order, ge=1, le=64)
    order = args.order if args.order is not None else (spec.plant.order if spec else None)
    if basis is None and spec is not None and not spec.plant.continuous_lure().basis.has_user:
        basis = spec.model_basis()
    u, y = np.asarray(data.u), np.asarray(data.y)
    R = u.shape[0]
    if data.u_val is not None:
        if args.validation is not None:
            raise UserError("--validation: the data file carries its own validation data "
                            "(u_val, y_val)")
        u_val, y_val, vdesc = data.u_val, data.y_val, "the file's validation data"
    else:
        r = R - 1 if args.validation is None else args.validation
        if not -R <= r < R:
            raise UserError(f"--validation must be a realisation index in [0, {R - 1}], "
                            f"got {args.validation}")
        r %= R
        if R < 3:
            raise UserError(f"--data holds {R} realisations: holding one out for validation "
                            "needs R >= 3 (or put u_val, y_val in the file)")
        keep = [i for i in range(R) if i != r]
        u_val, y_val, vdesc = u[r], y[r], f"realisation {r}"
        u, y = u[keep], y[keep]
    from .benchmark.results import provenance

    meta = {"data_file": str(Path(args.data).name), "source": data.source,
            "validation": vdesc, "provenance": provenance(["fblin-gym", *sys.argv[1:]])}
    t0 = time.perf_counter()
    try:
        if order is None or basis is None:  # structure chosen from the data
            from .ident.select import select_and_identify

            model, rep = select_and_identify(
                u, y, data.fs, order=order, basis=basis, u_val=u_val, y_val=y_val, meta=meta,
                progress=None if args.no_progress else _candidate_progress)
        else:
            model, rep = identify(u, y, data.fs, basis, order, u_val=u_val,
                                  y_val=y_val, progress=None if args.no_progress else True,
                                  meta=meta)
    except ValueError as e:
        raise UserError(f"--data {args.data}: {e}") from None
    rep["timing"]["total"] = time.perf_counter() - t0
    stats = {"validation_error_pct": {"bla": rep["err_bla_pct"], "pnlss": rep["err_nl_pct"],
                                      "reference_model": None},
             "resonance_hz": rep["resonance"], "timing_s": dict(rep["timing"]),
             "choices": rep["choices"]}
    if "selection" in rep:
        stats["selection"] = rep["selection"]["reason"]
    return model.replace(meta={**model.meta, "report": stats}), rep, stats, vdesc, data.fs, \
        f"{Path(args.data).name}"


def _candidate_progress(stage, row):
    err = "failed" if row["err_nl_pct"] is None else f"{row['err_nl_pct']:.3f} %"
    print(f"  candidate {', '.join(row['basis'])} (n = {row['order']}): {err} "
          f"in {row['time_s']:.1f} s", flush=True)


def _data_settings(args, basis, env_kw: dict) -> tuple[dict, str]:
    """Settings (the run folder's key) and name of ``identify --data FILE``."""
    if env_kw:
        raise UserError("--env applies to identification through an environment, not to "
                        "--data")
    from .benchmark.outputs import file_sha256

    if not Path(args.data).exists():
        raise UserError(f"--data {args.data}: the file does not exist")
    settings = {"data_sha256": file_sha256(args.data), "order": args.order,
                "basis": None if basis is None else list(basis.labels),
                "validation": args.validation, "env_id": args.env_id}
    return settings, Path(args.data).stem


def cmd_identify(args) -> int:
    """``fblin-gym identify``: from an environment or from a data file."""
    from .benchmark.outputs import default_run_dir, prepare_output

    if args.env_id is None and args.data is None:
        raise UserError("give an environment id or --data FILE")
    basis = _basis_arg(args)
    env_kw = _parse_kv(args.env, "--env")
    if args.data is not None:
        settings, name = _data_settings(args, basis, env_kw)
    else:
        spec = _spec(args.env_id)
        spec_o = _overridden(spec, env_kw)
        changes = {}
        if args.order is not None:
            changes["order"] = args.order
        if basis is not None:
            changes["basis"] = basis
        from .benchmark.identification import task_protocol

        try:
            proto = task_protocol(spec_o, quick=args.quick, seed=args.seed, **changes)
        except (TypeError, ValueError) as e:
            raise UserError(str(e)) from None
        settings = {"env_id": spec.env_id, "env_overrides": spec_o.overrides_json(),
                    "protocol": proto.to_dict()}
        name = spec.env_id
    out = args.out or (default_run_dir("identify", name, None, settings) / "model.json")
    out_path, _ = prepare_output(out, force=args.force)
    if out_path.suffix.lower() != ".json":
        raise UserError(f"--out must be a .json model file, got {out}")
    plot_dir = Path(args.plots) if args.plots else out_path.parent
    if args.plots:
        prepare_output(plot_dir / f"{out_path.stem}_bla.json", force=True, what="--plots")

    if args.data is not None:
        print(f"identifying from {args.data} …", flush=True)
        model, rep, stats, vdesc, fs, title = _identify_from_data(args, basis)
    else:
        from .benchmark.identification import identify_task

        print(f"collecting {proto.n_realisations} × {proto.n_periods} periods × "
              f"{proto.n_points} samples through {spec.env_id} …", flush=True)
        model, rep, spec_used = identify_task(
            spec_o, quick=args.quick, seed=args.seed, progress=not args.no_progress,
            command=["fblin-gym", *sys.argv[1:]], **changes)
        stats = model.meta["report"]
        vdesc = f"realisation {proto.n_realisations - 1}"
        fs, title = 1.0 / spec_used.dt, spec.env_id
    # the model file and the figures beside it are one set: staged, the model written last
    from .benchmark.outputs import RunOutput
    from .ident.io import model_to_dict
    from .viz.report import save_identification_plots

    run = RunOutput(out_path, True, force=args.force)
    try:
        plots = []
        if not args.no_plots and not args.plots:
            for kind, p in zip(("bla", "validation"),
                               save_identification_plots(rep, fs, run.stage, out_path.stem,
                                                         title), strict=True):
                run.add_artefact(kind, p)
                plots.append(run.final_artefact_path(kind))
        text = json.dumps(model_to_dict(model), indent=1, allow_nan=False) + "\n"
        run.commit(text)
    except BaseException:
        run.abort()
        raise
    if "selection" in rep:
        from .ident.select import format_selection

        print("\nstructure chosen from the data:\n" + format_selection(rep["selection"]))
    _print_identification(stats, rep, vdesc)
    print(f"model: {out_path}")
    if not args.no_plots and args.plots:
        plots = save_identification_plots(rep, fs, plot_dir, out_path.stem, title)
    for p in ([] if args.no_plots else plots):
        print(f"plot:  {p}")
    return 0


# -- compile ---------------------------------------------------------------------------------


def cmd_compile(args) -> int:
    """``fblin-gym compile``: compile (and cache) the kernels of the benchmark, in parallel."""
    from ._validate import as_int
    from .benchmark.warmup import compile_all

    if args.workers is not None:  # (before any worker starts)
        as_int("--workers", args.workers, ge=1, le=1024)
    t0 = time.perf_counter()
    times = compile_all(workers=args.workers, progress=not args.no_progress)
    short = {j: s for j, s in times.items() if s is not None and s < 1.0}
    for job, sec in times.items():
        if sec is not None and job not in short:
            print(f"  {job.split(':', 1)[1]:52s} {sec:6.1f} s")
    skipped = sum(s is None for s in times.values())
    print(f"  {len(short)} more job(s) under 1 s each (their kernels were cached by the others)"
          + (f"; {skipped} skipped (the agent does not run on that task)" if skipped else ""))
    print(f"kernels compiled and cached in {time.perf_counter() - t0:.1f} s")
    return 0


# -- leaderboard -----------------------------------------------------------------------------


def cmd_leaderboard(args) -> int:
    """``fblin-gym leaderboard``: optionally re-evaluate every entry, then render the pages."""
    from .benchmark.leaderboard import load_records, render, write_pages

    executor = _check_ray_options(args, args.rerun, "--rerun")
    if args.update and not args.rerun:
        raise UserError("--update replaces the committed records with re-evaluated ones: it "
                        "needs --rerun")
    results, out = _leaderboard_folders(args)
    written = []
    if args.rerun:
        from .benchmark.entries import load_entries, run_entries
        entries = load_entries(args.entries)
        written = run_entries(entries, results=results, quick=args.quick, only=args.only,
                              command=["fblin-gym", *sys.argv[1:]],
                              progress=not args.no_progress, **executor)
    records = load_records(results)
    trace_status = _sine_traces(records, args, results, out) if args.sine_traces else 0
    if args.html:
        status = max(trace_status, _write_site(records, args, results))
        if written and not args.update:
            status = max(status, _compare_with_committed(written, args.quick))
        return status
    for path in write_pages(render(records), out):
        print(f"wrote {path}")
    from .viz.profile import save_suite_profile  # the suite page's performance profiles

    png = save_suite_profile(records, out)
    if png is not None:
        print(f"wrote {png}")
    print(f"{len(records)} record(s) from {results}")
    if written and not args.update:
        return max(trace_status, _compare_with_committed(written, args.quick))
    return trace_status


COMMITTED_RESULTS = Path("leaderboards/results")
"""The committed records (``leaderboard --rerun --update`` replaces them)."""
RERUN_DIR = Path("runs/leaderboard")
"""Where ``leaderboard --rerun`` writes its records (``results/``) and pages."""


def _leaderboard_folders(args) -> tuple[Path, Path]:
    """``(records, pages)`` folders: the committed ones, or ``runs/`` for a plain rerun."""
    into_runs = args.rerun and not args.update
    results = Path(args.results) if args.results else (
        RERUN_DIR / "results" if into_runs else COMMITTED_RESULTS)
    out = Path(args.out) if args.out else (RERUN_DIR if into_runs else Path("leaderboards"))
    return results, out


def _compare_with_committed(written, quick: bool) -> int:
    """Compare re-evaluated records with the committed ones (1 if any figure differs)."""
    from .benchmark.leaderboard import compare_quick_check, quick_check_values
    from .benchmark.results import read_json

    differ = 0
    print(f"against the committed records in {COMMITTED_RESULTS}/:")
    for path in written:
        name = path.name.removesuffix("__quick.json") + ".json" if quick else path.name
        committed = COMMITTED_RESULTS / name
        if not committed.is_file():
            print(f"  {path.name}: no committed record {name}")
            continue
        old = read_json(committed)
        # a quick rerun reproduces the committed record's stored quick check
        expected = (old.get("quick_check") or {}).get("values") if quick else \
            quick_check_values(old)
        bad = compare_quick_check(expected or {}, read_json(path))
        differ += bool(bad)
        print(f"  {path.name}: " + ("reproduces " + name if not bad else
                                    "differs from " + name + ": " + "; ".join(bad)))
    if differ:
        print(f"{differ} record(s) differ; `fblin-gym leaderboard --rerun --update` (same "
              "options) replaces the committed ones", file=sys.stderr)
    return 1 if differ else 0


def _sine_traces(records, args, results: Path, out: Path) -> int:
    """``leaderboard --sine-traces``: re-run the records' sine tests for their time traces."""
    from .benchmark.traces import (
        TRACES_DIR,
        check_trace,
        rerun_trace,
        trace_is_current,
        trace_name,
        write_trace,
    )

    folder = out / TRACES_DIR
    chosen = {f: r for f, r in sorted(records.items())
              if not args.only or args.only in Path(f).stem}
    if args.only and not chosen:
        raise UserError(f"--only {args.only!r}: no record of {results} matches")
    made = kept = skipped = failed = 0
    t_all = time.perf_counter()
    for fname, rec in chosen.items():
        dest = folder / trace_name(fname)
        if not isinstance(rec.get("sine"), dict) or not (rec.get("reproduce") or {}).get(
                "command"):
            skipped += 1  # robustness records, records made outside the leaderboard
            continue
        if dest.is_file() and trace_is_current(check_trace(dest), results / fname):
            kept += 1
            continue
        t0 = time.perf_counter()
        try:
            trace = rerun_trace(rec, results / fname, Path.cwd())
        except (ValueError, TypeError, ImportError) as e:
            print(f"  {fname}: no trace ({e})", flush=True)
            failed += 1
            continue
        write_trace(trace, dest)
        made += 1
        print(f"  {dest} ({time.perf_counter() - t0:.1f} s)", flush=True)
    print(f"sine traces in {folder}: {made} made, {kept} already current, {skipped} record(s) "
          f"without a sine test or reproduce command, {failed} failed "
          f"({time.perf_counter() - t_all:.0f} s)")
    return 1 if failed else 0


def _write_site(records, args, results: Path) -> int:
    """``leaderboard --html DIR``: the static site (figures drawn from the records)."""
    from .benchmark.site import INDEX, write_site
    from .benchmark.traces import TRACES_DIR, find_traces
    from .viz.profile import save_suite_profile
    from .viz.site import save_record_figures

    out = Path(args.html)
    # the learning curves and the sine traces are committed beside the pages (leaderboards/)
    pages = Path(args.out) if args.out else Path("leaderboards")
    traces = find_traces(records, results, pages / TRACES_DIR)
    figures = save_record_figures(records, out / "figures",
                                  traces={f: t for f, (t, _) in traces.items()})
    rel = {f: {k: p.relative_to(out).as_posix() for k, p in kinds.items()}
           for f, kinds in figures.items()}
    save_suite_profile(records, out)
    paths = write_site(records, out, results, rel, curves_dir=pages / "curves",
                       traces={f: p for f, (_, p) in traces.items()})
    n_fig = sum(len(k) for k in figures.values())
    print(f"wrote {len(paths)} file(s) and {n_fig} figure(s) into {out} from {len(records)} "
          f"record(s) of {results} ({len(traces)} with a sine-test trace); open "
          f"{out / INDEX} in a browser")
    return 0


# -- sweep -----------------------------------------------------------------------------------


def cmd_sweep(args) -> int:
    """``fblin-gym sweep``: evaluate every cell of a sweep file (on Ray, or in this process)."""
    from .benchmark.executor import RAY_INSTALL_HINT, ray_available
    from .benchmark.sweep import (
        collect_sweep,
        load_sweep,
        parse_shard,
        prepare_sweep_dir,
        run_sweep,
    )

    if args.max_parallel is not None and args.max_parallel < 1:
        raise UserError(f"--max-parallel must be >= 1, got {args.max_parallel}")
    shard = parse_shard(args.shard) if args.shard is not None else None
    no_ray = args.no_ray or shard is not None or args.collect
    ray_only = [o for o, v in (("--address", args.address),
                               ("--max-parallel", args.max_parallel)) if v] + \
        _given_cluster_options(args)
    if no_ray and ray_only:
        mode = "--collect" if args.collect else "--shard" if shard else "--no-ray"
        raise UserError(f"{', '.join(ray_only)} only apply on Ray; {mode} runs no Ray")
    cluster = _cluster_options(args)  # checked (and the runtime_env read) before any work
    if args.collect and (args.force or shard):
        raise UserError("--collect only writes the summary; it takes no --force or --shard")
    sweep = load_sweep(args.file)  # the whole file is validated before any work
    n = len(sweep.cells)
    if args.collect:
        res = collect_sweep(sweep, args.out, plot=not args.no_plots)
        counts = {k: sum(r["status"] == k for r in res.rows) for k in ("ok", "failed",
                                                                       "pending")}
        print(f"{res.out}: {counts['ok']} cell(s) done, {counts['failed']} failed, "
              f"{counts['pending']} not run yet; summary: {res.summary}")
        return 1 if counts["failed"] or counts["pending"] else 0
    if not no_ray and not ray_available():
        raise UserError(f"Ray is not installed: {RAY_INSTALL_HINT}; or pass --no-ray to run "
                        f"the {n} cell(s) one after another in this process")
    out = prepare_sweep_dir(args.out)
    where = (f"shard {shard[0]}/{shard[1]} in this process" if shard else
             "in this process, one after another" if no_ray else
             f"on the Ray cluster at {args.address}" if args.address else "on a local Ray")
    print(f"sweep {args.file}: {n} cell(s) ({len(sweep.envs)} env(s) × {len(sweep.agents)} "
          f"agent(s) × {n // max(1, len(sweep.envs) * len(sweep.agents) * len(sweep.seeds))} "
          f"grid point(s) × {len(sweep.seeds)} seed(s), {sweep.protocol} protocol) {where} "
          f"-> {out}", flush=True)

    def log(msg):
        from tqdm.auto import tqdm

        tqdm.write(msg, file=sys.stderr)

    res = run_sweep(sweep, out, parallel=not no_ray, address=args.address,
                    max_parallel=args.max_parallel, progress=not args.no_progress,
                    force=args.force, retry_failed=not args.skip_failed,
                    command=["fblin-gym", *sys.argv[1:]], plot=not args.no_plots, log=log,
                    shard=shard, **cluster)
    rows = [r for r in res.rows if shard is None or r["cell"] % shard[1] == shard[0]]
    failed = sum(r["status"] == "failed" for r in rows)
    print(f"{res.evaluated} cell(s) evaluated, {res.skipped} skipped (already done), "
          f"{res.claimed_elsewhere} left to other drivers, {res.failed} failed in this run; "
          f"{res.seconds:.1f} s")
    print(f"summary: {res.summary}")
    if res.plot is not None:
        print(f"plot:    {res.plot}")
    if failed:
        print(f"{failed} cell(s) failed: see the *.failed.json files and logs/ in {out}",
              file=sys.stderr)
        return 1
    return 0


# -- parser ----------------------------------------------------------------------------------


def _fmt_class(prog):
    return argparse.RawDescriptionHelpFormatter(prog, max_help_position=32, width=100)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fblin-gym``."""
    p = _Parser(prog="fblin-gym", description=__doc__.split("\n")[0], epilog=_EPILOG,
                formatter_class=_fmt_class)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND",
                           parser_class=_Parser)

    sl0 = sub.add_parser("list", help="registered tasks and agents", formatter_class=_fmt_class,
                         description="List the registered fblin_gym tasks (with their plant "
                                     "parameters) and the registered agents.")
    sl0.add_argument("--markdown", action="store_true",
                     help="print the task table of the README (Markdown) instead")
    sl0.add_argument("--tag", help="only tasks with this tag (e.g. benchmark, ideal, beam)")
    sl0.set_defaults(func=cmd_list)

    def common(sp, default_agent, what):
        sp.add_argument("env_id", help="environment id, e.g. fblin_gym/Duffing-v0, a user id "
                                       "registered with fblin_gym.register_env, or "
                                       "module:ns/Name-v0")
        sp.add_argument("--agent", default=default_agent,
                        help=f"agent name, see 'fblin-gym list' (default: {default_agent})")
        sp.add_argument("--model", help="model file of a model-based agent (PNLSS .json or a "
                                        "trained policy's model.zip; default: the task's)")
        sp.add_argument("--config", action="extend", nargs="+", metavar="KEY=VALUE",
                        help="agent configuration, JSON values (e.g. q_ratio=20 "
                             "reference=model); keys: 'fblin-gym list'")
        sp.add_argument("--env", action="extend", nargs="+", metavar="KEY=VALUE",
                        help="environment overrides, JSON values: plant parameters (kc=1.2e8), "
                             "noise_std, dt, np_max, u_max, n_points, rms, …")
        sp.add_argument("--quick", action="store_true",
                        help="the task's quick protocol (Duffing: 3 realisations × 3 periods "
                             "of 10 s) instead of the thesis protocol")
        sp.add_argument("--seed", type=int,
                        help="base seed: sub-environment j is seeded seed + j (default 0)")
        sp.add_argument("--out", help="output: a folder (record.json and plots inside) or a "
                                      ".json path (plots beside it, named after it); default "
                                      f"runs/<env>_<agent>_<hash>/, one folder per {what}")
        sp.add_argument("--force", action="store_true",
                        help="replace an existing result at --out")
        sp.add_argument("--no-plots", action="store_true", help="write the record only")
        sp.add_argument("--allow-unstable", action="store_true",
                        help="accept a model file whose linear part is unstable")
        sp.add_argument("--no-progress", action="store_true", help="no progress bars")

    sa = sub.add_parser("analyse", formatter_class=_fmt_class,
                        help="distortion analysis of one agent (default: open loop)",
                        description="Nonlinear distortion analysis of one agent's closed loop "
                                    "(default: open loop, thesis Figures 3.3a/3.7): odd and "
                                    "even detection lines against the noise floor.")
    common(sa, "open-loop", "configuration")
    sa.set_defaults(func=lambda a: cmd_evaluate(a, analyse_only=True))

    se = sub.add_parser("evaluate", formatter_class=_fmt_class,
                        help="score an agent against open loop (record, plots, rerun)",
                        description="Score an agent with the task's distortion protocol "
                                    "against open loop on the same seeds, plus the sine "
                                    "test; write the result record and plots.",
                        epilog="examples:\n  fblin-gym evaluate fblin_gym/Duffing-v0\n"
                               "  fblin-gym evaluate fblin_gym/DuffingIdeal-v0 --agent "
                               "mpc-oracle\n  fblin-gym evaluate fblin_gym/Duffing-v0 --agent "
                               "fl-physics --env kc=1.2e8 --quick\n"
                               "  fblin-gym evaluate fblin_gym/Duffing-v0 --rerun run.rrd")
    common(se, "mpc-ukf", "configuration")
    se.add_argument("--robustness", action="store_true",
                    help="perturbed tasks: score on the task's fixed set of perturbed plants "
                         "(8 drawn + 2 corners; worst case and mean in the record)")
    _add_ray_options(se, "--robustness", "plants")
    se.add_argument("--rerun", metavar="FILE.rrd", help="also log the run to a rerun file "
                                                        "(open it with: rerun FILE.rrd)")
    se.add_argument("--spawn", action="store_true", help="open the rerun viewer afterwards")
    se.add_argument("--rerun-stride", type=int, default=10, metavar="K",
                    help="log every K-th sample of the time series (default 10: the thesis "
                         "protocol is ~32 MB instead of ~340 MB; 1 logs all)")
    se.add_argument("--video", metavar="FILE.mp4",
                    help="also write a video of the agent's sine test (the environment's "
                         "rgb_array frames, real time; needs the viz extra)")
    se.set_defaults(func=cmd_evaluate)

    si = sub.add_parser("identify", formatter_class=_fmt_class,
                        help="identify a PNLSS model (through an env, or from --data)",
                        description="Identify a PNLSS model: BLA → subspace → PNLSS fit, "
                                    "from open-loop multisine data collected through an "
                                    "environment, or from a measured data file (--data).",
                        epilog=textwrap.dedent("""\
                            data files (--data):
                              .npz / .mat  arrays u, y of shape (R, P, N), fs; optional u_val, y_val
                              .csv         columns u, y [, realisation, t, role]; --fs or a t column
                            examples:
                              fblin-gym identify fblin_gym/Duffing-v0
                              fblin-gym identify fblin_gym/Duffing-v0 --quick --basis "y^3,y^5"
                              fblin-gym identify --data run.npz --order 2 --basis "y|y|"
                              fblin-gym identify --data run.npz     # structure from the data
                            """))
    si.add_argument("env_id", nargs="?",
                    help="environment id to collect data through (optional with --data: "
                         "then only its order and basis are used as defaults)")
    si.add_argument("--data", metavar="FILE", help="identify from a measured data file")
    si.add_argument("--fs", type=float, help="sample rate [Hz] of a .csv without a t column")
    si.add_argument("--period", type=int, help="samples per period of a .csv (default: "
                                               "detected from u)")
    si.add_argument("--order", type=int, help="model order (default: the plant's; with "
                                              "--data alone: chosen from the data)")
    si.add_argument("--basis", help="model basis, e.g. 'y^2,y^3', 'y|y|', '3,5,7', "
                                    "'tanh(y/0.001)' (default: the plant's; with --data "
                                    "alone or a user plant: chosen from the data)")
    si.add_argument("--exponents", help="monomial exponents, e.g. 2,3 (shorthand for --basis)")
    si.add_argument("--validation", type=int, metavar="R",
                    help="realisation of --data held out for validation (default: the last)")
    si.add_argument("--env", action="extend", nargs="+", metavar="KEY=VALUE",
                    help="environment overrides, JSON values (e.g. kc=1.2e8)")
    si.add_argument("--out", help="model file to write (.json; default "
                                  "runs/identify/<env>_<hash>/model.json)")
    si.add_argument("--force", action="store_true", help="replace an existing model file")
    si.add_argument("--quick", action="store_true",
                    help="the task's quick identification protocol (a few seconds)")
    si.add_argument("--seed", type=int, default=0, help="seed of the multisine phases and the "
                                                        "noise (default 0)")
    si.add_argument("--plots", metavar="DIR", help="folder for the BLA/validation figures "
                                                   "(default: beside the model file)")
    si.add_argument("--no-plots", action="store_true", help="write the model only")
    si.add_argument("--no-progress", action="store_true", help="no progress bars")
    si.set_defaults(func=cmd_identify)

    sc = sub.add_parser("compile", formatter_class=_fmt_class,
                        help="compile and cache the numba kernels (once, e.g. after install)",
                        description="Compile the compiled kernels of the benchmark tasks and "
                                    "reference agents once and cache them on disk, in "
                                    "parallel worker processes; later runs load them in "
                                    "well under a second.")
    sc.add_argument("--workers", type=int, help="worker processes (default: all cores)")
    sc.add_argument("--no-progress", action="store_true", help="no progress bar")
    sc.set_defaults(func=cmd_compile)

    sl = sub.add_parser("leaderboard", formatter_class=_fmt_class,
                        help="render the leaderboards from result records",
                        description="Render leaderboards/*.md from the result records; with "
                                    "--rerun, first re-evaluate every leaderboard entry "
                                    "(leaderboards/entries.json) into runs/leaderboard/, "
                                    "render the pages there and compare the records with "
                                    "the committed ones; --rerun --update replaces the "
                                    "committed records and pages instead.")
    sl.add_argument("--results",
                    help="folder of the result records (default: leaderboards/results; with "
                         "--rerun and without --update: runs/leaderboard/results)")
    sl.add_argument("--out",
                    help="folder the pages are written to (default: leaderboards; with "
                         "--rerun and without --update: runs/leaderboard)")
    sl.add_argument("--entries", default="leaderboards/entries.json",
                    help="the list of leaderboard entries (default: leaderboards/entries.json)")
    sl.add_argument("--rerun", action="store_true",
                    help="re-evaluate every entry first (thesis protocol, minutes each)")
    sl.add_argument("--update", action="store_true",
                    help="with --rerun: write the records into leaderboards/results and the "
                         "pages into leaderboards/, replacing the committed ones")
    sl.add_argument("--only", metavar="SUBSTRING",
                    help="with --rerun: only entries whose id, agent, label or record name "
                    "(e.g. Duffing-v0__mpc-ukf) contains it; with --sine-traces: only "
                    "records whose name contains it")
    sl.add_argument("--quick", action="store_true", help="with --rerun: quick protocol")
    sl.add_argument("--html", metavar="DIR",
                    help="write the static leaderboard site into DIR instead of the Markdown "
                    "pages: sortable tables, each entry's figures and record, learning curves "
                    "(curves from OUT/curves); open DIR/index.html, no server needed")
    sl.add_argument("--sine-traces", action="store_true",
                    help="make the time trace of each record's sine test (y, y_ref and u over "
                    "its last period, for the --html site) in OUT/traces: only the sine test "
                    "is re-run, from the record's reproduce command, and a trace is written "
                    "only if the re-run reproduces the record's figures; current traces are "
                    "kept (seconds per record)")
    sl.add_argument("--no-progress", action="store_true", help="no progress bars")
    _add_ray_options(sl, "--rerun", "entries")
    sl.set_defaults(func=cmd_leaderboard)

    sw = sub.add_parser(
        "sweep", formatter_class=_fmt_class,
        help="evaluate a grid of envs × agents × env overrides × seeds (Ray, resumable)",
        description=textwrap.fill(
            "Evaluate every cell of a sweep file — env × agent × env_grid point × "
            "seed — with the same evaluation as 'fblin-gym evaluate', one Ray task "
            "per cell (local Ray with all cores, or a cluster with --address), and "
            "write one result record per cell into --out, a summary.csv and a plot "
            "of D_tot over the grid.  The whole file is validated before anything "
            "runs.  Cells already recorded in --out are skipped, so rerunning the "
            "same command resumes an interrupted sweep; a cell that fails is "
            "recorded as <name>.failed.json and the others go on (exit status 1 if "
            "any cell failed).  See docs/sweeps.md.", 98),
        epilog=textwrap.dedent("""\
            sweep file (JSON; YAML too if PyYAML is installed):
              {"protocol": "quick",                        # or "thesis"
               "envs": ["fblin_gym/Duffing-v0"],
               "agents": [{"agent": "fl-physics", "model": null, "config": {}}],
               "env_grid": {"kc": [8e7, 1e8, 1.2e8], "noise_std": [1e-6, 3.8e-6]},
               "seeds": [0]}
            examples:
              fblin-gym sweep docs/examples/sweep_duffing_kc.json --out runs/sweep_kc
              fblin-gym sweep sweep.json --out runs/s --max-parallel 2
              fblin-gym sweep sweep.json --out runs/s --address auto   # after 'ray start --head'
              fblin-gym sweep sweep.json --out runs/s --no-ray         # no Ray: in this process
              fblin-gym sweep sweep.json --out runs/s --shard 0/4      # one of 4 batch jobs
              fblin-gym sweep sweep.json --out runs/s --collect        # summary of the shards
            """))
    sw.add_argument("file", help="sweep file (.json, or .yaml/.yml with PyYAML)")
    sw.add_argument("--out", required=True, metavar="DIR",
                    help="output folder (created; an existing one is resumed: finished cells "
                         "are skipped)")
    sw.add_argument("--address", metavar="ADDR",
                    help="join a running Ray cluster ('auto', or HOST:PORT as printed by "
                         "'ray start --head'); default: start a local Ray with all cores")
    sw.add_argument("--max-parallel", type=int, metavar="N",
                    help="at most N cells at once (default: one per CPU of the Ray cluster)")
    sw.add_argument("--no-ray", action="store_true",
                    help="run the cells one after another in this process (no Ray needed)")
    sw.add_argument("--force", action="store_true",
                    help="evaluate every cell again, replacing the records in --out")
    sw.add_argument("--skip-failed", action="store_true",
                    help="do not retry cells recorded as failed (default: retry them)")
    _add_cluster_options(sw, "on Ray", "cells")
    sw.add_argument("--shard", metavar="I/N",
                    help="without Ray: only the cells whose index is I modulo N (0 <= I < N; "
                         "a Slurm array task); cells are claimed with lock files, so any "
                         "number of drivers can share --out")
    sw.add_argument("--collect", action="store_true",
                    help="run nothing: write summary.csv and the plot from what --out holds")
    sw.add_argument("--no-plots", action="store_true", help="no plot of D_tot over the grid")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar")
    sw.set_defaults(func=cmd_sweep)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``fblin-gym`` console script."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("fblin-gym: interrupted (nothing was written for the unfinished run)",
              file=sys.stderr)
        return 130
    except (UserError, ValueError, TypeError, FileNotFoundError, FileExistsError,
            ModuleNotFoundError, PermissionError) as e:  # user input: one line, no traceback
        if os.environ.get("FBLIN_GYM_DEBUG"):
            raise
        print(f"fblin-gym {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"fblin-gym {args.command}: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
