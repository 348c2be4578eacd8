"""Shared machinery of the RL training scripts and the ``sb3`` agent.

* :class:`CommonArgs` — the configuration fields every algorithm shares (documented;
  :func:`parse_args` builds an argparse parser from any such dataclass).
* :func:`make_train_env` — ``DummyVecEnv`` of ``gym.make`` environments with the action
  wrapper of :mod:`fblin_gym.envs.wrappers`, under :class:`VecNormalize`.
* :class:`ObsNormaliser` — the frozen observation statistics of a ``VecNormalize``,
  stored as JSON beside the model (no pickle).
* :class:`SB3Agent` / :func:`make_sb3` — a trained policy behind the batched
  ``predict`` protocol of :mod:`fblin_gym.benchmark.agents`, in plant units.
* :class:`DistortionEvalCallback`, :class:`ProgressCallback` — periodic evaluation with
  the benchmark's own protocol, and a tqdm progress bar.
* :func:`save_artifacts`, :func:`train` — atomic saving and the loop the scripts share.

Artefacts of one run, in ``baselines/trained/{algo}_{env}_s{seed}/``::

    model.zip           SB3 model (algorithm, policy weights)
    vecnormalize.json   observation statistics (ObsNormaliser.to_dict)
    config.json         Args, action mapping, versions, wall time, evaluations
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
import time
import typing
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

import fblin_gym.envs  # noqa: F401  (registers the environments)
from fblin_gym.envs import env_spec
from fblin_gym.envs.wrappers import ACTION_MODES, wrap_action

__all__ = ["ALGOS", "TRAINED_DIR", "CommonArgs", "DistortionEvalCallback", "ObsNormaliser",
           "ProgressCallback", "SB3Agent", "load_sb3_agent", "make_sb3", "make_train_env",
           "parse_args", "run_name", "save_artifacts", "train"]

TRAINED_DIR = Path(__file__).resolve().parents[1] / "trained"
ALGOS = ("ppo", "sac", "td3")
FORMAT = "fblin_gym.sb3/1"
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
    total_timesteps: int = _help("environment steps (agent samples) to train", 200_000)
    action_mode: str = _help("'residual' (u = v + scale·a) or 'absolute' (u = scale·a)",
                             "residual")
    action_scale: float = _help("plant input [N] per unit action", 0.2)
    n_points: int = _help("outer samples per multisine period of a training episode "
                          "(1000 → 10 s, 10 000 agent steps)", 1000)
    n_periods: int = _help("multisine periods per training episode", 1)
    rms: float = _help("multisine RMS of the training task [N] (0: environment default)", 0.0)
    n_envs: int = _help("parallel training environments (DummyVecEnv)", 1)
    gamma: float = _help("discount factor (also used by the reward normalisation)", 0.99)
    learning_rate: float = _help("Adam learning rate", 3e-4)
    net_arch: list = field(default_factory=lambda: [64, 64], metadata={
        "help": "hidden layer sizes of the policy and value networks"})
    norm_reward: bool = _help("normalise rewards with VecNormalize (observations always)",
                              True)
    eval_freq: int = _help("environment steps between validations (0: none)", 50_000)
    eval_points: int = _help("outer samples per period of the validation multisine "
                             "(2 realisations × 3 periods)", 500)
    keep_best: bool = _help("save the policy with the best validation D_tot (else the last)",
                            True)
    torch_threads: int = _help("torch.set_num_threads (1: 2 threads ran 10× slower here)", 1)
    progress: bool = _help("show a progress bar", True)
    final_eval: bool = _help("score the saved policy with the quick protocol at the end",
                             True)
    out_dir: str = _help("artefact folder ('' → baselines/trained/{algo}_{env}_s{seed})", "")
    log_dir: str = _help("SB3 csv log folder ('' → runs/rl/{run name})", "")
    verbose: int = _help("SB3 verbosity", 0)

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
        for name in ("total_timesteps", "n_points", "n_periods", "n_envs", "torch_threads"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if self.eval_freq < 0:
            raise ValueError(f"eval_freq must be >= 0, got {self.eval_freq}")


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
    """``{algo}_{env}_s{seed}``."""
    return f"{algo}_{env_short(args.env_id)}_s{args.seed}"


# -- environments -------------------------------------------------------------------


def make_train_env(args: CommonArgs):
    """Training environments: ``VecNormalize(DummyVecEnv([Monitor(wrapped env)] * n_envs))``.

    Sub-environment ``j`` draws its episodes from seed
    ``TRAIN_SEED_OFFSET + 1000·args.seed + j`` (disjoint from the evaluation seeds).

    Returns
    -------
    stable_baselines3.common.vec_env.VecNormalize
    """
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    kwargs = args.env_kwargs()

    def one():
        env = gym.make(args.env_id, **kwargs)
        return Monitor(wrap_action(env, args.action_mode, args.action_scale))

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
        except (KeyError, TypeError) as exc:
            raise ValueError(f"observation statistics need mean, var, clip_obs, epsilon: "
                             f"{exc}") from exc


# -- the agent ----------------------------------------------------------------------


class SB3Agent:
    """A stable-baselines3 policy behind the benchmark's batched ``predict`` protocol.

    Parameters
    ----------
    model : stable_baselines3.common.base_class.BaseAlgorithm
        Trained model (its observations are normalised, its actions ``a ∈ [-1, 1]``).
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
    """

    def __init__(self, model, normaliser: ObsNormaliser, action_mode: str, action_scale: float,
                 layout: dict, n_envs: int, name: str = "sb3"):
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")
        obs_shape = getattr(model.observation_space, "shape", None)
        if obs_shape != (normaliser.obs_dim,):
            raise ValueError(f"model observation shape {obs_shape} does not match the "
                             f"statistics' ({normaliser.obs_dim},)")
        if getattr(model.action_space, "shape", None) != (1,):
            raise ValueError(f"model action space must have shape (1,), got "
                             f"{model.action_space}")
        self.model = model
        self.normaliser = normaliser
        self.action_mode = action_mode
        self.action_scale = float(action_scale)
        self.n_envs = int(n_envs)
        self._v = int(layout["v"].start)
        self.config = {"agent": name, "action_mode": action_mode,
                       "action_scale": self.action_scale}

    def policy_action(self, observation: np.ndarray) -> np.ndarray:
        """Normalised action of the policy for raw observations, (n_envs, obs_dim) → (n_envs, 1)."""
        a, _ = self.model.predict(self.normaliser(observation), deterministic=True)
        return np.asarray(a, dtype=np.float64).reshape(self.n_envs, 1)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """Plant inputs for raw observations, shape (n_envs, obs_dim) → (n_envs, 1).

        The policy is stateless (MLP), so ``state`` and ``episode_start`` are passed
        through; ``deterministic`` is ignored (always the deterministic action).
        """
        obs = np.asarray(observation, dtype=np.float64)
        if obs.shape != (self.n_envs, self.normaliser.obs_dim):
            raise ValueError(f"observation must have shape ({self.n_envs}, "
                             f"{self.normaliser.obs_dim}), got {obs.shape}")
        a = np.clip(self.policy_action(obs), -1.0, 1.0)
        u = self.action_scale * a
        if self.action_mode == "residual":
            u += obs[:, self._v : self._v + 1]
        return u, state


def _algo_class(name: str):
    import stable_baselines3 as sb3

    classes = {"ppo": sb3.PPO, "sac": sb3.SAC, "td3": sb3.TD3}
    if name not in classes:
        raise ValueError(f"algorithm must be one of {sorted(classes)}, got {name!r}")
    return classes[name]


def _read_json(path: Path, what: str) -> dict:
    from fblin_gym._files import read_limited

    if not path.exists():
        raise ValueError(f"{what} not found: {path} (expected beside model.zip)")
    try:
        data = json.loads(read_limited(path, 16 * 1024 * 1024, what).decode("utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{what} {path} is not valid JSON: {exc}") from exc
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
    return {"class": "MlpPolicy", "policy_kwargs": kw}


def _build_policy(algo: str, obs_dim: int, pspec: dict):
    """A fresh SB3 policy with the training architecture (weights loaded separately)."""
    from gymnasium import spaces

    if pspec.get("class") != "MlpPolicy":
        raise ValueError(f"policy class must be 'MlpPolicy', got {pspec.get('class')!r}")
    kw = pspec.get("policy_kwargs", {})
    if not isinstance(kw, dict) or set(kw) - {"net_arch", "log_std_init"}:
        raise ValueError(f"policy_kwargs may hold net_arch and log_std_init only, got {kw!r}")
    net = kw.get("net_arch", [64, 64])
    if not (isinstance(net, list) and net and all(isinstance(x, int) and 1 <= x <= 4096
                                                  for x in net)):
        raise ValueError(f"net_arch must be a list of layer sizes in [1, 4096], got {net!r}")
    obs_space = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float64)
    act_space = spaces.Box(-1.0, 1.0, (1,), np.float64)
    lr = lambda _progress: 0.0  # noqa: E731  (no optimiser steps: evaluation only)
    if algo == "ppo":
        from stable_baselines3.ppo import MlpPolicy

        extra = {"log_std_init": float(kw["log_std_init"])} if "log_std_init" in kw else {}
        return MlpPolicy(obs_space, act_space, lr, net_arch=list(net), **extra)
    if algo == "sac":
        from stable_baselines3.sac import MlpPolicy

        return MlpPolicy(obs_space, act_space, lr, net_arch=list(net))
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
    if cfg.get("format") != FORMAT:
        raise ValueError(f"{path.parent / 'config.json'}: format {cfg.get('format')!r} is not "
                         f"{FORMAT!r}")
    try:
        algo = cfg["algo"]
        mode, scale = cfg["action"]["mode"], float(cfg["action"]["scale"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path.parent / 'config.json'} lacks algo/action: {exc}") from exc
    if algo not in ALGOS:
        raise ValueError(f"{path.parent / 'config.json'}: algo must be one of {list(ALGOS)}, "
                         f"got {algo!r}")
    norm = ObsNormaliser.from_dict(_read_json(path.parent / "vecnormalize.json",
                                              "observation statistics"))
    spec = env_spec(spec)
    if norm.obs_dim != spec.obs_dim:
        raise ValueError(f"model {path} was trained on observations of length {norm.obs_dim} "
                         f"({cfg.get('env_id')}); {spec.env_id} has {spec.obs_dim}")
    pspec = cfg.get("policy") or policy_spec(algo, cfg.get("args") or {})
    policy = _build_policy(algo, norm.obs_dim, pspec)
    state = _policy_weights(path)
    try:
        policy.load_state_dict(state, strict=True)
    except (RuntimeError, KeyError) as exc:
        raise ValueError(f"model file {path}: the weights do not fit the {algo.upper()} "
                         f"policy described in config.json ({exc})") from None
    policy.set_training_mode(False)
    return SB3Agent(policy, norm, mode, scale, spec.observation_layout, n_envs,
                    name=f"sb3-{algo}")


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


class ProgressCallback(BaseCallback):
    """tqdm progress bar (SB3's own needs ``rich``, not a dependency here)."""

    def __init__(self, desc: str = "train"):
        super().__init__()
        self.desc = desc
        self.pbar = None

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm

        self.pbar = tqdm(total=self.locals["total_timesteps"] - self.model.num_timesteps,
                         desc=self.desc, unit="step", mininterval=2.0, smoothing=0.05)

    def _on_step(self) -> bool:
        self.pbar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.pbar.close()


def _scores(record: dict) -> dict:
    s = record["summary"]["scoring"]
    m = record["metrics"]
    out = {"d_tot": s["d_tot"], "d_odd": s["d_odd"], "d_even": s["d_even"],
           "linear_dynamics_deviation_db": s["linear_dynamics_deviation_db"],
           "linear_tracking_error_pct": m["linear_tracking_error_pct"],
           "effort_rms_ratio": m["effort_rms_ratio"], "terminated": m["terminated"]}
    if "suppression_tot" in s:
        out.update(suppression_tot=s["suppression_tot"], suppression_odd=s["suppression_odd"],
                   suppression_even=s["suppression_even"],
                   open_loop_d_tot=s["open_loop"]["d_tot"])
    if "sine" in record:
        out["sine_tracking_error_pct"] = record["sine"]["tracking_error_pct"]
    return out


class DistortionEvalCallback(BaseCallback):
    """Every ``eval_freq`` steps, score the current policy with the benchmark protocol.

    Validation: the ``"quick"`` protocol reduced to 2 realisations × 3 periods of
    ``eval_points`` outer samples, seeds ``VALIDATION_SEED + j`` (no open loop, no sine),
    about 30 000 plant steps.  Logs ``eval/d_tot`` and ``eval/linear_tracking_error_pct``;
    with ``save_dir`` set, saves the policy whenever ``D_tot`` improves (atomically).

    Parameters
    ----------
    args : CommonArgs
    vecnorm : VecNormalize
        The training environment (its current statistics are used).
    save_dir : Path or None
    algo : str
    """

    def __init__(self, args: CommonArgs, vecnorm, save_dir: Path | None, algo: str):
        super().__init__()
        self.args = args
        self.vecnorm = vecnorm
        self.save_dir = save_dir
        self.algo = algo
        self.protocol = env_spec(args.env_id).protocol(
            "quick", n_realisations=2, n_periods=3, n_points=int(args.eval_points),
            seed=VALIDATION_SEED)
        self.layout = env_spec(args.env_id).observation_layout
        self.history: list[dict] = []
        self.best: dict | None = None
        self._next = int(args.eval_freq)

    def evaluate_now(self) -> dict:
        """Validate the current policy; returns the scores (and saves if best)."""
        from fblin_gym.benchmark.protocol import evaluate

        norm = ObsNormaliser.from_vecnormalize(self.vecnorm)
        t0 = time.perf_counter()

        def factory(spec, n):
            return SB3Agent(self.model, norm, self.args.action_mode, self.args.action_scale,
                            spec.observation_layout, n)

        ev = evaluate(factory, self.args.env_id, self.protocol, open_loop=False, sine=False)
        sc = {"step": int(self.model.num_timesteps), **_scores(ev.record),
              "seconds": time.perf_counter() - t0}
        self.history.append(sc)
        self.logger.record("eval/d_tot", sc["d_tot"])
        self.logger.record("eval/linear_tracking_error_pct", sc["linear_tracking_error_pct"])
        ok = np.isfinite(sc["d_tot"]) and not sc["terminated"]
        if ok and (self.best is None or sc["d_tot"] < self.best["d_tot"]):
            self.best = sc
            if self.save_dir is not None and self.args.keep_best:
                save_artifacts(self.save_dir, self.model, norm, self.args, self.algo,
                               extra={"selected": sc, "status": "training"})
        if self.args.verbose:
            print(f"[eval] step {sc['step']}: D_tot {sc['d_tot']:.2f} dB, tracking "
                  f"{sc['linear_tracking_error_pct']:.2f} %")
        return sc

    def _on_step(self) -> bool:
        if self.args.eval_freq > 0 and self.model.num_timesteps >= self._next:
            self._next += int(self.args.eval_freq)
            self.evaluate_now()
        return True


# -- saving and the shared loop -------------------------------------------------------


def _atomic_write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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
    holds a complete run.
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
           "policy": policy_spec(algo, dataclasses.asdict(args)),
           "obs_dim": normaliser.obs_dim, "args": dataclasses.asdict(args),
           "versions": versions(), **(extra or {})}
    _atomic_write_text(out_dir / "config.json", json.dumps(cfg, indent=1) + "\n")


