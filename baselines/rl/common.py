"""Shared machinery of the RL training scripts and the ``sb3`` agent.

* :class:`CommonArgs` — the configuration fields every algorithm shares (documented;
  :func:`parse_args` builds an argparse parser from any such dataclass).
* :func:`make_train_env` — the training environments under :class:`VecNormalize`: the
  native batched adapter :class:`baselines.rl.vec_env.LureSB3VecEnv` (default) or SB3's
  ``DummyVecEnv`` of ``gym.make`` environments, with the action law (absolute, residual on
  ``v`` or residual on a base agent) and the observer of :mod:`fblin_gym.envs.wrappers`.
* :func:`make_base_factory`, :func:`build_observer` — the base law and the observer of a
  run, rebuilt from their names and configuration (never from pickles) for the spec of
  the environment they act on.
* :class:`ObsNormaliser` — the frozen observation statistics of a ``VecNormalize``,
  stored as JSON beside the model (no pickle).
* :class:`SB3Agent` / :func:`make_sb3` — a trained policy behind the batched
  ``predict`` protocol of :mod:`fblin_gym.benchmark.agents`, in plant units.
* :class:`DistortionEvalCallback`, :class:`ProgressCallback` — periodic validation with
  the benchmark's own protocol, and a tqdm progress bar counting environment steps.
* :func:`save_artifacts`, :func:`train` — atomic saving and the loop the scripts share.

Artefacts of one run, in ``runs/rl/{run}/`` by default (``--out-dir
baselines/trained/{run}`` to commit one)::

    model.zip           SB3 model (algorithm, policy weights)
    vecnormalize.json   observation statistics (ObsNormaliser.to_dict)
    config.json         Args, action mapping, base law, observer, versions, wall time,
                        validations (the learning curve)
    progress.csv        SB3's training log (in the log folder, default the run folder)
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import re
import time
import typing
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

import fblin_gym.envs  # noqa: F401  (registers the environments)
from fblin_gym._validate import as_float
from fblin_gym.agents import config_tags
from fblin_gym.envs import env_spec
from fblin_gym.envs.wrappers import (
    ACTION_MODES,
    MeasurementHistory,
    ObserverObservation,
    ResidualLaw,
    StackedObservers,
    TrueStateErrors,
    UKFObserver,
    action_law,
    wrap_action,
)

__all__ = ["ALGOS", "OBSERVERS", "RUNS_DIR", "TRAINED_DIR", "CommonArgs",
           "DistortionEvalCallback", "ObsNormaliser", "ProgressCallback", "SB3Agent",
           "build_observer", "load_sb3_agent", "make_base_factory", "make_sb3",
           "make_train_env", "parse_args", "planned_timesteps", "run_name", "save_artifacts",
           "train", "zero_init_policy"]

REPO_ROOT = Path(__file__).resolve().parents[2]
TRAINED_DIR = REPO_ROOT / "baselines" / "trained"
RUNS_DIR = Path("runs") / "rl"
"""Default artefact and log folder of a run: ``runs/rl/{run}`` (relative to the cwd)."""
ALGOS = ("ppo", "sac", "td3")
FORMAT = "fblin_gym.sb3/2"
"""config.json format; version 2 adds ``base`` and ``observer`` (version 1 still loads)."""
FORMATS = ("fblin_gym.sb3/1", FORMAT)
OBSERVERS = ("", "ukf", "ukf-err", "err", "history", "ukf+history", "ukf-err+history",
             "err+history")
VEC_ENVS = ("native", "dummy")
# Training episodes draw their phases from seeds far from the evaluation seeds
# (protocol seed 0 → sub-environments 0, 1, …; periodic validation VALIDATION_SEED …).
TRAIN_SEED_OFFSET = 100_000
VALIDATION_SEED = 5_000


def _help(text: str, default, **kw):
    """A dataclass field with an argparse help text."""
    return field(default=default, metadata={"help": text}, **kw)


@dataclass
class CommonArgs:
    """Configuration shared by the PPO, SAC and TD3 scripts (see ``docs/rl.md``)."""

    env_id: str = _help("environment id (fblin_gym/Duffing-v0 or fblin_gym/DuffingIdeal-v0)",
                        "fblin_gym/Duffing-v0")
    seed: int = _help("seed of torch, numpy and the training episodes", 0)
    tag: str = _help("name tag of the run, after the algorithm in its folder name "
                     "('tuned' → td3-tuned_res-…; '' → none): keeps runs of another "
                     "configuration of the same algorithm, base law and env apart", "")
    total_timesteps: int = _help("environment steps (agent samples) to train", 200_000)
    action_mode: str = _help("'residual' (u = v + scale·a) or 'absolute' (u = scale·a)",
                             "residual")
    action_scale: float = _help("plant input [N] per unit action", 0.2)
    n_points: int = _help("outer samples per multisine period of a training episode "
                          "(1000 → 10 s, 10 000 agent steps)", 1000)
    n_periods: int = _help("multisine periods per training episode", 1)
    rms: float = _help("multisine RMS of the training task [N] (0: environment default)", 0.0)
    n_envs: int = _help("parallel training environments (sub-environments of the vector "
                        "env)", 1)
    vec_env: str = _help("'native' (one compiled call per batch step, baselines/rl/vec_env.py) "
                         "or 'dummy' (SB3's DummyVecEnv of single envs)", "native")
    base_agent: str = _help("residual mode: registered agent of the base law u_base "
                            "(fl-physics, fl-physics-ukf, mpc-ukf, …); '' → u_base = v",
                            "")
    base_model: str = _help("model file of the base agent ('' → the agent's default)", "")
    base_config: str = _help("JSON object of the base agent's configuration ('' → {})", "")
    observer: str = _help("observer features appended to the observation: '', 'ukf' "
                          "(UKF state and output), 'ukf-err' (also the tracking errors "
                          "y_ref - ŷ and their slope), 'err' (those errors from the true "
                          "state: Ideal tasks), 'history' (past measurements and inputs), "
                          "or '+' combinations (ukf+history, ukf-err+history, err+history)",
                          "")
    observer_model: str = _help("UKF model: 'exact-zoh' (nominal plant, physical "
                                "coordinates), 'task' (the task's identified model) or a "
                                "model file", "exact-zoh")
    history: int = _help("samples of measurement/input history ('history' observer)", 10)
    zero_init: bool = _help("zero the policy's output layer: the initial deterministic "
                            "action is a = 0 (the base law)", True)
    gamma: float = _help("discount factor (also used by the reward normalisation)", 0.99)
    learning_rate: float = _help("Adam learning rate", 3e-4)
    net_arch: list = field(default_factory=lambda: [64, 64], metadata={
        "help": "hidden layer sizes of the policy and value networks"})
    norm_reward: bool = _help("normalise rewards with VecNormalize (observations always)",
                              True)
    eval_freq: int = _help("environment steps between validations (0: none)", 50_000)
    eval_points: int = _help("outer samples per period of the validation multisine "
                             "(eval_realisations × 3 periods; 0 → the quick protocol's)", 0)
    eval_realisations: int = _help("realisations of a validation (one per sub-env)", 2)
    eval_plants: int = _help("perturbed tasks: validation plants drawn from the validation "
                             "seed (the validation D_tot is their worst case)", 4)
    eval_at_start: bool = _help("also validate before training (step 0: for a zero-"
                                "initialised residual, the base law itself)", True)
    keep_best: bool = _help("save the policy with the best validation D_tot (else the last)",
                            True)
    torch_threads: int = _help("torch.set_num_threads (1: 2 threads ran 10× slower here)", 1)
    progress: bool = _help("show a progress bar", True)
    final_eval: bool = _help("score the saved policy with the quick protocol at the end",
                             True)
    out_dir: str = _help("artefact folder ('' → runs/rl/{run name}; pass "
                         "baselines/trained/{run name} to commit a run)", "")
    log_dir: str = _help("SB3 csv log folder ('' → runs/rl/{run name})", "")
    verbose: int = _help("SB3 verbosity", 0)

    def base_spec(self) -> dict | None:
        """The base law as stored in ``config.json``: ``{agent, model, config}`` or None."""
        if not self.base_agent:
            return None
        try:
            cfg = (dict(self.base_config) if isinstance(self.base_config, dict)
                   else json.loads(self.base_config) if self.base_config else {})
        except json.JSONDecodeError as exc:
            raise ValueError(f"base_config must be a JSON object: {exc}") from None
        if not isinstance(cfg, dict):
            raise ValueError(f"base_config must be a JSON object, got {self.base_config!r}")
        return {"agent": self.base_agent, "model": self.base_model or None, "config": cfg}

    def observer_spec(self) -> dict | None:
        """The observer as stored in ``config.json``, or None."""
        if not self.observer:
            return None
        return {"kind": self.observer, "model": self.observer_model,
                "history": int(self.history)}

    def env_kwargs(self) -> dict:
        """``gym.make`` keyword arguments of the training task."""
        kw = {"n_points": int(self.n_points), "n_periods": int(self.n_periods)}
        if self.rms > 0:
            kw["rms"] = float(self.rms)
        return kw

    def validate(self) -> None:
        """Raise ValueError for out-of-range fields."""
        spec = env_spec(self.env_id)
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, "
                             f"got {self.action_mode!r}")
        if not 0 < self.action_scale <= spec.u_max:
            raise ValueError(f"action_scale must be in (0, {spec.u_max}], got "
                             f"{self.action_scale}")
        for name in ("total_timesteps", "n_points", "n_periods", "n_envs", "torch_threads",
                     "history", "eval_realisations", "eval_plants"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.tag and not re.fullmatch(r"[a-z0-9][a-z0-9.-]*", self.tag):
            raise ValueError(f"tag must be lower-case letters, digits, '.' and '-' (a "
                             f"folder-name part), got {self.tag!r}")
        if self.vec_env not in VEC_ENVS:
            raise ValueError(f"vec_env must be one of {VEC_ENVS}, got {self.vec_env!r}")
        if self.observer not in OBSERVERS:
            raise ValueError(f"observer must be one of {OBSERVERS}, got {self.observer!r}")
        if self.base_agent and self.action_mode != "residual":
            raise ValueError("base_agent applies only to action_mode='residual'")
        if (self.base_model or self.base_config) and not self.base_agent:
            raise ValueError("base_model/base_config need base_agent")
        self.base_spec()  # validates base_config
        if not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if self.eval_freq < 0 or self.eval_points < 0:
            raise ValueError(f"eval_freq and eval_points must be >= 0, got {self.eval_freq}, "
                             f"{self.eval_points}")


def _parse_bool(text: str) -> bool:
    low = text.strip().lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def _parse_ints(text: str) -> list[int]:
    try:
        return [int(x) for x in text.replace("[", "").replace("]", "").split(",") if x.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") \
            from exc


def parse_args(cls, argv: list[str] | None = None):
    """Build ``cls`` (a dataclass of documented fields) from the command line.

    ``--config FILE`` loads a JSON object of field values first (e.g. the ``args`` of a
    committed ``baselines/configs/rl_*.json``); explicit options override it.

    Parameters
    ----------
    cls : type
        Dataclass whose fields carry ``metadata["help"]``.
    argv : list of str, optional
        Arguments (default: ``sys.argv[1:]``).
    """
    hints = typing.get_type_hints(cls)
    parser = argparse.ArgumentParser(description=(cls.__doc__ or "").strip(),
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--config", help="JSON file of field values (CLI options override)")
    for f in dataclasses.fields(cls):
        typ = hints[f.name]
        conv = {bool: _parse_bool, list: _parse_ints}.get(typ, typ)
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        parser.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, type=conv,
                            default=None, help=f"{f.metadata.get('help', '')} "
                                               f"(default: {default})")
    ns = parser.parse_args(argv)
    values: dict = {}
    if ns.config:
        values.update(_load_config_args(ns.config, cls))
    values.update({k: v for k, v in vars(ns).items() if k != "config" and v is not None})
    args = cls(**values)
    args.validate()
    return args


def _load_config_args(path: str, cls) -> dict:
    data = json.loads(Path(path).read_text())
    data = data.get("args", data)
    names = {f.name for f in dataclasses.fields(cls)}
    bad = set(data) - names
    if bad:
        raise ValueError(f"{path}: unknown field(s) {sorted(bad)} for {cls.__name__}")
    return data


def env_short(env_id: str) -> str:
    """``fblin_gym/DuffingIdeal-v0`` → ``duffingideal``."""
    return env_id.split("/")[-1].split("-")[0].lower()


def run_name(algo: str, args: CommonArgs) -> str:
    """``{algo}[-{tag}][_abs|_res-{base}[-{config}]][_obs-{observer}]_{env}_s{seed}``.

    A base agent's configuration is part of the name (``res-fl-physics-kc0.8-kq0.8``), so
    runs on differently configured base laws never share a directory.

    Runs of the original configuration (residual on ``v``, no observer) keep the name
    ``{algo}_{env}_s{seed}``.
    """
    parts = [f"{algo}-{args.tag}" if args.tag else algo]
    if args.action_mode == "absolute":
        parts.append("abs")
    elif args.base_agent:
        cfg = args.base_spec()["config"]
        parts.append("-".join([f"res-{args.base_agent}", *config_tags(cfg)]))
    if args.observer:
        parts.append(f"obs-{args.observer.replace('+', '-')}")
    return "_".join([*parts, env_short(args.env_id), f"s{args.seed}"])


# -- base law and observer (rebuilt from names and configuration) -------------------------


def _resolve_file(path: str | None, *roots: Path) -> str | None:
    """A relative model path, resolved against the first root that holds it."""
    if not path:
        return None
    p = Path(path)
    if p.is_absolute():
        return str(p)
    for root in roots:
        if (root / p).is_file():
            return str(root / p)
    return str(p)


def make_base_factory(base: dict | None, roots: tuple[Path, ...] = ()):
    """``factory(spec, n_envs)`` of the base agent described by ``base`` (or None).

    ``base`` is ``{"agent": name, "model": file or None, "config": {...}}``: a registered
    agent (:mod:`fblin_gym.agents`), built by :func:`fblin_gym.agents.make_agent` for the
    spec of the environment it acts on.  Relative model paths are looked up in ``roots``,
    then the repository, then the current directory.
    """
    if not base:
        return None
    from fblin_gym.agents import make_agent

    if not isinstance(base, dict) or not isinstance(base.get("agent"), str):
        raise ValueError(f"base must be an object with an agent name, got {base!r}")
    cfg = base.get("config") or {}
    if not isinstance(cfg, dict):
        raise ValueError(f"base config must be an object, got {cfg!r}")
    name = base["agent"]
    if name == "sb3":
        raise ValueError("the base law cannot itself be an sb3 policy")
    model = _resolve_file(base.get("model"), *roots, REPO_ROOT)

    def factory(spec, n_envs):
        return make_agent(name, spec, n_envs, model=model, **cfg)

    factory.__name__ = f"base_{name}"
    return factory


def _observer_ukf(spec, n_envs: int, model: str):
    """The UKF of the ``ukf`` observer: the fl-physics-ukf filter (or the task's model)."""
    from baselines.fl_agents import assumed_plant, zoh_model
    from baselines.mpc_ukf import load_model_arg, observer_noise
    from fblin_gym.control import UKF, ukf_noise

    if model == "exact-zoh":
        m = zoh_model(assumed_plant(spec), spec.dt,
                      {"source": "exact ZOH of the assumed plant", "env_id": spec.env_id})
    elif model == "task":
        m = load_model_arg(None, spec)
    else:
        m = load_model_arg(_resolve_file(model, REPO_ROOT), spec)
    sigma = observer_noise(spec)
    if sigma <= 0:
        raise ValueError(f"observer 'ukf': {spec.env_id} is noiseless (the UKF needs σ > 0); "
                         "an Ideal task observes the true state already")
    if spec.tuning is None:
        raise ValueError(f"observer 'ukf': {spec.env_id} has no baseline tuning (q_ratio)")
    Q, R = ukf_noise(m.order, sigma, spec.tuning.q_ratio)
    return UKF(m, Q, R)


def build_observer(obs: dict | None, spec, n_envs: int):
    """The observer described by ``obs`` (``config.json["observer"]``) for ``n_envs`` rows.

    ``{"kind": "ukf" | "ukf-err" | "history" | "ukf+history" | "ukf-err+history", "model":
    "exact-zoh" | "task" | file, "history": samples}``.  ``ukf``:
    :class:`~fblin_gym.envs.wrappers.UKFObserver` on the filter of ``fl-physics-ukf``
    (exact ZOH of the nominal plant, σ of the task, the task's ``q_ratio``;
    ``model="task"``: the task's identified model, as ``mpc-ukf``); ``ukf-err``: the same
    with the tracking-error features (``reference=True``); ``err``: the same errors from
    the true state of an Ideal task (:class:`~fblin_gym.envs.wrappers.TrueStateErrors`,
    exact ZOH model of the plant); ``history``:
    :class:`~fblin_gym.envs.wrappers.MeasurementHistory`.
    """
    if not obs:
        return None
    if not isinstance(obs, dict):
        raise ValueError(f"observer must be an object, got {obs!r}")
    kind = obs.get("kind")
    if kind not in OBSERVERS[1:]:
        raise ValueError(f"observer kind must be one of {OBSERVERS[1:]}, got {kind!r}")
    lay = spec.observation_layout
    parts = []
    kinds = kind.split("+")
    if "ukf" in kinds or "ukf-err" in kinds:
        ukf = _observer_ukf(spec, n_envs, str(obs.get("model", "exact-zoh")))
        parts.append(UKFObserver(ukf, lay, n_envs, reference="ukf-err" in kinds))
    if "err" in kinds:  # the true state of an Ideal task, exact ZOH model of the plant
        from baselines.fl_agents import assumed_plant, zoh_model

        m = zoh_model(assumed_plant(spec), spec.dt)
        parts.append(TrueStateErrors(lay, n_envs, m.A, m.C, spec.dt))
    if "history" in kinds:
        parts.append(MeasurementHistory(lay, n_envs, int(obs.get("history", 10))))
    return parts[0] if len(parts) == 1 else StackedObservers(parts)


def observer_factory(obs: dict | None):
    """``factory(spec, n_envs)`` of :func:`build_observer` (None without an observer)."""
    if not obs:
        return None
    return lambda spec, n_envs: build_observer(obs, spec, n_envs)


# -- environments -------------------------------------------------------------------


def make_train_env(args: CommonArgs):
    """Training environments under :class:`VecNormalize`.

    ``args.vec_env="native"``: :class:`baselines.rl.vec_env.LureSB3VecEnv` (one compiled
    step, one base-law call and one observer call per batch step); ``"dummy"``:
    ``DummyVecEnv([Monitor(ObserverObservation(action wrapper(gym.make(…))))] × n_envs)``.
    Both give the same trajectories.  Sub-environment ``j`` draws its episodes from seed
    ``TRAIN_SEED_OFFSET + 1000·args.seed + j`` (disjoint from the evaluation seeds).

    Returns
    -------
    stable_baselines3.common.vec_env.VecNormalize
    """
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    kwargs = args.env_kwargs()
    base = make_base_factory(args.base_spec())
    obs_f = observer_factory(args.observer_spec())
    if args.vec_env == "native":
        from .vec_env import LureSB3VecEnv

        def law(spec, n):
            return action_law(args.action_mode, args.action_scale, spec, n, base=base)

        venv = LureSB3VecEnv(args.env_id, args.n_envs, kwargs, law=law, observer=obs_f)
    else:
        def one():
            env = wrap_action(gym.make(args.env_id, **kwargs), args.action_mode,
                              args.action_scale, base=base)
            if obs_f is not None:
                env = ObserverObservation(env, obs_f)
            return Monitor(env)

        venv = DummyVecEnv([one for _ in range(args.n_envs)])
    venv.seed(train_seed(args))
    return VecNormalize(venv, norm_obs=True, norm_reward=bool(args.norm_reward),
                        gamma=float(args.gamma))


def train_seed(args: CommonArgs) -> int:
    """Seed of training sub-environment 0."""
    return TRAIN_SEED_OFFSET + 1000 * int(args.seed)


# -- observation normalisation ------------------------------------------------------


@dataclass(frozen=True)
class ObsNormaliser:
    """Frozen ``VecNormalize`` observation statistics.

    ``obs_n = clip((obs − mean)/sqrt(var + epsilon), −clip_obs, clip_obs)`` cast to
    float32, the same operations in the same order as
    ``VecNormalize.normalize_obs``, so the result is bitwise identical.

    Attributes
    ----------
    mean, var : ndarray, shape (obs_dim,)
    clip_obs, epsilon : float
    count : float
        Samples behind the statistics (information only).
    """

    mean: np.ndarray
    var: np.ndarray
    clip_obs: float
    epsilon: float
    count: float = 0.0

    def __post_init__(self):
        mean = np.asarray(self.mean, dtype=np.float64)
        var = np.asarray(self.var, dtype=np.float64)
        if mean.ndim != 1 or var.shape != mean.shape:
            raise ValueError(f"mean and var must be 1-D of equal shape, got {mean.shape} "
                             f"and {var.shape}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(var)) and np.all(var >= 0)):
            raise ValueError("mean and var must be finite and var >= 0")
        if not (self.clip_obs > 0 and self.epsilon > 0):
            raise ValueError(f"clip_obs and epsilon must be > 0, got {self.clip_obs}, "
                             f"{self.epsilon}")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "var", var)

    @property
    def obs_dim(self) -> int:
        """Observation length."""
        return self.mean.shape[0]

    @classmethod
    def from_vecnormalize(cls, vn) -> ObsNormaliser:
        """Snapshot of a ``VecNormalize``'s current observation statistics."""
        if not vn.norm_obs:
            raise ValueError("VecNormalize was built with norm_obs=False")
        return cls(vn.obs_rms.mean.copy(), vn.obs_rms.var.copy(), float(vn.clip_obs),
                   float(vn.epsilon), float(vn.obs_rms.count))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Normalise raw observations, shape (..., obs_dim) → float32 of the same shape."""
        return np.clip((obs - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip_obs,
                       self.clip_obs).astype(np.float32)

    def to_dict(self) -> dict:
        """JSON-ready form (floats written with full precision by ``json``)."""
        return {"mean": self.mean.tolist(), "var": self.var.tolist(),
                "clip_obs": self.clip_obs, "epsilon": self.epsilon, "count": self.count}

    @classmethod
    def from_dict(cls, d: dict) -> ObsNormaliser:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(np.asarray(d["mean"], dtype=np.float64),
                       np.asarray(d["var"], dtype=np.float64), float(d["clip_obs"]),
                       float(d["epsilon"]), float(d.get("count", 0.0)))
        except KeyError as exc:
            raise ValueError(f"observation statistics need mean, var, clip_obs, epsilon: "
                             f"{exc} is missing") from None
        except (TypeError, ValueError) as exc:
            field = next((k for k in ("mean", "var", "clip_obs", "epsilon", "count")
                          if not _is_numeric(d.get(k, 0.0))), "mean/var")
            raise ValueError(f"observation statistics: field {field!r} must be numeric "
                             f"({exc})") from None


def _is_numeric(value) -> bool:
    """Whether ``value`` (a JSON scalar or nested list) converts to a float array."""
    try:
        np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return not isinstance(value, (str, bool))


# -- the agent ----------------------------------------------------------------------


def deterministic_actions(policy, obs: np.ndarray) -> np.ndarray:
    """``policy.predict(obs, deterministic=True)[0]`` of an SB3 MLP policy, without its overhead.

    The same tensor operations as SB3's ``predict`` (so the same bits: tested), minus the
    per-call ``set_training_mode`` recursion and distribution objects, which took about
    two thirds of a validation's time: PPO the mean of the Gaussian, clipped to the action
    space; SAC ``tanh`` of the mean; TD3 the actor; SAC/TD3 unscaled from [-1, 1].  Other
    policies fall back to ``predict``.  The MLP policies have no dropout or batch norm, so
    the training mode does not matter.
    """
    import torch
    from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
    from stable_baselines3.sac.policies import SACPolicy
    from stable_baselines3.td3.policies import TD3Policy

    obs_t = torch.as_tensor(obs)
    with torch.no_grad():
        if type(policy) is ActorCriticPolicy:  # PPO's MlpPolicy
            features = BasePolicy.extract_features(policy, obs_t, policy.pi_features_extractor)
            act = policy.action_net(policy.mlp_extractor.forward_actor(features))
        elif isinstance(policy, SACPolicy) and not policy.actor.use_sde:
            mean, _log_std, _ = policy.actor.get_action_dist_params(obs_t)
            act = torch.tanh(mean)
        elif isinstance(policy, TD3Policy):
            act = policy.actor(obs_t)
        else:
            return policy.predict(obs, deterministic=True)[0]
    act = act.cpu().numpy().reshape((-1, *policy.action_space.shape))
    if policy.squash_output:
        return policy.unscale_action(act)
    return np.clip(act, policy.action_space.low, policy.action_space.high)


class SB3Agent:
    """A stable-baselines3 policy behind the benchmark's batched ``predict`` protocol.

    Per sample: the observer (if any) advances with the raw observation and its features
    are appended; the policy sees the normalised result; its action ``a`` is mapped to the
    plant input — ``scale · a`` (absolute), ``v + scale · a`` (residual on ``v``) or
    ``u_base + scale · a`` (residual on a base agent, which also advances one sample).

    Parameters
    ----------
    model : stable_baselines3.common.base_class.BaseAlgorithm or policy
        Trained model or policy (its observations are normalised, its actions
        ``a ∈ [-1, 1]``).
    normaliser : ObsNormaliser
        The training ``VecNormalize`` observation statistics.
    action_mode : {"absolute", "residual"}
    action_scale : float
        Plant units per unit action (:mod:`fblin_gym.envs.wrappers`).
    layout : dict
        The environment's ``observation_layout`` (slot of ``v``).
    n_envs : int
    name : str
        Agent name for records.
    base : agent, optional
        Residual mode: the base law, built for ``n_envs`` rows from the spec of the
        environment the agent acts on (default ``u_base = v``).
    observer : observer, optional
        Built for ``n_envs`` rows (:mod:`fblin_gym.envs.wrappers`).
    """

    def __init__(self, model, normaliser: ObsNormaliser, action_mode: str, action_scale: float,
                 layout: dict, n_envs: int, name: str = "sb3", base=None, observer=None):
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")
        obs_shape = getattr(model.observation_space, "shape", None)
        if obs_shape != (normaliser.obs_dim,):
            raise ValueError(f"model observation shape {obs_shape} does not match the "
                             f"statistics' ({normaliser.obs_dim},)")
        if getattr(model.action_space, "shape", None) != (1,):
            raise ValueError(f"model action space must have shape (1,), got "
                             f"{model.action_space}")
        if base is not None and action_mode != "residual":
            raise ValueError("a base law applies only to action_mode='residual'")
        extra = int(observer.dim) if observer is not None else 0
        self.raw_dim = normaliser.obs_dim - extra
        self.model = model
        self.normaliser = normaliser
        self.action_mode = action_mode
        self.action_scale = float(action_scale)
        self.n_envs = int(n_envs)
        self._v = int(layout["v"].start)
        self.base = base
        self.observer = observer
        self._law = (ResidualLaw(base, self.action_scale, self.n_envs, layout, np.inf)
                     if base is not None else None)
        self.config = {"agent": name, "action_mode": action_mode,
                       "action_scale": self.action_scale}
        if base is not None:
            self.config["base"] = dict(getattr(base, "config", None) or
                                       {"agent": type(base).__name__})
        if observer is not None:
            self.config["observer"] = {"dim": extra, "labels": list(observer.labels)}

    def policy_action(self, observation: np.ndarray) -> np.ndarray:
        """Normalised policy action for policy observations, (n_envs, obs_dim) → (n_envs, 1)."""
        a = deterministic_actions(getattr(self.model, "policy", self.model),
                                  self.normaliser(observation))
        return np.asarray(a, dtype=np.float64).reshape(self.n_envs, 1)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """Plant inputs for raw observations, shape (n_envs, obs_dim) → (n_envs, 1).

        The policy is an MLP; the base law and the observer keep their own state, reset in
        the rows flagged by ``episode_start``.  ``state`` is passed through;
        ``deterministic`` is ignored (always the deterministic action).
        """
        obs = np.asarray(observation, dtype=np.float64)
        if obs.shape != (self.n_envs, self.raw_dim):
            raise ValueError(f"observation must have shape ({self.n_envs}, "
                             f"{self.raw_dim}), got {obs.shape}")
        pobs = obs
        if self.observer is not None:
            f = np.asarray(self.observer.observe(obs, episode_start), dtype=np.float64)
            pobs = np.concatenate([obs, f], axis=1)
        a = np.clip(self.policy_action(pobs), -1.0, 1.0)
        if self._law is not None:
            return self._law(obs, a, episode_start), state
        u = self.action_scale * a
        if self.action_mode == "residual":
            u += obs[:, self._v : self._v + 1]
        return u, state

    def record(self) -> dict:
        """Per-step values of the base law to record (e.g. its filtered output ŷ)."""
        rec = getattr(self.base, "record", None)
        return rec() if rec is not None else {}


def _algo_class(name: str):
    import stable_baselines3 as sb3

    classes = {"ppo": sb3.PPO, "sac": sb3.SAC, "td3": sb3.TD3}
    if name not in classes:
        raise ValueError(f"algorithm must be one of {sorted(classes)}, got {name!r}")
    return classes[name]


def _read_json(path: Path, what: str) -> dict:
    from fblin_gym._files import parse_json, read_limited

    if not path.exists():
        raise ValueError(f"{what} not found: {path} (expected beside model.zip)")
    raw = read_limited(path, 16 * 1024 * 1024, what)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{what} {path} is not UTF-8 text: {exc}") from None
    data = parse_json(text, f"{what} {path}")
    if not isinstance(data, dict):
        raise ValueError(f"{what} {path} must hold a JSON object")
    return data


MAX_ZIP_MEMBER_BYTES = 64 * 1024 * 1024
"""Largest ``policy.pth`` read from a model zip."""


def policy_spec(algo: str, args: dict) -> dict:
    """How to rebuild a trained policy: SB3 policy class and JSON ``policy_kwargs``.

    Stored in ``config.json`` as ``policy`` (runs saved before it existed are rebuilt from
    their ``args``: ``net_arch`` and, for PPO, ``log_std_init``).
    """
    kw = {"net_arch": [int(x) for x in args.get("net_arch", [64, 64])]}
    if algo == "ppo" and "log_std_init" in args:
        kw["log_std_init"] = float(args["log_std_init"])
    if algo in ("ppo", "sac") and args.get("use_sde"):
        kw["use_sde"] = True
    return {"class": "MlpPolicy", "policy_kwargs": kw}


MAX_LAYERS = 8
"""Most hidden layers a policy file may ask for (``net_arch``), checked before building."""


def _build_policy(algo: str, obs_dim: int, pspec: dict):
    """A fresh SB3 policy with the training architecture (weights loaded separately)."""
    from gymnasium import spaces

    if pspec.get("class") != "MlpPolicy":
        raise ValueError(f"policy class must be 'MlpPolicy', got {pspec.get('class')!r}")
    kw = pspec.get("policy_kwargs", {})
    if not isinstance(kw, dict) or set(kw) - {"net_arch", "log_std_init", "use_sde"}:
        raise ValueError(f"policy_kwargs may hold net_arch, log_std_init and use_sde only, "
                         f"got {kw!r}")
    sde = {"use_sde": True} if kw.get("use_sde") is True else {}
    net = kw.get("net_arch", [64, 64])
    if not (isinstance(net, list) and 1 <= len(net) <= MAX_LAYERS
            and all(isinstance(x, int) and not isinstance(x, bool) and 1 <= x <= 4096
                    for x in net)):
        raise ValueError(f"net_arch must be a list of 1 to {MAX_LAYERS} layer sizes in "
                         f"[1, 4096], got {net!r}"[:300])
    obs_space = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float64)
    act_space = spaces.Box(-1.0, 1.0, (1,), np.float64)
    lr = lambda _progress: 0.0  # noqa: E731  (no optimiser steps: evaluation only)
    if algo == "ppo":
        from stable_baselines3.ppo import MlpPolicy

        extra = {"log_std_init": float(kw["log_std_init"])} if "log_std_init" in kw else {}
        return MlpPolicy(obs_space, act_space, lr, net_arch=list(net), **extra, **sde)
    if algo == "sac":
        from stable_baselines3.sac import MlpPolicy

        return MlpPolicy(obs_space, act_space, lr, net_arch=list(net), **sde)
    if algo == "td3":
        from stable_baselines3.td3 import MlpPolicy

        return MlpPolicy(obs_space, act_space, lr, net_arch=list(net))
    raise ValueError(f"algorithm must be one of {list(ALGOS)}, got {algo!r}")


def _policy_weights(path: Path) -> dict:
    """``policy.pth`` of an SB3 zip, loaded as plain tensors (``weights_only=True``).

    Nothing else in the zip is read: its ``data`` member may carry pickled objects
    (``":serialized:"`` entries), which SB3's own loader would unpickle — that would run
    code from a file a user hands us.
    """
    import io

    import torch

    from fblin_gym._files import check_regular_file

    check_regular_file(path, "model file", max_bytes=4 * MAX_ZIP_MEMBER_BYTES)
    try:
        with zipfile.ZipFile(path) as zf:
            try:
                info = zf.getinfo("policy.pth")
            except KeyError:
                raise ValueError(f"model file {path} has no policy.pth (not an SB3 model "
                                 "zip)") from None
            if info.file_size > MAX_ZIP_MEMBER_BYTES:
                raise ValueError(f"model file {path}: policy.pth is {info.file_size} bytes, "
                                 f"more than {MAX_ZIP_MEMBER_BYTES}")
            raw = zf.read(info)
    except zipfile.BadZipFile as exc:
        raise ValueError(f"model file {path} is not a valid zip: {exc}") from None
    try:
        state = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds on foreign or damaged data
        raise ValueError(f"model file {path}: policy.pth is not a plain tensor state dict "
                         f"({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor)
                                              for v in state.values()):
        raise ValueError(f"model file {path}: policy.pth must hold a dict of tensors")
    for name, tensor in state.items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise ValueError(f"model file {path}: policy.pth tensor {name!r} holds non-finite "
                             "(NaN/inf) weights (a damaged or diverged policy)")
    return state


def load_sb3_agent(model_path, spec, n_envs: int) -> SB3Agent:
    """Load a trained policy safely: weights from ``model.zip``, the rest from JSON beside it.

    The policy network is rebuilt from ``config.json`` (algorithm, architecture, action
    mapping) and ``vecnormalize.json`` (observation statistics); only the tensors of
    ``policy.pth`` are read from the zip, with ``torch.load(weights_only=True)``, so no code
    in the files is ever executed.

    Parameters
    ----------
    model_path : str or Path
        The SB3 model zip (or the run folder holding ``model.zip``).
    spec : TaskSpec or str
        Task of the environment the agent will act in (its observation length must match).
    n_envs : int

    Raises
    ------
    ValueError
        Missing or corrupt files, foreign content, or an observation length that does not
        match the task.
    """
    path = Path(model_path)
    if path.is_dir():
        path = path / "model.zip"
    if not path.exists():
        raise ValueError(f"model file not found: {path}")
    cfg = _read_json(path.parent / "config.json", "run configuration")
    if cfg.get("format") not in FORMATS:
        raise ValueError(f"{path.parent / 'config.json'}: format {cfg.get('format')!r} is not "
                         f"one of {list(FORMATS)}")
    try:
        algo = cfg["algo"]
        mode, scale = cfg["action"]["mode"], cfg["action"]["scale"]
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{path.parent / 'config.json'} lacks algo/action: {exc}") from None
    try:
        scale = as_float("action.scale", scale, gt=0)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path.parent / 'config.json'}: {exc}") from None
    if algo not in ALGOS:
        raise ValueError(f"{path.parent / 'config.json'}: algo must be one of {list(ALGOS)}, "
                         f"got {algo!r}")
    norm = ObsNormaliser.from_dict(_read_json(path.parent / "vecnormalize.json",
                                              "observation statistics"))
    spec = env_spec(spec)
    base_cfg, obs_cfg = cfg.get("base"), cfg.get("observer")
    try:
        # the base law and the observer are rebuilt from names and configuration, for the
        # spec of the environment the agent acts on
        base = make_base_factory(base_cfg, (path.parent,))
        base = base(spec, n_envs) if base is not None else None
        observer = build_observer(obs_cfg, spec, n_envs)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path.parent / 'config.json'}: cannot rebuild the base law / "
                         f"observer ({exc})") from None
    extra = int(observer.dim) if observer is not None else 0
    if norm.obs_dim != spec.obs_dim + extra:
        raise ValueError(f"model {path} was trained on observations of length {norm.obs_dim} "
                         f"({cfg.get('env_id')}); {spec.env_id} has {spec.obs_dim}"
                         + (f" + {extra} observer features" if extra else ""))
    pspec = cfg.get("policy") or policy_spec(algo, cfg.get("args") or {})
    policy = _build_policy(algo, norm.obs_dim, pspec)
    state = _policy_weights(path)
    try:
        policy.load_state_dict(state, strict=True)
    except (RuntimeError, KeyError) as exc:
        raise ValueError(f"model file {path}: the weights do not fit the {algo.upper()} "
                         f"policy described in config.json ({exc})") from None
    policy.set_training_mode(False)
    agent = SB3Agent(policy, norm, mode, scale, spec.observation_layout, n_envs,
                     name=f"sb3-{algo}", base=base, observer=observer)
    agent.config.update(algo=algo, run=path.parent.name,
                        base_spec=base_cfg, observer_spec=obs_cfg)
    return agent


def make_sb3(spec, n_envs: int, model=None, *, torch_threads: int = 1) -> SB3Agent:
    """Registry factory of the ``sb3`` agent: ``--model baselines/trained/RUN/model.zip``.

    Parameters
    ----------
    spec : TaskSpec
        The spec of the environment the agent acts on.
    n_envs : int
    model : str or Path
        Model zip (or run folder); the algorithm, action mapping and observation
        statistics are read from the JSON files beside it (no pickle is ever loaded).
    torch_threads : int
        ``torch.set_num_threads`` (process-wide; 1 is fastest for these small MLPs).
    """
    from fblin_gym._validate import as_int

    if model is None:
        raise ValueError("agent 'sb3' needs --model PATH/model.zip (see docs/rl.md)")
    import torch

    torch.set_num_threads(as_int("torch_threads", torch_threads, ge=1, le=256))
    return load_sb3_agent(model, spec, n_envs)


# -- callbacks ----------------------------------------------------------------------


def planned_timesteps(algo: str, args: CommonArgs) -> int:
    """Environment steps ``learn(total_timesteps)`` will really take.

    SB3 stops at the first whole rollout that reaches ``total_timesteps``: PPO collects
    ``n_steps · n_envs`` steps per rollout, SAC/TD3 ``train_freq · n_envs`` (e.g. 2000 →
    4096 for PPO with ``n_steps=512``, 8 envs).
    """
    per = int(args.n_envs) * (int(args.n_steps) if algo == "ppo" else
                              int(getattr(args, "train_freq", 1)))
    return per * math.ceil(int(args.total_timesteps) / per)


class ProgressCallback(BaseCallback):
    """tqdm progress bar of environment steps (SB3's own needs ``rich``).

    Its total is what ``learn`` will really run (:func:`planned_timesteps`), and it
    advances by the model's step counter, so it ends at exactly the steps taken.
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


def _scores(record: dict) -> dict:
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
    environment it runs on, exactly as :func:`load_sb3_agent` rebuilds them.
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
        if self.args.eval_at_start and self.args.eval_freq > 0:
            self.evaluate_now()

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
            per.append(_scores(ev.record))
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
        if self.args.verbose or not self.args.progress:
            dev = sc.get("linear_dynamics_deviation_db")
            print(f"[eval] step {sc['step']}: D_tot {sc['d_tot']:.2f} dB, tracking "
                  f"{sc['linear_tracking_error_pct']:.3g} %, lin.-dyn. deviation "
                  f"{'n/a' if dev is None else format(dev, '.2f')} dB"
                  f"{'' if ok else ' (not rankable: not kept)'} ({sc['seconds']:.1f} s)",
                  flush=True)
        if self.on_eval is not None:
            self.on_eval(sc)
        return sc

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


def zero_init_policy(model, algo: str, log_std_init: float | None = None) -> None:
    """Zero the output layer of the policy: the initial deterministic action is exactly 0.

    PPO: the mean layer (``action_net``); SAC: the mean layer ``mu`` (``tanh(0) = 0``) and,
    with ``log_std_init``, a state-independent initial log std; TD3: the last linear layer
    of the actor (``tanh(0) = 0``), copied to the target actor.  In residual mode ``a = 0``
    is the base law, so training starts from it.
    """
    import torch

    with torch.no_grad():
        if algo == "ppo":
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


# -- saving and the shared loop -------------------------------------------------------


def _atomic_write_text(path: Path, text: str) -> None:
    from fblin_gym._atomic import atomic_output

    with atomic_output(path, "w") as fh:
        fh.write(text)


def versions() -> dict:
    """Versions of the libraries a trained model depends on."""
    import stable_baselines3
    import torch

    import fblin_gym

    return {"stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__,
            "gymnasium": gym.__version__, "numpy": np.__version__,
            "fblin_gym": getattr(fblin_gym, "__version__", "unknown")}


def save_artifacts(out_dir: Path, model, normaliser: ObsNormaliser, args: CommonArgs,
                   algo: str, extra: dict | None = None) -> None:
    """Write ``model.zip``, ``vecnormalize.json``, ``config.json`` (each atomically).

    ``config.json`` is written last, so a folder whose config says ``"status": "done"``
    holds a complete run.  It names the base law and the observer (``base``,
    ``observer``): the ``sb3`` agent rebuilds them from these entries.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / "model.tmp.zip"
    model.save(tmp, exclude=["replay_buffer"])
    os.replace(tmp, out_dir / "model.zip")
    _atomic_write_text(out_dir / "vecnormalize.json", json.dumps(normaliser.to_dict()))
    cfg = {"format": FORMAT, "algo": algo, "env_id": args.env_id,
           "env_kwargs": args.env_kwargs(),
           "action": {"mode": args.action_mode, "scale": float(args.action_scale)},
           "base": args.base_spec(), "observer": args.observer_spec(),
           "policy": policy_spec(algo, dataclasses.asdict(args)),
           "obs_dim": normaliser.obs_dim, "args": dataclasses.asdict(args),
           "versions": versions(), **(extra or {})}
    _atomic_write_text(out_dir / "config.json", json.dumps(cfg, indent=1) + "\n")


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
    print(f"  training log       → {log_dir}/progress.csv"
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
    for f in ("model.zip", "vecnormalize.json", "config.json"):
        print(f"   artefact: {out_dir / f}")
    print(f"   log:      {log_dir / 'progress.csv'}", flush=True)


def train(algo: str, args: CommonArgs, build_model, on_eval=None, log_std_init=None) -> dict:
    """The loop every script shares: env, model, callbacks, learn, save, final score.

    Parameters
    ----------
    algo : {"ppo", "sac", "td3"}
    args : CommonArgs
        (An algorithm's ``Args``.)
    build_model : callable
        ``build_model(venv) -> model``: the script's SB3 constructor call.
    on_eval : callable, optional
        Called with the scores of every validation (:class:`DistortionEvalCallback`).
    log_std_init : float, optional
        SAC with ``zero_init``: initial log std of the policy.

    Returns
    -------
    dict
        The ``config.json`` contents written.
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
    venv = make_train_env(args)
    model = build_model(venv)
    if args.zero_init:
        zero_init_policy(model, algo, log_std_init)
    # SB3 reseeds the environments with the model seed; put the training episodes back
    # on their own seeds (disjoint from the evaluation seeds).
    venv.seed(train_seed(args))
    logger = configure(str(log_dir), ["csv"] + (["stdout"] if args.verbose else []))
    model.set_logger(logger)
    evalcb = DistortionEvalCallback(args, venv, out_dir, algo, on_eval=on_eval)
    callbacks = [evalcb] + ([ProgressCallback(name, planned)] if args.progress else [])
    # closed however this ends (a pruned trial, Ctrl-C): progress.csv is never left open
    with contextlib.closing(venv), contextlib.closing(logger):
        model.learn(total_timesteps=int(args.total_timesteps), callback=callbacks)
        train_seconds = time.perf_counter() - t0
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

            ev = evaluate(lambda spec, n: load_sb3_agent(out_dir / "model.zip", spec, n),
                          args.env_id, "quick")
            final = _scores(ev.record)
        extra = {"status": "done", "run": name, "timesteps": int(model.num_timesteps),
                 "selected": selected, "evaluations": evalcb.history,
                 "final_eval_quick": final, "train_seconds": train_seconds,
                 "wall_seconds": time.perf_counter() - t0,
                 "steps_per_second": int(model.num_timesteps) / train_seconds}
        # rewrite the config of the selected policy (its files are already in place)
        cfg = json.loads((out_dir / "config.json").read_text())
        cfg.update(extra)
        _atomic_write_text(out_dir / "config.json", json.dumps(cfg, indent=1) + "\n")
    _print_summary(cfg, out_dir, log_dir)
    return cfg
