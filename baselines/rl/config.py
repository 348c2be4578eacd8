"""Configuration of an RL run: the shared fields, the command line and the run's name.

* :class:`CommonArgs` — the configuration fields every algorithm shares (documented;
  :func:`parse_args` builds an argparse parser from any such dataclass, ``--config FILE``
  loads a JSON object of field values first).
* :func:`run_name` — the run's folder name, from the algorithm, tag, action law,
  observer, environment and seed.
* The repository paths runs are read from and written to, and the seeds of the training
  episodes (:func:`train_seed`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path

import fblin_gym.envs  # noqa: F401  (registers the environments)
from fblin_gym.agents import config_tags
from fblin_gym.envs import env_spec
from fblin_gym.envs.registration import env_name
from fblin_gym.envs.wrappers import ACTION_MODES

__all__ = ["ALGOS", "OBSERVERS", "REPO_ROOT", "REWARDS", "RUNS_DIR", "TRAINED_DIR",
           "TRAIN_SEED_OFFSET", "VEC_ENVS", "CommonArgs", "arg_field", "parse_args",
           "resolve_file", "run_name", "train_seed"]

REPO_ROOT = Path(__file__).resolve().parents[2]
TRAINED_DIR = REPO_ROOT / "baselines" / "trained"
RUNS_DIR = Path("runs") / "rl"
"""Default artefact and log folder of a run: ``runs/rl/{run}`` (relative to the cwd)."""
ALGOS = ("ppo", "sac", "td3", "rppo")  # rppo: sb3-contrib's RecurrentPPO (LSTM policy)
OBSERVERS = ("", "ukf", "ukf-err", "err", "history", "ukf+history", "ukf-err+history",
             "err+history")
VEC_ENVS = ("native", "dummy")
REWARDS = ("tracking", "relative-to-base")
"""The ``reward`` options (:mod:`baselines.rl.rewards`): the environment's reward, or that
minus the base law's on the same episode."""
# Training episodes draw their phases from seeds far from the evaluation seeds
# (protocol seed 0 → sub-environments 0, 1, …; periodic validation
# baselines.rl.callbacks.VALIDATION_SEED …).
TRAIN_SEED_OFFSET = 100_000


def arg_field(text: str, default, **kw):
    """A dataclass field with an argparse help text."""
    return field(default=default, metadata={"help": text}, **kw)


