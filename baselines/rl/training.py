"""The training loop every RL script shares: env, model, callbacks, learn, save, score.

* :func:`train` — one run, from its configuration to the saved artefacts
  (:mod:`baselines.rl.policy`) and the final quick-protocol score.
* :func:`planned_timesteps`, :func:`zero_init_policy` — the steps ``learn`` really takes,
  and the zero-initialised output layer that starts a residual at its base law.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

from fblin_gym.benchmark.runs import (
    CONFIG_FILE,
    MODEL_FILE,
    NORMALISER_FILE,
    PROGRESS_FILE,
    read_run_json,
    write_run_config,
)

from .callbacks import CheckpointCallback, DistortionEvalCallback, ProgressCallback, record_scores
from .checkpoint import (
    current_checkpointing,
    load_checkpoint,
    remove_checkpoint,
    run_config_hash,
)
from .config import ALGOS, RUNS_DIR, CommonArgs, run_name, train_seed
from .observers import ObsNormaliser
from .policy import load_sb3_agent, save_artifacts
from .train_env import make_train_env

__all__ = ["TrainingInterrupted", "planned_timesteps", "train", "zero_init_policy"]


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`train`: the run is saved as ``"status": "interrupted"``.

    Uncaught, it prints its one-line message (no traceback); the process ends as on any
    Ctrl-C (status 130 in a shell).
    """


