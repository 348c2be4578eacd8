"""The agent registry: names → factories, for ``fblin-gym evaluate --agent NAME``.

A factory builds an agent for the environment it will act on::

    make(spec, n_envs, model=None, **config) -> agent

``spec`` is that environment's :class:`~fblin_gym.envs.spec.TaskSpec` *with its overrides
applied* (``venv.unwrapped.task_spec``), never a registered id looked up again, so a
``gym.make``/``--env`` override of the noise, the rates or the plant reaches the agent.
``agent`` follows stable-baselines3's ``predict(obs, state, episode_start, deterministic)``
protocol on a batch of observations (:mod:`fblin_gym.benchmark.open_loop`).  The accepted
``config`` keys are the factory's keyword parameters; unknown keys are rejected with the
list of accepted ones.

Agents come from :func:`register_agent` calls and from the ``fblin_gym.agents``
entry-point group, so any installed package can add agents without fblin_gym importing it::

    # pyproject.toml of your package
    [project.entry-points."fblin_gym.agents"]
    my-agent = "mypkg.agents:MY_AGENT"      # an AgentEntry, or a factory function

The reference baselines of this repository (``baselines/``) register this way.
"""

from __future__ import annotations

import importlib
import inspect
import json
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata

__all__ = ["ENTRY_POINT_GROUP", "AgentEntry", "agent_names", "check_config", "config_tags",
           "get_agent", "make_agent", "register_agent"]

ENTRY_POINT_GROUP = "fblin_gym.agents"


@dataclass(frozen=True)
class AgentEntry:
    """One registered agent.

    Attributes
    ----------
    name : str
        Registry name (``--agent NAME``).
    factory : str or callable
        ``make(spec, n_envs, model=None, **config)`` or its import string ``"module:attr"``
        (imported on first use, so optional dependencies load only when needed).
    description : str
        One line for ``fblin-gym list``.
    needs_model : bool
        Whether ``--model`` is required.
    """

    name: str
    factory: str | Callable
    description: str = ""
    needs_model: bool = False

    def load(self) -> Callable:
        """The factory function (importing it if given as a string)."""
        f = self.factory
        if isinstance(f, str):
            mod, _, attr = f.partition(":")
            if not mod or not attr:
                raise ValueError(f"agent {self.name!r}: factory must be 'module:attr', got {f!r}")
            try:
                f = getattr(importlib.import_module(mod), attr)
            except ModuleNotFoundError as exc:
                raise _missing(self.name, exc) from None
        if not callable(f):
            raise TypeError(f"agent {self.name!r}: factory {f!r} is not callable")
        return f

    def config_keys(self) -> list[str] | None:
        """Accepted configuration keys (None: the factory takes any ``**config``)."""
        sig = inspect.signature(self.load())
        params = list(sig.parameters.values())[2:]  # after spec, n_envs
        if any(p.kind is p.VAR_KEYWORD for p in params):
            return None
        return sorted(p.name for p in params if p.name != "model"
                      and p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD))


_REGISTRY: dict[str, AgentEntry] = {}
_ENTRY_POINTS_LOADED = False


def register_agent(name: str, factory, description: str = "", needs_model: bool = False,
                   overwrite: bool = False) -> AgentEntry:
    """Register an agent factory under ``name`` (see the module docstring)."""
    if not isinstance(name, str) or not name or any(c.isspace() for c in name):
        raise ValueError(f"agent name must be a non-empty string without spaces, got {name!r}")
    if name in _REGISTRY and not overwrite and _REGISTRY[name].factory != factory:
        raise ValueError(f"agent {name!r} is already registered; pass overwrite=True")
    entry = AgentEntry(name, factory, description, bool(needs_model))
    _REGISTRY[name] = entry
    return entry


def _load_entry_points() -> None:
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return
    _ENTRY_POINTS_LOADED = True
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in _REGISTRY:
            continue
        obj = ep.load()
        if isinstance(obj, AgentEntry):
            _REGISTRY[ep.name] = obj if obj.name == ep.name else AgentEntry(
                ep.name, obj.factory, obj.description, obj.needs_model)
        elif callable(obj):
            doc = (inspect.getdoc(obj) or "").split("\n")[0]
            _REGISTRY[ep.name] = AgentEntry(ep.name, obj, doc)
        else:
            raise TypeError(f"entry point {ep.name!r} of {ENTRY_POINT_GROUP!r} must be an "
                            f"AgentEntry or a factory, got {type(obj).__name__}")


def agent_names() -> list[str]:
    """Registered agent names (built-in, registered and from entry points)."""
    _load_entry_points()
    return sorted(_REGISTRY)


def get_agent(name: str) -> AgentEntry:
    """The :class:`AgentEntry` of ``name`` (``ValueError`` listing the names if unknown)."""
    _load_entry_points()
    if name not in _REGISTRY:
        raise ValueError(f"unknown agent {name!r}; available: {agent_names()}")
    return _REGISTRY[name]


def check_config(name: str, config: dict) -> None:
    """Raise ``ValueError`` if ``config`` has keys the factory of ``name`` does not accept."""
    keys = get_agent(name).config_keys()
    if keys is None:
        return
    bad = sorted(set(config) - set(keys))
    if bad:
        raise ValueError(f"agent {name!r} does not accept configuration key(s) {bad}; "
                         f"accepted: {keys if keys else 'none'}")


def make_agent(name: str, spec, n_envs: int, model=None, **config):
    """Build agent ``name`` for ``n_envs`` sub-environments of the task ``spec``.

    Parameters
    ----------
    name : str
        Registered agent name.
    spec : TaskSpec or str
        The spec of the environment the agent acts on (an id is looked up).
    n_envs : int
    model : str, Path or object, optional
        Model file or object (required when the agent ``needs_model``).
    **config
        Agent configuration (its factory's keyword parameters).
    """
    from .envs import env_spec

    entry = get_agent(name)
    if entry.needs_model and model is None:
        raise ValueError(f"agent {name!r} needs a model (--model FILE)")
    check_config(name, config)
    factory = entry.load()
    try:
        return factory(env_spec(spec), n_envs, model=model, **config)
    except ModuleNotFoundError as exc:  # an optional dependency imported by the factory
        raise _missing(name, exc) from None


def _missing(agent: str, exc: ModuleNotFoundError) -> ModuleNotFoundError:
    """``exc`` with the extra that installs the missing module named."""
    from ._extras import install_hint

    if exc.name is None or "pip install" in str(exc):
        return exc
    return ModuleNotFoundError(f"agent {agent!r} needs the {exc.name!r} module, which is not "
                               f"installed: {install_hint(exc.name)}", name=exc.name)


def _register_builtin() -> None:
    register_agent("open-loop", "fblin_gym.benchmark.open_loop:make_open_loop",
                   "u = v (no control): the reference every score is measured against")


_register_builtin()


def config_tags(config: dict) -> list[str]:
    """Name parts of an agent configuration, as labels and run folders carry them.

    ``{"kc_scale": 0.8, "kq_scale": 0.8}`` → ``["kc0.8", "kq0.8"]`` (sorted keys, a
    ``_scale`` suffix and underscores dropped, floats in ``%g``; characters other than
    letters, digits, ``.`` and ``+`` removed, so a part never makes a path).
    """
    tags = []
    for key in sorted(config):
        value = config[key]
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            value = json.dumps(value, sort_keys=True)
        elif isinstance(value, float):
            value = f"{value:g}"
        tag = f"{key.removesuffix('_scale').replace('_', '')}{value}"
        tags.append("".join(c if c.isalnum() or c in ".+" else "" for c in tag))
    return tags
