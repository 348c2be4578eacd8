"""Registration of fblin_gym tasks with Gymnasium, and the look-up of a task's spec.

Every fblin_gym id is registered with the *same* entry points
(:class:`~fblin_gym.envs.core.LureEnv`, :class:`~fblin_gym.envs.core.LureVectorEnv`) and its
:class:`~fblin_gym.envs.spec.TaskSpec` as the ``spec`` keyword, so Gymnasium's registry is the
only registry: :func:`env_spec` reads ``gym.spec(id).kwargs["spec"]``, and an id registered
by a user with :func:`register_env` (or any id registered that way by another package) works
in ``gym.make``, ``gym.make_vec`` and every ``fblin-gym`` command.  Ids in Gymnasium's
``"module:env_id"`` form import ``module`` first, as ``gym.make`` does.

The benchmark suite is the ids tagged ``"benchmark"`` (:func:`benchmark_ids`).
"""

from __future__ import annotations

import importlib
import warnings

import gymnasium as gym

from .spec import TaskSpec

__all__ = ["ENTRY_POINT", "VECTOR_ENTRY_POINT", "benchmark_ids", "env_name", "env_spec",
           "register_all", "register_env", "register_spec", "registered_ids",
           "spec_with_env_kwargs", "split_module_prefix"]

ENTRY_POINT = "fblin_gym.envs.core:LureEnv"
VECTOR_ENTRY_POINT = "fblin_gym.envs.core:LureVectorEnv"


def _builtin_specs() -> tuple[TaskSpec, ...]:
    from .beam import BEAM, BEAM_IDEAL, BEAM_PERTURBED, BEAM_WIDE
    from .duffing import (
        DUFFING,
        DUFFING_FEEDTHROUGH,
        DUFFING_IDEAL,
        DUFFING_LOW_NOISE,
        DUFFING_PERTURBED,
        DUFFING_STRONG,
        DUFFING_WIDE,
    )

    # registration order = benchmark order on the leaderboards
    return (DUFFING, DUFFING_IDEAL, DUFFING_FEEDTHROUGH, BEAM, BEAM_IDEAL, DUFFING_PERTURBED,
            BEAM_PERTURBED, DUFFING_STRONG, DUFFING_WIDE, DUFFING_LOW_NOISE, BEAM_WIDE)


def register_spec(spec: TaskSpec, overwrite: bool = False) -> str:
    """Register ``spec`` under ``spec.env_id`` (idempotent for the same spec object).

    Raises
    ------
    ValueError
        If the id is taken by another spec or environment and ``overwrite`` is False.
    """
    if not isinstance(spec, TaskSpec):
        raise TypeError(f"spec must be a TaskSpec, got {type(spec).__name__}")
    env_id = spec.env_id
    if not env_id or env_id.count(":"):
        raise ValueError(f"a task spec needs an env_id like 'user/MyPlant-v0' (no ':'), got "
                         f"{env_id!r}")
    if env_id in gym.registry:
        old = gym.registry[env_id].kwargs.get("spec")
        if old is spec:
            return env_id
        if not overwrite:
            raise ValueError(f"environment id {env_id!r} is already registered; choose another "
                             "id or pass overwrite=True")
        del gym.registry[env_id]
    # No passive env checker: Gymnasium's PassiveEnvChecker marks its first reset/step as
    # checked before running it, so when that first call is rejected (bad options or action)
    # the wrapper is left without its reference data and the next step raises an unrelated
    # TypeError.  The environments are checked with gymnasium's check_env in the tests.
    gym.register(id=env_id, entry_point=ENTRY_POINT, vector_entry_point=VECTOR_ENTRY_POINT,
                 kwargs={"spec": spec}, disable_env_checker=True)
    return env_id


def register_all() -> None:
    """Register the built-in tasks (idempotent)."""
    from .frontier_plants import FRONTIER_PLANT_SPECS

    for spec in (*_builtin_specs(), *FRONTIER_PLANT_SPECS):
        if spec.env_id not in gym.registry:
            register_spec(spec)


def split_module_prefix(env_id: str) -> tuple[str | None, str]:
    """``"pkg.mod:ns/Name-v0"`` → ``("pkg.mod", "ns/Name-v0")``; no module → ``(None, id)``.

    Separates the module Gymnasium imports first; the namespace stays in the id (compare
    :func:`env_name`).
    """
    if not isinstance(env_id, str) or not env_id:
        raise TypeError(f"env_id must be a non-empty string, got {env_id!r}")
    module, sep, name = env_id.partition(":")
    if sep:
        if not module or not name or name.count(":"):
            raise ValueError(f"env_id must be 'ns/Name-vN' or 'module:ns/Name-vN', got "
                             f"{env_id!r}")
        return module, name
    return None, env_id


def env_name(env_id: str) -> str:
    """``"pkg.mod:ns/Name-v0"`` or ``"ns/Name-v0"`` → ``"Name-v0"``: module and namespace off.

    The short name of a task in file and folder names (records, leaderboard pages, RL
    runs); unlike :func:`split_module_prefix` it keeps neither part.
    """
    return str(env_id).split(":")[-1].split("/")[-1]


def registered_ids(tag: str | None = None) -> list[str]:
    """Ids of every registered fblin_gym task (those carrying a TaskSpec), optionally by tag."""
    out = []
    for env_id, gspec in gym.registry.items():
        spec = (gspec.kwargs or {}).get("spec")
        if isinstance(spec, TaskSpec) and (tag is None or tag in spec.tags):
            out.append(env_id)
    return out


def benchmark_ids() -> tuple[str, ...]:
    """The benchmark suite: ids tagged ``"benchmark"``, in registration order."""
    return tuple(registered_ids("benchmark"))