def train(algo: str, args: CommonArgs, build_model) -> dict:
    """The loop every script shares: env, model, callbacks, learn, save, final score.

    Parameters
    ----------
    algo : {"ppo", "sac", "td3"}
    args : CommonArgs
        (An algorithm's ``Args``.)
    build_model : callable
        ``build_model(venv) -> model``: the script's SB3 constructor call.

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
    out_dir = Path(args.out_dir) if args.out_dir else TRAINED_DIR / name
    log_dir = Path(args.log_dir) if args.log_dir else Path("runs") / "rl" / name
    t0 = time.perf_counter()
    venv = make_train_env(args)
    model = build_model(venv)
    # SB3 reseeds the environments with the model seed; put the training episodes back
    # on their own seeds (disjoint from the evaluation seeds).
    venv.seed(train_seed(args))
    model.set_logger(configure(str(log_dir), ["csv"] + (["stdout"] if args.verbose else [])))
    evalcb = DistortionEvalCallback(args, venv, out_dir, algo)
    callbacks = [evalcb] + ([ProgressCallback(name)] if args.progress else [])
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
    extra = {"status": "done", "selected": selected, "evaluations": evalcb.history,
             "final_eval_quick": final, "train_seconds": train_seconds,
             "wall_seconds": time.perf_counter() - t0,
             "steps_per_second": int(model.num_timesteps) / train_seconds}
    # rewrite the config of the selected policy (its files are already in place)
    cfg = json.loads((out_dir / "config.json").read_text())
    cfg.update(extra)
    _atomic_write_text(out_dir / "config.json", json.dumps(cfg, indent=1) + "\n")
    venv.close()
    return cfg
