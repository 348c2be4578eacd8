"""Callbacks of a training run: validation with the benchmark's protocol, progress bar.

* :class:`DistortionEvalCallback` — periodic validation of the policy being trained with
  the benchmark's own protocol (worst case over validation plants on a perturbed task),
  keeping the best rankable policy.
* :class:`ProgressCallback` — a tqdm progress bar counting environment steps.
* :class:`CheckpointCallback` — the run's checkpoints (:mod:`baselines.rl.checkpoint`).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from fblin_gym.envs import env_spec

from .config import CommonArgs
from .observers import ObsNormaliser, build_observer
from .policy import SB3Agent, save_artifacts
from .train_env import make_base_factory

__all__ = ["VALIDATION_SEED", "CheckpointCallback", "DistortionEvalCallback", "ProgressCallback",
           "agent_factory", "record_scores", "validation_plants"]

# Periodic validation draws its phases (and a perturbed task's plants) from its own seeds.
VALIDATION_SEED = 5_000


class ProgressCallback(BaseCallback):
    """tqdm progress bar of environment steps (SB3's own needs ``rich``).

    Its total is what ``learn`` will really run
    (:func:`baselines.rl.training.planned_timesteps`), and it advances by the model's step
    counter, so it ends at exactly the steps taken.
    """

    def __init__(self, desc: str = "train", total: int | None = None):
        super().__init__()
        self.desc = desc
        self.total = total
        self.pbar = None
        self._last = 0

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm

        self._last = int(self.model.num_timesteps)
        total = self.total if self.total is not None else self.locals["total_timesteps"]
        self.pbar = tqdm(total=int(total) - self._last, desc=self.desc, unit="step",
                         mininterval=2.0, smoothing=0.05)

    def _on_step(self) -> bool:
        now = int(self.model.num_timesteps)
        self.pbar.update(now - self._last)
        self._last = now
        return True

    def _on_training_end(self) -> None:
        self.pbar.close()


def record_scores(record: dict) -> dict:
    """The validation figures of an evaluation record (``D_tot`` inf if it terminated)."""
    m = record["metrics"]
    s = (record.get("summary") or {}).get("scoring")
    if s is None:  # the episode left the safe range before a distortion analysis
        return {"d_tot": math.inf, "d_odd": None, "d_even": None,
                "linear_dynamics_deviation_db": None,
                "linear_tracking_error_pct": m["linear_tracking_error_pct"],
                "effort_rms_ratio": m["effort_rms_ratio"], "terminated": True}
    out = {"d_tot": s["d_tot"], "d_odd": s["d_odd"], "d_even": s["d_even"],
           "linear_dynamics_deviation_db": s["linear_dynamics_deviation_db"],
           "linear_tracking_error_pct": m["linear_tracking_error_pct"],
           "effort_rms_ratio": m["effort_rms_ratio"], "clipped_pct": m["clipped_pct"],
           "terminated": m["terminated"]}
    if "suppression_tot" in s:
        out.update(suppression_tot=s["suppression_tot"], suppression_odd=s["suppression_odd"],
                   suppression_even=s["suppression_even"],
                   open_loop_d_tot=s["open_loop"]["d_tot"])
    if "sine" in record:
        out["sine_tracking_error_pct"] = record["sine"]["tracking_error_pct"]
    return out


def validation_plants(spec, n: int) -> list[dict]:
    """Perturbed tasks: ``n`` plants drawn from :data:`VALIDATION_SEED` (not the test set's)."""
    rng = np.random.default_rng(VALIDATION_SEED)
    return [spec.perturbation.draw(spec.plant_params, rng) for _ in range(int(n))]


def agent_factory(model, normaliser: ObsNormaliser, args: CommonArgs, name: str = "sb3"):
    """``factory(spec, n_envs)`` of :class:`SB3Agent` for a policy being trained.

    The base law and the observer are built for each rollout from the spec of the
    environment it runs on, exactly as :func:`baselines.rl.policy.load_sb3_agent` rebuilds
    them.
    """
    base = make_base_factory(args.base_spec())
    obs_cfg = args.observer_spec()

    def factory(spec, n):
        return SB3Agent(model, normaliser, args.action_mode, args.action_scale,
                        spec.observation_layout, n, name=name,
                        base=base(spec, n) if base is not None else None,
                        observer=build_observer(obs_cfg, spec, n))

    return factory


class DistortionEvalCallback(BaseCallback):
    """Every ``eval_freq`` steps, score the current policy with the benchmark protocol.

    Validation: the ``"quick"`` protocol reduced to ``eval_realisations`` realisations × 3
    periods of ``eval_points`` outer samples (default: the quick protocol's period), seeds
    ``VALIDATION_SEED + j`` (no open loop, no sine), with the base law and observer rebuilt
    as at evaluation.  On a perturbed task it runs on each of ``eval_plants`` plants drawn
    from the validation seed
    (:func:`validation_plants`), and the validation figures are the worst case over them.
    With ``eval_at_start`` the untrained policy is validated first (step 0).  Logs
    ``eval/d_tot`` and ``eval/linear_tracking_error_pct``; with ``save_dir`` set, saves the
    policy whenever ``D_tot`` improves (atomically).

    Parameters
    ----------
    args : CommonArgs
    vecnorm : VecNormalize
        The training environment (its current statistics are used).
    save_dir : Path or None
    algo : str
    on_eval : callable, optional
        ``on_eval(scores)`` after every validation (e.g. an Optuna trial's report/prune).
    """

    def __init__(self, args: CommonArgs, vecnorm, save_dir: Path | None, algo: str,
                 on_eval=None):
        super().__init__()
        self.args = args
        self.vecnorm = vecnorm
        self.save_dir = save_dir
        self.algo = algo
        self.on_eval = on_eval
        spec = env_spec(args.env_id)
        points = ({"n_points": int(args.eval_points)} if args.eval_points else {})
        self.protocol = spec.protocol(
            "quick", n_realisations=int(args.eval_realisations), n_periods=3,
            seed=VALIDATION_SEED, **points)
        self.plants = (validation_plants(spec, args.eval_plants)
                       if spec.perturbation is not None else [None])
        self.history: list[dict] = []
        self.best: dict | None = None
        self.dev_ref: float | None = None  # deviation of the step-0 policy (perturbed tasks)
        self._next = int(args.eval_freq)
        self._t0 = time.perf_counter()

    def _on_training_start(self) -> None:
        self._t0 = time.perf_counter()
        if self.args.eval_at_start and self.args.eval_freq > 0 and not self.history:
            self.evaluate_now()  # (a resumed run has its step-0 validation already)

    def state_dict(self) -> dict:
        """The validations so far, the best one and the next step due (JSON-ready)."""
        best = next((i for i, sc in enumerate(self.history) if sc is self.best), None)
        return {"history": self.history, "best_index": best, "dev_ref": self.dev_ref,
                "next": int(self._next)}

    def load_state_dict(self, state: dict) -> None:
        """Continue from :meth:`state_dict` (a resumed run)."""
        self.history = list(state["history"])
        i = state["best_index"]
        self.best = self.history[i] if i is not None else None
        self.dev_ref = state["dev_ref"]
        self._next = int(state["next"])

    def evaluate_now(self) -> dict:
        """Validate the current policy; returns the scores (and saves if best)."""
        from fblin_gym.benchmark.protocol import evaluate

        norm = ObsNormaliser.from_vecnormalize(self.vecnorm)
        t0 = time.perf_counter()
        factory = agent_factory(self.model, norm, self.args)
        per = []
        for params in self.plants:
            opts = {"plant_params": params} if params is not None else None
            ev = evaluate(factory, self.args.env_id, self.protocol, open_loop=False,
                          sine=False, reset_options=opts)
            per.append(record_scores(ev.record))
        if len(per) == 1:
            sc = dict(per[0])
        else:  # worst case over the validation plants
            sc = {"d_tot": max(p["d_tot"] for p in per),
                  "linear_tracking_error_pct": max(p["linear_tracking_error_pct"] or math.inf
                                                   for p in per),
                  "linear_dynamics_deviation_db": max(
                      (p["linear_dynamics_deviation_db"] for p in per
                       if p["linear_dynamics_deviation_db"] is not None), default=None),
                  "effort_rms_ratio": max(p["effort_rms_ratio"] or 0.0 for p in per),
                  "clipped_pct": max(p.get("clipped_pct") or 0.0 for p in per),
                  "terminated": any(p["terminated"] for p in per),
                  "plants_d_tot": [p["d_tot"] for p in per]}
        sc = {"step": int(self.model.num_timesteps), **sc,
              "seconds": time.perf_counter() - t0,
              "wall_seconds": time.perf_counter() - self._t0}
        if not self.history and sc["step"] == 0:
            self.dev_ref = sc.get("linear_dynamics_deviation_db")
        self.history.append(sc)
        self.logger.record("eval/d_tot", sc["d_tot"])
        self.logger.record("eval/linear_tracking_error_pct", sc["linear_tracking_error_pct"])
        ok = self.rankable(sc)
        sc["rankable"] = ok
        if ok and (self.best is None or sc["d_tot"] < self.best["d_tot"]):
            self.best = sc
            if self.save_dir is not None and self.args.keep_best:
                save_artifacts(self.save_dir, self.model, norm, self.args, self.algo,
                               extra={"selected": sc, "status": "training"})
        self._print(sc, ok)
        if self.on_eval is not None:
            self.on_eval(sc)
        return sc

    def _print(self, sc: dict, ok: bool) -> None:
        """One line per validation, as it happens (above a progress bar, if any)."""
        from tqdm.auto import tqdm

        dev = sc.get("linear_dynamics_deviation_db")
        best = (f"best {self.best['d_tot']:.2f} dB at step {self.best['step']}"
                if self.best is not None else "no rankable policy yet")
        tqdm.write(f"[eval] step {sc['step']}: D_tot {sc['d_tot']:.2f} dB ({best}), tracking "
                   f"{sc['linear_tracking_error_pct']:.3g} %, lin.-dyn. deviation "
                   f"{'n/a' if dev is None else format(dev, '.2f')} dB"
                   f"{'' if ok else ' (not rankable: not kept)'} ({sc['seconds']:.1f} s)")
        sys.stdout.flush()

    def rankable(self, sc: dict) -> bool:
        """Whether a validated policy keeps the leaderboard's ranking rules.

        Finite ``D_tot``, no episode left the safe range, effort ratio and clipping within
        the limits and a linear-dynamics deviation within
        :data:`fblin_gym.benchmark.leaderboard.LINEAR_DYNAMICS_TOLERANCE_DB`.  Perturbed
        tasks are scored against each drawn plant's own linear part, which an agent told
        only the nominal plant cannot meet within 3 dB (its base law does not either): there
        the bound is the larger of that tolerance and the worst-case deviation of the
        step-0 policy (the base law of a zero-initialised residual), so a policy is never
        kept for a lower ``D_tot`` bought by changing the linear dynamics more than its base
        law does.  Only such policies are kept as the best.
        """
        from fblin_gym.benchmark.leaderboard import (
            LINEAR_DYNAMICS_TOLERANCE_DB,
            MAX_CLIPPED_PCT,
            MAX_EFFORT_RATIO,
        )

        if not math.isfinite(sc["d_tot"]) or sc["terminated"]:
            return False
        if (sc.get("effort_rms_ratio") or 0.0) > MAX_EFFORT_RATIO:
            return False
        if (sc.get("clipped_pct") or 0.0) > MAX_CLIPPED_PCT:
            return False
        dev = sc.get("linear_dynamics_deviation_db")
        if dev is None:
            return True
        bound = LINEAR_DYNAMICS_TOLERANCE_DB
        if self.plants != [None]:
            if self.dev_ref is None:
                return True
            bound = max(bound, self.dev_ref)
        return dev <= bound

    def _on_step(self) -> bool:
        every = int(self.args.eval_freq)
        if every > 0 and self.model.num_timesteps >= self._next:
            self._next = every * (int(self.model.num_timesteps) // every + 1)
            self.evaluate_now()
        return True


class CheckpointCallback(BaseCallback):
    """Write a checkpoint at the start of a rollout once ``every`` steps have passed.

    Parameters
    ----------
    run_dir : Path
    venv : VecNormalize
        The training environment (its statistics are saved).
    evalcb : DistortionEvalCallback
        Its validation history and best-so-far are saved.
    every : int
        Steps between checkpoints (0: none; :meth:`save_now` still writes one).
    want_hash : str
        The run's configuration hash
        (:func:`baselines.rl.checkpoint.run_config_hash`).
    algo : str
    seconds : callable
        ``seconds()``: training time so far.
    """

    def __init__(self, run_dir: Path, venv, evalcb, every: int, want_hash: str, algo: str,
                 seconds):
        super().__init__()
        self.run_dir, self.venv, self.evalcb = Path(run_dir), venv, evalcb
        self.every, self.want_hash, self.algo, self.seconds = int(every), want_hash, algo, \
            seconds
        self.last_saved: int | None = None
        self.rollout_start = 0

    def _on_training_start(self) -> None:
        self.rollout_start = self.last_saved = int(self.model.num_timesteps)

    def _on_rollout_start(self) -> None:
        self.rollout_start = step = int(self.model.num_timesteps)
        if self.every > 0 and step - self.last_saved >= self.every:
            self.save_now(step)

    def _on_step(self) -> bool:
        return True

    def save_now(self, step: int | None = None) -> tuple[int, Path] | None:
        """Write a checkpoint now; ``(step, folder)`` (None before training started).

        Default step: on-policy algorithms (PPO, RecurrentPPO) the start of the rollout in
        progress (its steps are collected again on resume), off-policy ones the steps
        taken (they are all in the replay buffer).
        """
        if self.last_saved is None:  # not started: the last checkpoint stays as it was
            return None
        if step is None:
            step = (self.rollout_start if getattr(self.model, "replay_buffer", None) is None
                    else int(self.model.num_timesteps))
        from .checkpoint import save_checkpoint

        path = save_checkpoint(self.run_dir, self.model, self.venv, self.evalcb.state_dict(),
                               step, self.want_hash, self.algo, self.seconds())
        self.last_saved = step
        return step, path
