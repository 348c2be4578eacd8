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
import itertools
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path

import fblin_gym.envs  # noqa: F401  (registers the environments)
from fblin_gym._files import (
    MAX_JSON_BYTES,
    check_depth,
    check_regular_file,
    parse_json,
    read_limited,
)
from fblin_gym._validate import as_bool, as_float, as_int, describe_range
from fblin_gym.agents import check_config, config_tags
from fblin_gym.envs import env_spec
from fblin_gym.envs.registration import env_name
from fblin_gym.envs.wrappers import ACTION_MODES

from ..cli import ArgumentParser, UsageError, one_line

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
MAX_SEED = 10**9
"""Largest ``seed`` of a run (its training episodes are seeded ``TRAIN_SEED_OFFSET + 1000 ·
seed + j``)."""
MAX_TIMESTEPS = 10**10
"""Largest step budget (``total_timesteps``, ``eval_freq``, …): about a year of training
at the measured ~300 steps/s."""
MAX_ENVS = 1024
"""Most sub-environments of a training or validation vector env."""
MAX_TASK_SAMPLES = 100_000_000
"""Most samples of a training or validation task (the environments' own limit)."""
MAX_CONFIG_BYTES = 1 << 20
"""Largest ``--config`` file (the committed ones are < 4 kB)."""


def arg_field(text: str, default, *, gt=None, ge=None, lt=None, le=None, **kw):
    """A dataclass field with an argparse help text and, for a number, its accepted range.

    The range (``gt``/``ge``/``lt``/``le``) is checked by :func:`parse_args` for values
    from the command line and from ``--config`` alike; a field redefined in a subclass
    (another default) keeps the range of the class that first gave one.
    """
    rng = {k: v for k, v in (("gt", gt), ("ge", ge), ("lt", lt), ("le", le)) if v is not None}
    meta = {"help": text, **({"range": rng} if rng else {})}
    return field(default=default, metadata=meta, **kw)


@dataclass
class CommonArgs:
    """Configuration shared by the PPO, SAC and TD3 scripts (see ``docs/rl.md``)."""

    env_id: str = arg_field("registered environment id (any fblin_gym id, or your own)",
                            "fblin_gym/Duffing-v0")
    seed: int = arg_field("seed of torch, numpy and the training episodes", 0, ge=0,
                          le=MAX_SEED)
    tag: str = arg_field("name tag of the run, after the algorithm in its folder name "
                         "('tuned' → td3-tuned_res-…; '' → none): keeps runs of another "
                         "configuration of the same algorithm, base law and env apart", "")
    total_timesteps: int = arg_field("environment steps (agent samples) to train", 200_000,
                                     ge=1, le=MAX_TIMESTEPS)
    action_mode: str = arg_field("'residual' (u = v + scale·a) or 'absolute' (u = scale·a)",
                                 "residual")
    action_scale: float = arg_field("plant input [N] per unit action", 0.2, gt=0)
    n_points: int = arg_field("outer samples per multisine period of a training episode "
                              "(1000 → 10 s, 10 000 agent steps)", 1000,
                         ge=4, le=MAX_TASK_SAMPLES)
    n_periods: int = arg_field("multisine periods per training episode", 1, ge=1,
                               le=MAX_TASK_SAMPLES)
    rms: float = arg_field("multisine RMS of the training task [N] (0: environment default)",
                           0.0, ge=0)
    n_envs: int = arg_field("parallel training environments (sub-environments of the vector "
                            "env)", 1, ge=1, le=MAX_ENVS)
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
    history: int = arg_field("samples of measurement/input history ('history' observer)", 10,
                            ge=1, le=10_000)
    reward: str = arg_field("training reward: 'tracking' (the environment's, from the "
                            "noise-free output) or 'relative-to-base' (minus the base law's "
                            "reward on the same episode, from a shadow copy of the training "
                            "environments; twice the stepping cost)", "tracking")
    smooth_penalty: float = arg_field("reward penalty per (a_t - a_{t-1})^2 of the normalised "
                                      "action (0: none): against a chattering residual",
                                      0.0, ge=0, le=1e6)
    gain_penalty: float = arg_field("reward penalty per a_t^2 of the normalised action "
                                    "(0: none): a low-gain residual", 0.0,
                                    ge=0, le=1e6)
    zero_init: bool = arg_field("zero the policy's output layer: the initial deterministic "
                                "action is a = 0 (the base law)", True)
    gamma: float = arg_field("discount factor (also used by the reward normalisation)", 0.99,
                             gt=0, le=1)
    learning_rate: float = arg_field("Adam learning rate", 3e-4, gt=0, le=1)
    net_arch: list = field(default_factory=lambda: [64, 64], metadata={
        "help": "hidden layer sizes of the policy and value networks"})
    norm_reward: bool = arg_field("normalise rewards with VecNormalize (observations always)",
                                  True)
    eval_freq: int = arg_field("environment steps between validations (0: none)", 50_000,
                               ge=0, le=MAX_TIMESTEPS)
    eval_points: int = arg_field("outer samples per period of the validation multisine "
                                 "(eval_realisations × 3 periods; 0 → the quick protocol's)", 0,
                                 ge=0, le=MAX_TASK_SAMPLES)
    eval_realisations: int = arg_field("realisations of a validation (one per sub-env)", 2,
                                     ge=1, le=MAX_ENVS)
    eval_plants: int = arg_field("perturbed tasks: validation plants drawn from the validation "
                                 "seed (the validation D_tot is their worst case)", 4,
                               ge=1, le=MAX_ENVS)
    eval_at_start: bool = arg_field("also validate before training (step 0: for a zero-"
                                    "initialised residual, the base law itself)", True)
    keep_best: bool = arg_field("save the policy with the best validation D_tot (else the last)",
                                True)
    torch_threads: int = arg_field("torch.set_num_threads (1: 2 threads ran 10× slower here)", 1,
                               ge=1, le=1024)
    progress: bool = arg_field("show a progress bar", True)
    final_eval: bool = arg_field("score the saved policy with the quick protocol at the end",
                                 True)
    out_dir: str = arg_field("artefact folder ('' → runs/rl/{run name}; pass "
                             "baselines/trained/{run name} to commit a run)", "")
    log_dir: str = arg_field("SB3 csv log folder ('' → runs/rl/{run name})", "")
    verbose: int = arg_field("SB3 verbosity", 0, ge=0, le=2)

    def base_spec(self) -> dict | None:
        """The base law as stored in ``config.json``: ``{agent, model, config}`` or None."""
        if not self.base_agent:
            return None
        if isinstance(self.base_config, dict):
            check_depth(self.base_config, "base_config")
            cfg = dict(self.base_config)
        else:  # duplicate keys and deep nesting refused, one line naming the field
            cfg = parse_json(self.base_config, "base_config") if self.base_config else {}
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

    def _validate_base_and_observer(self) -> None:
        """Raise ValueError for a base law or observer that cannot be built."""
        if self.base_agent and self.action_mode != "residual":
            raise ValueError("base_agent applies only to action_mode='residual'")
        if (self.base_model or self.base_config) and not self.base_agent:
            raise ValueError("base_model/base_config need base_agent")
        base = self.base_spec()  # validates base_config
        if base is not None:
            if self.base_agent == "sb3":
                raise ValueError("base_agent cannot itself be an sb3 policy")
            check_config(self.base_agent, base["config"])  # an unknown agent is named
        if self.base_agent and self.base_model:
            check_regular_file(resolve_file(self.base_model, REPO_ROOT), "base_model",
                               MAX_JSON_BYTES)
        if self.observer and self.observer_model not in ("exact-zoh", "task"):
            check_regular_file(resolve_file(self.observer_model, REPO_ROOT), "observer_model",
                               MAX_JSON_BYTES)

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
        self._validate_base_and_observer()
        # the training task as the environment will build it (rates, sizes, RMS bound)
        spec.with_overrides(**self.env_kwargs())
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