@dataclass
class CommonArgs:
    """Configuration shared by the PPO, SAC and TD3 scripts (see ``docs/rl.md``)."""

    env_id: str = arg_field("environment id (fblin_gym/Duffing-v0 or fblin_gym/DuffingIdeal-v0)",
                            "fblin_gym/Duffing-v0")
    seed: int = arg_field("seed of torch, numpy and the training episodes", 0)
    tag: str = arg_field("name tag of the run, after the algorithm in its folder name "
                         "('tuned' → td3-tuned_res-…; '' → none): keeps runs of another "
                         "configuration of the same algorithm, base law and env apart", "")
    total_timesteps: int = arg_field("environment steps (agent samples) to train", 200_000)
    action_mode: str = arg_field("'residual' (u = v + scale·a) or 'absolute' (u = scale·a)",
                                 "residual")
    action_scale: float = arg_field("plant input [N] per unit action", 0.2)
    n_points: int = arg_field("outer samples per multisine period of a training episode "
                              "(1000 → 10 s, 10 000 agent steps)", 1000)
    n_periods: int = arg_field("multisine periods per training episode", 1)
    rms: float = arg_field("multisine RMS of the training task [N] (0: environment default)", 0.0)
    n_envs: int = arg_field("parallel training environments (sub-environments of the vector "
                            "env)", 1)
    vec_env: str = arg_field("'native' (one compiled call per batch step, baselines/rl/vec_env.py) "
                             "or 'dummy' (SB3's DummyVecEnv of single envs)", "native")
    base_agent: str = arg_field("residual mode: registered agent of the base law u_base "
                                "(fl-physics, fl-physics-ukf, mpc-ukf, …); '' → u_base = v",
                                "")
    base_model: str = arg_field("model file of the base agent ('' → the agent's default)", "")
    base_config: str = arg_field("JSON object of the base agent's configuration ('' → {})", "")
    observer: str = arg_field("observer features appended to the observation: '', 'ukf' "
                              "(UKF state and output), 'ukf-err' (also the tracking errors "
                              "y_ref - ŷ and their slope), 'err' (those errors from the true "
                              "state: Ideal tasks), 'history' (past measurements and inputs), "
                              "or '+' combinations (ukf+history, ukf-err+history, err+history)",
                              "")
    observer_model: str = arg_field("UKF model: 'exact-zoh' (nominal plant, physical "
                                    "coordinates), 'task' (the task's identified model) or a "
                                    "model file", "exact-zoh")
    history: int = arg_field("samples of measurement/input history ('history' observer)", 10)
    reward: str = arg_field("training reward: 'tracking' (the environment's, from the "
                            "noise-free output) or 'relative-to-base' (minus the base law's "
                            "reward on the same episode, from a shadow copy of the training "
                            "environments; twice the stepping cost)", "tracking")
    smooth_penalty: float = arg_field("reward penalty per (a_t - a_{t-1})^2 of the normalised "
                                      "action (0: none): against a chattering residual",
                                      0.0)
    gain_penalty: float = arg_field("reward penalty per a_t^2 of the normalised action "
                                    "(0: none): a low-gain residual", 0.0)
    zero_init: bool = arg_field("zero the policy's output layer: the initial deterministic "
                                "action is a = 0 (the base law)", True)
    gamma: float = arg_field("discount factor (also used by the reward normalisation)", 0.99)
    learning_rate: float = arg_field("Adam learning rate", 3e-4)
    net_arch: list = field(default_factory=lambda: [64, 64], metadata={
        "help": "hidden layer sizes of the policy and value networks"})
    norm_reward: bool = arg_field("normalise rewards with VecNormalize (observations always)",
                                  True)
    eval_freq: int = arg_field("environment steps between validations (0: none)", 50_000)
    eval_points: int = arg_field("outer samples per period of the validation multisine "
                                 "(eval_realisations × 3 periods; 0 → the quick protocol's)", 0)
    eval_realisations: int = arg_field("realisations of a validation (one per sub-env)", 2)
    eval_plants: int = arg_field("perturbed tasks: validation plants drawn from the validation "
                                 "seed (the validation D_tot is their worst case)", 4)
    eval_at_start: bool = arg_field("also validate before training (step 0: for a zero-"
                                    "initialised residual, the base law itself)", True)
    keep_best: bool = arg_field("save the policy with the best validation D_tot (else the last)",
                                True)
    torch_threads: int = arg_field("torch.set_num_threads (1: 2 threads ran 10× slower here)", 1)
    progress: bool = arg_field("show a progress bar", True)
    final_eval: bool = arg_field("score the saved policy with the quick protocol at the end",
                                 True)
    out_dir: str = arg_field("artefact folder ('' → runs/rl/{run name}; pass "
                             "baselines/trained/{run name} to commit a run)", "")
    log_dir: str = arg_field("SB3 csv log folder ('' → runs/rl/{run name})", "")
    verbose: int = arg_field("SB3 verbosity", 0)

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

    def privileged_training(self) -> list[str]:
        """Information the run uses in training only (never at run time).

        The reward compares the noise-free output ``y_true`` with the target (the
        environment's reward); ``relative-to-base`` also uses the base law's noise-free
        output on the same episode.
        """
        from fblin_gym.benchmark.conditions import Y_TRUE_REWARD

        out = [Y_TRUE_REWARD]
        if self.reward == "relative-to-base":
            out.append("reward relative to the base law's noise-free tracking error on the "
                       "same episode")
        return out

    def env_kwargs(self) -> dict:
        """``gym.make`` keyword arguments of the training task."""
        kw = {"n_points": int(self.n_points), "n_periods": int(self.n_periods)}
        if self.rms > 0:
            kw["rms"] = float(self.rms)
        return kw

    def _validate_reward(self) -> None:
        """Raise ValueError for out-of-range reward options."""
        if self.reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {self.reward!r}")
        if self.reward == "relative-to-base" and self.action_mode != "residual":
            raise ValueError("reward 'relative-to-base' needs action_mode='residual' (the "
                             "base law is a = 0)")
        for name in ("smooth_penalty", "gain_penalty"):
            if not float(getattr(self, name)) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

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
        self._validate_reward()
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
    env = env_name(args.env_id).split("-")[0].lower()  # fblin_gym/DuffingIdeal-v0 → duffingideal
    return "_".join([*parts, env, f"s{args.seed}"])



def resolve_file(path: str | None, *roots: Path) -> str | None:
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


def train_seed(args: CommonArgs) -> int:
    """Seed of training sub-environment 0."""
    return TRAIN_SEED_OFFSET + 1000 * int(args.seed)