def env_spec(env_id) -> TaskSpec:
    """The :class:`TaskSpec` of a registered id (or of ``"module:id"``, importing module).

    A :class:`TaskSpec` passed in is returned as it is.

    Raises
    ------
    ValueError
        If the id is not registered with Gymnasium, or registered but not an fblin_gym
        task (the message lists the registered fblin_gym ids).
    ModuleNotFoundError
        If the module of a ``"module:id"`` cannot be imported.
    """
    if isinstance(env_id, TaskSpec):
        return env_id
    module, name = split_module_prefix(env_id)
    if module is not None:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as e:
            raise ModuleNotFoundError(f"{e}: cannot import {module!r} for environment id "
                                      f"{env_id!r}") from e
    if name not in gym.registry:
        raise ValueError(f"unknown environment id {name!r}; registered fblin_gym ids: "
                         f"{registered_ids()} (register your own with "
                         f"fblin_gym.register_env)")
    spec = (gym.registry[name].kwargs or {}).get("spec")
    if not isinstance(spec, TaskSpec):
        raise ValueError(f"environment id {name!r} is registered with Gymnasium but is not an "
                         f"fblin_gym task (no TaskSpec); fblin_gym ids: {registered_ids()}")
    return spec


def spec_with_env_kwargs(env, env_kwargs=None, caller: str = "this function") -> TaskSpec:
    """The spec of ``env`` with a deprecated ``env_kwargs`` argument of ``caller`` applied.

    The functions that run a task take a spec that already carries its overrides
    (``env_spec(id).with_overrides(**kw)``); their ``env_kwargs`` keyword still works and
    is applied here, once, with a ``DeprecationWarning``.
    """
    spec = env_spec(env)
    if env_kwargs:
        warnings.warn(f"{caller}(env_kwargs=...) is deprecated: pass the task as "
                      f"env_spec(id).with_overrides(**env_kwargs)", DeprecationWarning,
                      stacklevel=3)
        spec = spec.with_overrides(**dict(env_kwargs))
    return spec


def register_env(env_id: str, plant=None, like: str | TaskSpec = "fblin_gym/Duffing-v0",
                 overwrite: bool = False, **overrides) -> TaskSpec:
    """Register a new task for your own plant, copying everything else from ``like``.

    Rates, noise, bounds, the default task, the protocols and the baseline tuning are
    copied from the spec of ``like``; ``overrides`` change any of them (the keywords of
    :meth:`~fblin_gym.envs.spec.TaskSpec.with_overrides`, or spec fields such as
    ``protocols``, ``ident``, ``tuning``, ``tags``, ``default_model``, ``ideal``,
    ``description``).  The identification protocol's order and basis are derived from the
    new plant.  With a new plant, ``like``'s default model (fitted to another plant) is
    dropped unless ``default_model`` is given.

    Parameters
    ----------
    env_id : str
        New id, e.g. ``"user/TwoMass-v0"`` (Gymnasium's ``[namespace/]Name-vN`` form).
    plant : Plant or PlantFamily, optional
        The plant (a :class:`~fblin_gym.systems.plant.Plant`: ``LureSystem``, ``BeamPlant``
        or a type with a registered kernel), or a family (its parameters become
        ``gym.make`` keywords); default: ``like``'s.
    like : str or TaskSpec
        The task to copy.
    overwrite : bool
        Replace an existing registration of ``env_id``.
    **overrides

    Returns
    -------
    TaskSpec
        The registered spec (also ``fblin_gym.env_spec(env_id)``).

    Examples
    --------
    >>> import gymnasium as gym
    >>> import fblin_gym
    >>> from fblin_gym.systems import duffing
    >>> spec = fblin_gym.register_env("doc/SoftDuffing-v0", duffing(kc=5e7), overwrite=True)
    >>> env = gym.make("doc/SoftDuffing-v0")
    >>> env.unwrapped.task_spec.plant.E[1, 1]
    np.float64(-50000000.0)
    """
    import dataclasses

    from ..systems.family import PlantFamily
    from ..systems.plant import missing_members

    base = env_spec(like)
    _, name = split_module_prefix(env_id)
    if name != env_id:
        raise ValueError(f"register_env takes a plain id ('ns/Name-vN'), got {env_id!r}")
    spec_fields = {"protocols", "ident", "tuning", "tags", "default_model", "ideal",
                   "description", "reference"}
    direct = {k: overrides.pop(k) for k in list(overrides) if k in spec_fields}
    changes: dict = {"env_id": env_id, "overrides": {}}
    if plant is not None:
        if isinstance(plant, PlantFamily):  # the plant is derived from the family
            changes.update(plant=None, family=plant, plant_params=dict(plant.params))
        elif not missing_members(plant):
            changes.update(plant=plant, family=None, plant_params={})
        else:
            raise TypeError(f"plant must be a LureSystem, a BeamPlant or a PlantFamily (or "
                            f"implement fblin_gym.systems.Plant), got {type(plant).__name__} "
                            f"without {missing_members(plant)}")
        changes["default_model"] = None
        changes["reference"] = {}
    tags = set(base.tags) - {"benchmark"} | {"user"}
    changes["tags"] = frozenset(tags)
    changes.update(direct)
    if "tags" in direct:
        changes["tags"] = frozenset(direct["tags"])
    spec = dataclasses.replace(base, **changes)
    if overrides:
        spec = spec.with_overrides(**overrides)
        spec = dataclasses.replace(spec, overrides={}, env_id=env_id)
    register_spec(spec, overwrite=overwrite)
    return spec
