"""A trained policy: its files, their safe loading, and the ``sb3`` agent acting with it.

* :class:`SB3Agent` / :func:`make_sb3` — a trained policy behind the batched ``predict``
  protocol of :mod:`fblin_gym.benchmark.open_loop`, in plant units (``make_sb3`` is the
  registry factory of the ``sb3`` agent).
* :func:`load_sb3_agent` — the policy rebuilt from JSON and plain tensors (no pickle is
  ever loaded).
* :func:`save_artifacts` — atomic saving of a run's files.

Artefacts of one run, in ``runs/rl/{run}/`` by default (``--out-dir
baselines/trained/{run}`` to commit one): the run-folder format of
:mod:`fblin_gym.benchmark.runs` (``model.zip``, ``vecnormalize.json``, ``config.json``).
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np

from fblin_gym._validate import as_float
from fblin_gym.benchmark.conditions import base_model, observer_model
from fblin_gym.benchmark.runs import (
    MODEL_FILE,
    NORMALISER_FILE,
    RUN_FORMAT,
    read_run_config,
    read_run_json,
    write_normaliser,
    write_run_config,
)
from fblin_gym.envs import env_spec
from fblin_gym.envs.wrappers import ACTION_MODES, ResidualLaw

from .config import ALGOS, CommonArgs
from .observers import ObsNormaliser, build_observer
from .train_env import make_base_factory

__all__ = ["SB3Agent", "deterministic_actions",
           "load_sb3_agent", "make_sb3", "policy_spec", "save_artifacts", "versions"]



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

    information: dict | None = None
    """What the observer and the base law know about the plant (set by
    :func:`load_sb3_agent`; :mod:`fblin_gym.benchmark.conditions`)."""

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
        self._lstm_state = None  # a recurrent policy's hidden state (None: not started)
        self._law = (ResidualLaw(base, self.action_scale, self.n_envs, layout, np.inf)
                     if base is not None else None)
        self.config = {"agent": name, "action_mode": action_mode,
                       "action_scale": self.action_scale}
        if base is not None:
            self.config["base"] = dict(getattr(base, "config", None) or
                                       {"agent": type(base).__name__})
        if observer is not None:
            self.config["observer"] = {"dim": extra, "labels": list(observer.labels)}

    def policy_action(self, observation: np.ndarray, episode_start=None) -> np.ndarray:
        """Normalised policy action for policy observations, (n_envs, obs_dim) → (n_envs, 1).

        A recurrent policy (RecurrentPPO's LSTM) keeps its hidden state per row, reset in
        the rows flagged by ``episode_start``.
        """
        policy = getattr(self.model, "policy", self.model)
        obs_n = self.normaliser(observation)
        if getattr(policy, "lstm_actor", None) is not None:  # sb3-contrib recurrent policy
            start = (np.zeros(self.n_envs, dtype=bool) if episode_start is None
                     else np.asarray(episode_start, dtype=bool).reshape(self.n_envs))
            if self._lstm_state is None:
                start = np.ones(self.n_envs, dtype=bool)
            a, self._lstm_state = policy.predict(obs_n, state=self._lstm_state,
                                                 episode_start=start, deterministic=True)
        else:
            a = deterministic_actions(policy, obs_n)
        return np.asarray(a, dtype=np.float64).reshape(self.n_envs, 1)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """Plant inputs for raw observations, shape (n_envs, obs_dim) → (n_envs, 1).

        The base law, the observer and a recurrent policy keep their own state, reset in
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
        a = np.clip(self.policy_action(pobs, episode_start), -1.0, 1.0)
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


MAX_ZIP_MEMBER_BYTES = 64 * 1024 * 1024
"""Largest ``policy.pth`` read from a model zip."""


def policy_spec(algo: str, args: dict) -> dict:
    """How to rebuild a trained policy: SB3 policy class and JSON ``policy_kwargs``.

    Stored in ``config.json`` as ``policy`` (runs saved before it existed are rebuilt from
    their ``args``: ``net_arch`` and, for PPO, ``log_std_init``).
    """
    kw = {"net_arch": [int(x) for x in args.get("net_arch", [64, 64])]}
    if algo in ("ppo", "rppo") and "log_std_init" in args:
        kw["log_std_init"] = float(args["log_std_init"])
    if algo in ("ppo", "sac") and args.get("use_sde"):
        kw["use_sde"] = True
    if algo == "rppo":
        kw["lstm_hidden_size"] = int(args.get("lstm_hidden_size", 64))
        return {"class": "MlpLstmPolicy", "policy_kwargs": kw}
    return {"class": "MlpPolicy", "policy_kwargs": kw}


MAX_LAYERS = 8
"""Most hidden layers a policy file may ask for (``net_arch``), checked before building."""

MAX_PARAMETERS = 4_000_000
"""Most weights of one network (actor or critic) of a policy file, checked before building:
the committed policies have ≈ 70 000 ([256, 256]); ``[4096] * 8`` would have 10⁸ and run
for minutes per evaluation."""


def _n_parameters(obs_dim: int, net: list[int]) -> int:
    """Weights and biases of an MLP ``obs_dim → net… → 1`` (one network of the policy)."""
    sizes = [obs_dim, *net, 1]
    return sum((a + 1) * b for a, b in itertools.pairwise(sizes))


def _build_policy(algo: str, obs_dim: int, pspec: dict):
    """A fresh SB3 policy with the training architecture (weights loaded separately)."""
    from gymnasium import spaces

    want = "MlpLstmPolicy" if algo == "rppo" else "MlpPolicy"
    if pspec.get("class") != want:
        raise ValueError(f"policy class must be {want!r}, got {pspec.get('class')!r}")
    kw = pspec.get("policy_kwargs", {})
    allowed = {"net_arch", "log_std_init", "use_sde"} | (
        {"lstm_hidden_size"} if algo == "rppo" else set())
    if not isinstance(kw, dict) or set(kw) - allowed:
        names = ("net_arch, log_std_init, use_sde and lstm_hidden_size" if algo == "rppo"
                 else "net_arch, log_std_init and use_sde")
        raise ValueError(f"policy_kwargs may hold {names} only, got {kw!r}"[:300])
    sde = {"use_sde": True} if kw.get("use_sde") is True else {}
    net = kw.get("net_arch", [64, 64])
    if not (isinstance(net, list) and 1 <= len(net) <= MAX_LAYERS
            and all(isinstance(x, int) and not isinstance(x, bool) and 1 <= x <= 4096
                    for x in net)):
        raise ValueError(f"net_arch must be a list of 1 to {MAX_LAYERS} layer sizes in "
                         f"[1, 4096], got {net!r}"[:300])
    n_par = _n_parameters(obs_dim, net)
    if n_par > MAX_PARAMETERS:
        raise ValueError(f"net_arch {net!r} gives networks of {n_par} weights, more than the "
                         f"budget of {MAX_PARAMETERS}")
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
    if algo == "rppo":
        from sb3_contrib.ppo_recurrent import MlpLstmPolicy

        hidden = kw.get("lstm_hidden_size", 64)
        if not (isinstance(hidden, int) and not isinstance(hidden, bool) and
                1 <= hidden <= 4096):
            raise ValueError(f"lstm_hidden_size must be an integer in [1, 4096], got "
                             f"{hidden!r}"[:200])
        extra = {"log_std_init": float(kw["log_std_init"])} if "log_std_init" in kw else {}
        return MlpLstmPolicy(obs_space, act_space, lr, net_arch=list(net),
                             lstm_hidden_size=hidden, **extra)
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


# observation statistics a trained VecNormalize can have (SB3: epsilon 1e-8, clip_obs 10);
# beyond them a policy sees saturated or meaningless inputs
_STATS_RANGES = {"epsilon": (1e-12, 1.0), "clip_obs": (1e-2, 1e6), "count": (0.0, 1e15)}
_MAX_MEAN, _MAX_VAR = 1e12, 1e24


def _check_statistics(norm: ObsNormaliser, where: Path) -> None:
    """Refuse observation statistics no training of an fblin_gym policy gives."""
    for k, (lo, hi) in _STATS_RANGES.items():
        v = getattr(norm, k)
        if not lo <= v <= hi:
            raise ValueError(f"{where}: {k} must be in [{lo:g}, {hi:g}], got {v:g}")
    m, v = float(np.max(np.abs(norm.mean))), float(np.max(norm.var))
    if m > _MAX_MEAN:
        raise ValueError(f"{where}: mean has an entry of magnitude {m:.3g} > {_MAX_MEAN:g}")
    if v > _MAX_VAR:
        raise ValueError(f"{where}: var has an entry of {v:.3g} > {_MAX_VAR:g}")


def _check_tensors(state: dict, policy, path: Path) -> None:
    """Every tensor of ``policy.pth`` has the dtype of the policy's own (never cast)."""
    own = policy.state_dict()
    for name, t in state.items():
        want = own.get(name)
        if want is not None and t.dtype != want.dtype:
            raise ValueError(f"model file {path}: policy.pth tensor {name!r} is {t.dtype}, "
                             f"the policy's is {want.dtype} (a cast would change the "
                             "weights)")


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
        path = path / MODEL_FILE
    if not path.exists():
        raise ValueError(f"model file not found: {path}")
    cfg = read_run_config(path.parent)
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
    norm = ObsNormaliser.from_dict(read_run_json(path.parent / NORMALISER_FILE,
                                                 "observation statistics"))
    _check_statistics(norm, path.parent / NORMALISER_FILE)
    spec = env_spec(spec)
    if scale > spec.u_max:
        raise ValueError(f"{path.parent / 'config.json'}: action.scale = {scale:g} exceeds the "
                         f"action bound u_max = {spec.u_max:g} of {spec.env_id} (a unit "
                         "action would be clipped)")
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
    _check_tensors(state, policy, path)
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
    # what the observer and the base law know about the plant (the privileged-observer rule)
    agent.information = {"observer_model": observer_model(obs_cfg),
                         "base_model": base_model(agent.config)}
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

    In the format of :mod:`fblin_gym.benchmark.runs`.  ``config.json`` is written last, so
    a folder whose config says ``"status": "done"`` holds a complete run.  It names the
    base law and the observer (``base``, ``observer``): the ``sb3`` agent rebuilds them
    from these entries; ``privileged_training`` lists what the run used in training only
    (:meth:`CommonArgs.privileged_training`).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / "model.tmp.zip"
    model.save(tmp, exclude=["replay_buffer"])
    os.replace(tmp, out_dir / MODEL_FILE)
    write_normaliser(out_dir, normaliser.to_dict())
    cfg = {"format": RUN_FORMAT, "algo": algo, "env_id": args.env_id,
           "env_kwargs": args.env_kwargs(),
           "action": {"mode": args.action_mode, "scale": float(args.action_scale)},
           "base": args.base_spec(), "observer": args.observer_spec(),
           "policy": policy_spec(algo, dataclasses.asdict(args)),
           "obs_dim": normaliser.obs_dim, "args": dataclasses.asdict(args),
           "privileged_training": args.privileged_training(),
           "versions": versions(), **(extra or {})}
    write_run_config(out_dir, cfg)