def _interrupted_hook(exc_type, exc, tb):
    if issubclass(exc_type, TrainingInterrupted):
        import os
        import signal

        print(f"interrupted: {exc}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        signal.signal(signal.SIGINT, signal.SIG_DFL)  # end as an interrupted process does
        os.kill(os.getpid(), signal.SIGINT)
        return
    sys.__excepthook__(exc_type, exc, tb)


def _mark_interrupted(model, venv, evalcb, args, algo, out_dir: Path,
                      resume_step: int | None = None) -> str:
    """Save what an interrupted run has; the line to print.

    ``resume_step``: the step of the checkpoint just written (None: no checkpoint).
    """
    step = int(model.num_timesteps)
    extra = {"status": "interrupted", "timesteps": step, "evaluations": evalcb.history}
    cfg_path = out_dir / CONFIG_FILE
    if args.keep_best and evalcb.best is not None and cfg_path.is_file():
        cfg = read_run_json(cfg_path, "run configuration")  # the best policy so far is saved
        cfg.update(extra, selected=evalcb.best)
        write_run_config(out_dir, cfg)
        kept = f"best policy so far (step {evalcb.best['step']})"
    else:
        save_artifacts(out_dir, model, ObsNormaliser.from_vecnormalize(venv), args, algo,
                       extra={**extra, "selected": {"step": step}})
        kept = f"policy at step {step}"
    then = ("run the same command again to train it (from step 0)" if resume_step is None
            else f"run the same command again to resume it from its checkpoint at step "
                 f"{resume_step}")
    return (f"training stopped at step {step}; {kept} saved in {out_dir} with status "
            f"'interrupted'; {then}")


def _resume(ck, out_dir: Path, log_dir: Path, model, venv, want: str):
    """``(model, checkpoint state or None)``: the run's checkpoint loaded, if it resumes."""
    if ck is None:
        return model, None
    if not ck.resume:
        remove_checkpoint(out_dir)
        return model, None
    loaded, state = load_checkpoint(out_dir, type(model), venv, want)
    if loaded is None:
        if state != "no checkpoint":
            print(f"  not resuming: {state}; training from step 0", flush=True)
        return model, None
    print(f"  resuming from the checkpoint at step {state['step']} "
          f"({len(state['callback']['history'])} validation(s) so far)", flush=True)
    _keep_log(log_dir, state["step"])
    return loaded, state


def _keep_log(log_dir: Path, step: int) -> None:
    """Before a resumed run writes its log: keep the interrupted one beside it."""
    log = Path(log_dir) / PROGRESS_FILE
    if log.is_file():
        os.replace(log, log.with_name(f"{log.stem}.before-{step}{log.suffix}"))


def planned_timesteps(algo: str, args: CommonArgs) -> int:
    """Environment steps ``learn(total_timesteps)`` will really take.

    SB3 stops at the first whole rollout that reaches ``total_timesteps``: PPO (and
    RecurrentPPO) collects
    ``n_steps · n_envs`` steps per rollout, SAC/TD3 ``train_freq · n_envs`` (e.g. 2000 →
    4096 for PPO with ``n_steps=512``, 8 envs).
    """
    per = int(args.n_envs) * (int(args.n_steps) if algo in ("ppo", "rppo") else
                              int(getattr(args, "train_freq", 1)))
    return per * math.ceil(int(args.total_timesteps) / per)


def zero_init_policy(model, algo: str, log_std_init: float | None = None) -> None:
    """Zero the output layer of the policy: the initial deterministic action is exactly 0.

    PPO and RecurrentPPO: the mean layer (``action_net``); SAC: the mean layer ``mu``
    (``tanh(0) = 0``) and, with ``log_std_init``, a state-independent initial log std;
    TD3: the last linear layer of the actor (``tanh(0) = 0``), copied to the target actor.
    In residual mode ``a = 0`` is the base law, so training starts from it.
    """
    import torch

    with torch.no_grad():
        if algo in ("ppo", "rppo"):
            layer = model.policy.action_net
        elif algo == "sac":
            mu = model.actor.mu
            layer = mu if isinstance(mu, torch.nn.Linear) else [
                m for m in mu if isinstance(m, torch.nn.Linear)][-1]  # gSDE: Linear + clip
            if log_std_init is not None:
                ls = model.actor.log_std
                if isinstance(ls, torch.nn.Linear):
                    ls.weight.zero_()
                    ls.bias.fill_(float(log_std_init))
                else:  # gSDE: a parameter
                    ls.fill_(float(log_std_init))
        elif algo == "td3":
            layer = [m for m in model.actor.mu if isinstance(m, torch.nn.Linear)][-1]
        else:
            raise ValueError(f"algorithm must be one of {list(ALGOS)}, got {algo!r}")
        layer.weight.zero_()
        layer.bias.zero_()
        if algo == "td3":
            model.actor_target.load_state_dict(model.actor.state_dict())


def _print_config(args: CommonArgs, algo: str, name: str, out_dir: Path, log_dir: Path,
                  planned: int) -> None:
    """The resolved configuration, once: every field, defaults marked."""
    defaults = type(args)()
    print(f"{algo.upper()} run {name} on {args.env_id}", flush=True)
    for f in dataclasses.fields(args):
        val = getattr(args, f.name)
        mark = "" if val != getattr(defaults, f.name) else "  (default)"
        print(f"  {f.name:18s} = {val!r}{mark}")
    note = "" if planned == int(args.total_timesteps) else (
        f" ({args.total_timesteps} rounded up to whole rollouts)")
    print(f"  steps to run       = {planned}{note}")
    print(f"  artefacts          → {out_dir}/" + ("" if args.out_dir else "  (default)"))
    print(f"  training log       → {log_dir}/{PROGRESS_FILE}"
          + ("" if args.log_dir else "  (default)"), flush=True)


def _print_summary(cfg: dict, out_dir: Path, log_dir: Path) -> None:
    sel, fin = cfg.get("selected") or {}, cfg.get("final_eval_quick")
    print(f"\n== {cfg['run']} done: {cfg['timesteps']} steps in {cfg['train_seconds']:.0f} s "
          f"({cfg['steps_per_second']:.0f} steps/s), wall {cfg['wall_seconds']:.0f} s")
    if sel.get("d_tot") is not None:
        print(f"   selected policy: step {sel.get('step')}, validation D_tot "
              f"{sel['d_tot']:.2f} dB, tracking {sel.get('linear_tracking_error_pct'):.3g} %")
    if fin:
        print(f"   quick protocol: D_tot {fin['d_tot']:.2f} dB, suppression "
              f"{fin.get('suppression_tot', float('nan')):.2f} dB, tracking "
              f"{fin['linear_tracking_error_pct']:.3g} %, lin.-dyn. deviation "
              f"{fin['linear_dynamics_deviation_db']:.2f} dB")
    for f in (MODEL_FILE, NORMALISER_FILE, CONFIG_FILE):
        print(f"   artefact: {out_dir / f}")
    print(f"   log:      {log_dir / PROGRESS_FILE}", flush=True)


def train(algo: str, args: CommonArgs, build_model, on_eval=None, log_std_init=None) -> dict:
    """The loop every script shares: env, model, callbacks, learn, save, final score.

    Parameters
    ----------
    algo : {"ppo", "sac", "td3", "rppo"}
    args : CommonArgs
        (An algorithm's ``Args``.)
    build_model : callable
        ``build_model(venv) -> model``: the script's SB3 constructor call.
    on_eval : callable, optional
        Called with the scores of every validation
        (:class:`baselines.rl.callbacks.DistortionEvalCallback`).
    log_std_init : float, optional
        SAC with ``zero_init``: initial log std of the policy.

    Returns
    -------
    dict
        The ``config.json`` contents written.

    Notes
    -----
    Inside :func:`baselines.rl.checkpoint.checkpointing` the run keeps checkpoints in its
    folder and resumes from one of the same configuration (see that module).
    """
    import torch
    from stable_baselines3.common.logger import configure

    args.validate()
    torch.set_num_threads(int(args.torch_threads))
    name = run_name(algo, args)
    out_dir = Path(args.out_dir) if args.out_dir else RUNS_DIR / name
    log_dir = Path(args.log_dir) if args.log_dir else RUNS_DIR / name
    planned = planned_timesteps(algo, args)
    _print_config(args, algo, name, out_dir, log_dir, planned)
    t0 = time.perf_counter()
    ck = current_checkpointing()
    want = run_config_hash(algo, dataclasses.asdict(args))
    venv = make_train_env(args)
    model = build_model(venv)
    if args.zero_init:
        zero_init_policy(model, algo, log_std_init)
    model, resumed = _resume(ck, out_dir, log_dir, model, venv, want)
    before = resumed["seconds"] if resumed else 0.0
    # SB3 reseeds the environments with the model seed; put the training episodes back
    # on their own seeds (disjoint from the evaluation seeds).
    venv.seed(train_seed(args))
    logger = configure(str(log_dir), ["csv"] + (["stdout"] if args.verbose else []))
    model.set_logger(logger)
    evalcb = DistortionEvalCallback(args, venv, out_dir, algo, on_eval=on_eval)
    if resumed:
        evalcb.load_state_dict(resumed["callback"])
    callbacks = [evalcb] + ([ProgressCallback(name, planned)] if args.progress else [])
    ckcb = None
    if ck is not None:
        ckcb = CheckpointCallback(out_dir, venv, evalcb, ck.every, want, algo,
                                  lambda: before + time.perf_counter() - t0)
        callbacks.append(ckcb)
    # closed however this ends (a pruned trial, Ctrl-C): progress.csv is never left open
    with contextlib.closing(venv), contextlib.closing(logger):
        try:
            # resumed: SB3 adds the steps already taken, so this reaches the same total
            model.learn(total_timesteps=int(args.total_timesteps) - int(model.num_timesteps),
                        callback=callbacks, reset_num_timesteps=resumed is None)
        except KeyboardInterrupt:
            for cb in callbacks:  # close the progress bar before the message
                if getattr(cb, "pbar", None) is not None:
                    cb.pbar.close()
            saved = ckcb.save_now() if ckcb is not None else None
            msg = _mark_interrupted(model, venv, evalcb, args, algo, out_dir,
                                    saved[0] if saved else resumed and resumed["step"])
            if sys.excepthook is sys.__excepthook__:
                sys.excepthook = _interrupted_hook
            raise TrainingInterrupted(msg) from None
        train_seconds = before + time.perf_counter() - t0
        last = None
        if args.eval_freq > 0:
            hist = evalcb.history
            done_now = hist and hist[-1]["step"] == int(model.num_timesteps)
            last = hist[-1] if done_now else evalcb.evaluate_now()
        norm_last = ObsNormaliser.from_vecnormalize(venv)
        if not (args.keep_best and evalcb.best is not None and evalcb.best is not last):
            save_artifacts(out_dir, model, norm_last, args, algo)  # the last policy
            selected = last if last is not None else {"step": int(model.num_timesteps)}
        else:
            selected = evalcb.best
        final = None
        if args.final_eval:
            from fblin_gym.benchmark.protocol import evaluate

            ev = evaluate(lambda spec, n: load_sb3_agent(out_dir / MODEL_FILE, spec, n),
                          args.env_id, "quick")
            final = record_scores(ev.record)
        extra = {"status": "done", "run": name, "timesteps": int(model.num_timesteps),
                 "selected": selected, "evaluations": evalcb.history,
                 "final_eval_quick": final, "train_seconds": train_seconds,
                 "wall_seconds": before + time.perf_counter() - t0,
                 "steps_per_second": int(model.num_timesteps) / train_seconds}
        # rewrite the config of the selected policy (its files are already in place)
        cfg = read_run_json(out_dir / CONFIG_FILE, "run configuration")
        cfg.update(extra)
        write_run_config(out_dir, cfg)
        if ck is not None:
            remove_checkpoint(out_dir)  # the run is done: nothing to resume
    _print_summary(cfg, out_dir, log_dir)
    return cfg