def _field_range(cls, name: str) -> dict:
    """The accepted range of field ``name`` (from the first class of the MRO giving one)."""
    for klass in cls.__mro__:
        f = getattr(klass, "__dataclass_fields__", {}).get(name)
        if f is not None and "range" in f.metadata:
            return dict(f.metadata["range"])
    return {}


def _parse_number(typ, rng: dict):
    """The argparse ``type`` of an int/float option: the message names the accepted range."""
    what = "an integer" if typ is int else "a real number"

    def conv(text: str):
        try:
            return typ(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be {what} ({describe_range(**rng)}), got {text!r}") from None
    conv.__name__ = typ.__name__
    return conv


def check_net_arch(name: str, net) -> list[int]:
    """``net_arch`` as a list of layer sizes within the budget of a policy file.

    The same bounds as a saved policy's (:data:`baselines.rl.policy.MAX_LAYERS`, sizes in
    [1, 4096], :data:`~baselines.rl.policy.MAX_PARAMETERS` weights between the hidden
    layers), so every run trained can be loaded again.
    """
    from .policy import MAX_LAYERS, MAX_PARAMETERS

    if not (isinstance(net, list) and 1 <= len(net) <= MAX_LAYERS):
        raise ValueError(f"{name} must be a list of 1 to {MAX_LAYERS} layer sizes in "
                         f"[1, 4096], got {net!r}"[:300])
    sizes = [as_int(f"{name}[{i}]", x, ge=1, le=4096) for i, x in enumerate(net)]
    n_par = sum((a + 1) * b for a, b in itertools.pairwise(sizes))
    if n_par > MAX_PARAMETERS:
        raise ValueError(f"{name} {sizes} gives networks of at least {n_par} weights, more "
                         f"than the budget of {MAX_PARAMETERS}")
    return sizes


def check_fields(args, source=None) -> None:
    """Check (and, for integers given as integral floats, convert) every field of ``args``.

    Each value must have its field's type (int, float, bool, str, or a list of layer sizes;
    ``base_config`` may also be a JSON object) and lie in its range (:func:`arg_field`).
    ``source`` maps a field name to where its value came from (``"--config FILE"``,
    ``"--seed"``), for the message.

    Raises
    ------
    UsageError
        The first field that fails, named with its source and accepted range.
    """
    cls = type(args)
    hints = typing.get_type_hints(cls)
    source = source or {}
    for f in dataclasses.fields(cls):
        value, typ, rng = getattr(args, f.name), hints[f.name], _field_range(cls, f.name)
        where = source.get(f.name, "")
        name = f"{where}: {f.name}" if where.startswith("--config") else (where or f.name)
        try:
            if typ is int:
                setattr(args, f.name, as_int(name, value, **rng))
            elif typ is float:
                as_float(name, value, **rng)  # the value itself is kept (1 stays 1)
            elif typ is bool:
                as_bool(name, value)
            elif typ is list:
                setattr(args, f.name, check_net_arch(name, value))
            elif not (isinstance(value, str) or (f.name == "base_config"
                                                 and isinstance(value, dict))):
                raise TypeError(f"{name} must be a string, got {value!r} "
                                f"({type(value).__name__})"[:300])
        except (TypeError, ValueError) as exc:
            raise UsageError(str(exc)) from None


def parse_args(cls, argv: list[str] | None = None, prog: str | None = None):
    """Build ``cls`` (a dataclass of documented fields) from the command line.

    ``--config FILE`` loads a JSON object of field values first (e.g. the ``args`` of a
    committed ``baselines/configs/rl_*.json``); explicit options override it.  Every value
    is checked (type, range, the fields' consistency) before anything runs.

    Parameters
    ----------
    cls : type
        Dataclass whose fields carry ``metadata["help"]``.
    argv : list of str, optional
        Arguments (default: ``sys.argv[1:]``).
    prog : str, optional
        Program name of messages (default: argparse's).

    Raises
    ------
    UsageError
        A bad ``--config`` file or field value, one line naming the file, the field and
        its accepted range (a ``ValueError``).  argparse's own errors (an unknown option,
        a value that is not a number) exit with status 2 after one line on stderr.
    """
    hints = typing.get_type_hints(cls)
    # The defaults are written into each help text (argparse's own default is None, so that
    # a value given on the command line can be told from one left to --config).
    parser = ArgumentParser(prog=prog, description=(cls.__doc__ or "").strip())
    parser.add_argument("--config", help="JSON file of field values (CLI options override)")
    options = {}
    for f in dataclasses.fields(cls):
        typ = hints[f.name]
        rng = _field_range(cls, f.name)
        conv = ({bool: _parse_bool, list: _parse_ints}.get(typ)
                or (_parse_number(typ, rng) if typ in (int, float) else typ))
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        shown = f"; {describe_range(**rng)}" if rng else ""
        opt = f"--{f.name.replace('_', '-')}"
        options[f.name] = opt
        parser.add_argument(opt, dest=f.name, type=conv,
                            default=None, help=f"{f.metadata.get('help', '')} "
                                               f"(default: {default}{shown})")
    ns = parser.parse_args(argv)
    values: dict = {}
    source: dict = {}
    if ns.config:
        values.update(_load_config_args(ns.config, cls))
        source.update(dict.fromkeys(values, f"--config {ns.config}"))
    given = {k: v for k, v in vars(ns).items() if k != "config" and v is not None}
    values.update(given)
    source.update({k: options[k] for k in given})
    args = cls(**values)
    check_fields(args, source)
    try:
        args.validate()
    except (TypeError, ValueError, FileNotFoundError) as exc:
        raise UsageError(str(exc)) from None
    return args


def _load_config_args(path: str, cls) -> dict:
    """The field values of a ``--config`` file: a JSON object, or one under ``"args"``."""
    where = f"--config {path}"
    try:
        raw = read_limited(path, MAX_CONFIG_BYTES, what="--config")
    except FileNotFoundError:
        raise UsageError(f"{where}: the file does not exist") from None
    except ValueError as exc:  # a directory, device, FIFO, /proc file, too big
        raise UsageError(one_line(exc)) from None
    except OSError as exc:
        raise UsageError(f"{where}: cannot be read ({exc.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise UsageError(f"{where}: not a UTF-8 text file (a JSON object of training fields "
                         "is needed)") from None
    try:
        data = parse_json(text, where)  # (NaN/Infinity: refused by field, below)
    except ValueError as exc:
        # (the JSON error's position only, never the file's content)
        raise UsageError(one_line(exc)) from None
    if isinstance(data, dict) and "args" in data:
        data = data["args"]
        where += ": args"
    if not isinstance(data, dict):
        raise UsageError(f"{where} must be a JSON object of training fields (or "
                         f"{{\"args\": {{...}}}}), got a JSON {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    bad = set(data) - names
    if bad:
        raise UsageError(f"{where}: unknown field(s) {sorted(bad)[:10]} for {cls.__name__}; "
                         f"accepted: {sorted(names)}"[:1000])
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
