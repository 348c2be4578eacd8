"""The conditions of a leaderboard entry in words, and the privileged-observer rule.

Every figure here is read from the result records (:mod:`~fblin_gym.benchmark.record_schema`);
nothing is typed by hand.

Run-time information
--------------------
A learned agent acts on its *base law* (``u = u_base + scale·a``) and may feed its policy
the features of an *observer* (a UKF, tracking errors, a measurement history).  What
each of them knows about the plant is its **information**:

* :data:`NOMINAL_PLANT` — the exact model of the task's nominal plant (its physical
  coefficients);
* ``assumed plant (kc ×0.8, kq ×0.8)`` (:func:`assumed_plant_label`) — the nominal plant with
  the coefficients a law was given on purpose wrong (a *handicap*);
* :data:`IDENTIFIED_MODEL` — the task's identified model, which every agent may use (it is
  identified from the task's own data);
* ``model file NAME`` (:func:`model_file_label`) — a given model file;
* None — no plant model (measurements, the target linear dynamics, the true state an Ideal
  task observes: what every agent of the task sees).

**The rule** (:func:`privileged_observer`): an observer may use only the identified model
or the plant its base law itself assumes.  A record whose observer uses another plant model
(for example the filter on the exact nominal plant while the base law's own filter runs on
its mis-modelled one) is marked :data:`PRIVILEGED_OBSERVER` and is not ranked.

New records store the information in ``agent.information`` (``observer_model``,
``base_model``, written by the agent); for older records it is derived from the agent's
recorded configuration (``agent.resolved_config``: ``observer_spec``, ``base_spec``,
``base``), so both give the same answer.

Training-time information (:func:`training_privileges`): information used only while
training — the reward computed from the noise-free output ``y_true`` (the environment's
reward), a critic that sees the true state — is allowed, and labelled
:data:`TRAINING_ONLY`.

Seeds that kept their base law (:func:`kept_base`): a zero-initialised residual whose
every validation was worse than step 0 saves step 0, the base law itself; its evaluation
then equals the base law's record (every reproduction-check figure equal within
:data:`KEPT_BASE_RTOL`).

Timing (:func:`timing`): ``metrics.agent_us_per_step`` is measured in one of two ways,
named by ``metrics.agent_time``: the wall time of the agent's ``predict`` calls, or, when
the agent ran compiled with the environment, the difference of two rollouts (clamped at
0, so a 0 means "below the resolution of that difference").  The pages show the two in
separately labelled columns and never a clamped 0.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

from .metrics import view

__all__ = [
    "COMPILED",
    "IDENTIFIED_MODEL",
    "KEPT_BASE_RTOL",
    "NOMINAL_PLANT",
    "PREDICT",
    "PRIVILEGED_OBSERVER",
    "PRIVILEGED_RULE",
    "TIMING_HEADERS",
    "TRAINING_ONLY",
    "Y_TRUE_REWARD",
    "assumed_plant_label",
    "base_law_text",
    "base_model",
    "base_record",
    "conditions_text",
    "is_learned",
    "kept_base",
    "model_file_label",
    "objective_text",
    "observer_model",
    "observer_text",
    "privileged_observer",
    "run_time_information",
    "timing",
    "timing_text",
    "training_privileges",
]

NOMINAL_PLANT = "nominal plant"
"""Information: the exact model of the task's nominal plant."""
IDENTIFIED_MODEL = "identified model"
"""Information: the task's identified model (allowed to every agent)."""
PRIVILEGED_OBSERVER = "privileged observer"
"""The flag of an entry whose observer uses information its base law lacks."""
PRIVILEGED_RULE = ("a learned agent's run-time observer uses a plant model its base law "
                   "lacks (privileged observer: only the identified model or the base law's "
                   "own assumed plant are allowed)")
"""The ranking rule of :func:`privileged_observer`, as stated on the pages."""
TRAINING_ONLY = "privileged in training only"
Y_TRUE_REWARD = "reward from the noise-free output y_true"
"""The training-time information of the environment's own reward."""
KEPT_BASE_RTOL = 1e-12
"""Relative tolerance of :func:`kept_base` (every compared figure; bitwise equal in practice)."""

PREDICT = "predict"
COMPILED = "compiled"
TIMING_HEADERS = {PREDICT: "µs/step, predict calls",
                  COMPILED: "µs/step, compiled loop (rollout difference)"}
"""Column headers of the two timing methods."""

_PHRASES = {
    "open-loop": "u = v",
    "fl-physics": "FL law on the measured output",
    "fl-physics-ukf": "FL law on the UKF-filtered output",
    "fl-io": "input-output linearisation",
    "fl-inverse": "one-step inverse of the identified model",
    "mpc-ukf": "MPC + UKF on the identified model",
    "mpc-ukf-robust": "MPC + joint UKF estimating the model error online, on the identified "
                      "model",
    "mpc-oracle": "MPC on the exact model with the true state",
    "nmpc": "nonlinear MPC + UKF on the identified model",
    "nmpc-oracle": "nonlinear MPC on the exact model with the true state",
}
_OBSERVER_PARTS = {
    "ukf": "UKF state and output",
    "ukf-err": "UKF state, output and tracking errors",
    "err": "tracking errors from the true state",
    "history": "measurement history",
}
_SCALES = (("kc_scale", "kc"), ("kq_scale", "kq"))


def _map(value) -> Mapping:
    """``value`` if it is a mapping, else an empty one (a malformed record field)."""
    return value if isinstance(value, Mapping) else {}


def _get(record: Mapping, path: str, default=None):
    node = record
    for part in path.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return default
        node = node[part]
    return node


def assumed_plant_label(kq_scale: float = 1.0, kc_scale: float = 1.0) -> str:
    """Information label of the nominal plant with scaled coefficients (exact: nominal)."""
    scales = {"kc": float(kc_scale), "kq": float(kq_scale)}
    if all(v == 1.0 for v in scales.values()):
        return NOMINAL_PLANT
    return "assumed plant (" + ", ".join(f"{k} ×{v:g}" for k, v in scales.items()
                                         if v != 1.0) + ")"


def model_file_label(path) -> str:
    """Information label of a model file (by its file name)."""
    p = Path(str(path))
    return f"model file {p.parent.name if p.name == 'model.zip' else p.name}"


def is_learned(record: Mapping) -> bool:
    """Whether a record scores a trained policy (it holds a ``training`` block)."""
    return bool(record.get("training"))


def observer_model(obs: Mapping | None) -> str | None:
    """The plant model an observer (``observer_spec``: ``kind``, ``model``) uses.

    None for no observer, a measurement history or true-state errors (they use the
    measurements and the target linear dynamics only).
    """
    if not isinstance(obs, Mapping):
        return None
    kinds = str(obs.get("kind") or "").split("+")
    if "ukf" not in kinds and "ukf-err" not in kinds:
        return None  # history, true-state errors: measurements and the target dynamics
    model = str(obs.get("model") or "exact-zoh")
    if model == "exact-zoh":
        return NOMINAL_PLANT
    if model == "task":
        return IDENTIFIED_MODEL
    return model_file_label(model)


def base_model(resolved: Mapping) -> str | None:
    """The plant model a learned agent's base law uses, from its configuration.

    ``resolved`` holds ``base`` (the base agent's own configuration) and ``base_spec``
    (``{"agent", "model", "config"}``), as ``agent.resolved_config`` records them.
    """
    resolved = _map(resolved)
    base = resolved.get("base")
    spec = _map(resolved.get("base_spec"))
    if not isinstance(base, Mapping):
        return None
    model = base.get("model")
    source = model.get("source") if isinstance(model, Mapping) else None
    if source == "exact ZOH of the assumed plant" or (
            model is None and any(k in base for k, _ in _SCALES)):
        try:
            return assumed_plant_label(base.get("kq_scale", 1.0), base.get("kc_scale", 1.0))
        except (TypeError, ValueError):
            return "assumed plant (coefficients not recorded)"
    if spec.get("model"):
        return model_file_label(spec["model"])
    if model is not None:
        return IDENTIFIED_MODEL
    return None


def run_time_information(record: Mapping) -> dict | None:
    """``{"observer_model", "base_model"}`` of a learned record (None for other records).

    ``agent.information`` where the record stores it, else derived from
    ``agent.resolved_config``.
    """
    if not is_learned(record):
        return None
    stored = _get(record, "agent.information")
    if isinstance(stored, Mapping) and "observer_model" in stored:
        return {"observer_model": stored.get("observer_model"),
                "base_model": stored.get("base_model")}
    rc = _map(_get(record, "agent.resolved_config"))
    return {"observer_model": observer_model(rc.get("observer_spec")),
            "base_model": base_model(rc)}


def privileged_observer(record: Mapping) -> str | None:
    """Why a record's run-time observer is privileged (None if it is not).

    The observer may use no plant model, the identified model, or the model its base law
    uses; any other plant model is information the base law lacks.
    """
    info = run_time_information(record)
    if info is None:
        return None
    obs, base = info["observer_model"], info["base_model"]
    if obs is None or obs == IDENTIFIED_MODEL or obs == base:
        return None
    lacks = f"its base law uses the {base}" if base else "its base law uses no plant model"
    return f"the observer uses the {obs}; {lacks}"


def training_privileges(record: Mapping) -> tuple[str, ...]:
    """Information a learned record's policy used only in training (empty for others).

    ``training.privileged`` where the record stores it; older records trained on the
    environment's reward, computed from the noise-free output (:data:`Y_TRUE_REWARD`).
    """
    if not is_learned(record):
        return ()
    stored = _get(record, "training.privileged")
    if isinstance(stored, list):
        return tuple(str(s) for s in stored)
    return (Y_TRUE_REWARD,)


# -- the base law and its record ---------------------------------------------------------


def _scale_text(cfg: Mapping) -> str:
    """The handicap of a physics law: ``kc, kq 20 % low``; '' if exact."""
    off = {}
    for key, name in _SCALES:
        v = cfg.get(key)
        if isinstance(v, int | float) and not isinstance(v, bool) and v != 1:
            pct = round(abs(1 - float(v)) * 100, 6)
            off.setdefault((f"{pct:g} %", "low" if v < 1 else "high"), []).append(name)
    return "; ".join(f"{', '.join(names)} {pct} {way}" for (pct, way), names in off.items())


def _law_text(agent: str, cfg: Mapping | None, model=None) -> str:
    cfg = dict(cfg or {})
    phrase = _PHRASES.get(agent)
    text = f"{agent} ({phrase})" if phrase else agent
    extra = [_scale_text(cfg)] if _scale_text(cfg) else []
    extra += [f"{k}={v if isinstance(v, str) else json.dumps(v)}"
              for k, v in sorted(cfg.items()) if k not in dict(_SCALES) and k != "seed"]
    if model:
        extra.append(model_file_label(model))
    return text + (" with " + "; ".join(extra) if extra else "")


def _base_spec(record: Mapping) -> dict | None:
    """``{"agent", "model", "config"}`` of a learned record's base law.

    The open loop for a residual on ``v``; None for an absolute policy or a record that
    is not learned.
    """
    if not is_learned(record):
        return None
    rc = _map(_get(record, "agent.resolved_config"))
    spec = rc.get("base_spec")
    if isinstance(spec, Mapping) and spec.get("agent"):
        return {"agent": str(spec["agent"]), "model": spec.get("model"),
                "config": dict(_map(spec.get("config")))}
    if rc.get("action_mode") == "residual":
        return {"agent": "open-loop", "model": None, "config": {}}
    return None


def base_law_text(record: Mapping) -> str:
    """The base law of a record in words (for a record that is not learned: the agent)."""
    if not is_learned(record):
        ag = _map(record.get("agent"))
        return _law_text(str(ag.get("name")), _map(ag.get("config")), None)
    spec = _base_spec(record)
    if spec is None:
        return "none (the policy sets u)"
    return _law_text(spec["agent"], spec["config"], spec.get("model"))


def base_record(records: Mapping[str, Mapping], record: Mapping) -> Mapping | None:
    """The record of a learned record's base law on the same task and protocol, if any.

    A record that is not learned, of the base law's agent and configuration (and model
    file, where the base names one); None if there is none or the record is not learned.
    """
    spec = _base_spec(record)
    if spec is None:
        return None
    for fname in sorted(records):
        cand = records[fname]
        ag = _map(cand.get("agent"))
        if (is_learned(cand) or cand.get("env_id") != record.get("env_id")
                or _map(cand.get("protocol")).get("name")
                != _map(record.get("protocol")).get("name")
                or cand.get("kind") != record.get("kind")
                or ag.get("name") != spec["agent"]
                or dict(_map(ag.get("config"))) != spec["config"]):
            continue
        if spec.get("model") and Path(str(ag.get("model") or "")).name != \
                Path(str(spec["model"])).name:
            continue
        return cand
    return None


def _same(a, b) -> bool:
    if a is None or b is None or isinstance(a, bool) or isinstance(b, bool):
        return a == b
    return math.isclose(float(a), float(b), rel_tol=KEPT_BASE_RTOL, abs_tol=0.0)


def _kept(record: Mapping, base: Mapping) -> bool:
    paths = [m.path for m in view("quick_check")]
    if not all(_same(_get(record, p), _get(base, p)) for p in paths):
        return False
    qa, qb = _get(record, "quick_check.values") or {}, _get(base, "quick_check.values") or {}
    return set(qa) == set(qb) and all(_same(qa[k], qb[k]) for k in qa)


def kept_base(records: Mapping[str, Mapping], members: Sequence[Mapping]) -> tuple | None:
    """``(n kept, n)``: the seeds of a learned row whose evaluation equals its base law's.

    Equal: every reproduction-check figure of the record and of its quick check within
    :data:`KEPT_BASE_RTOL` of the base law's record.  None if a member has no base-law
    record (an absolute policy, or a base law without an entry).
    """
    bases = [base_record(records, m) for m in members]
    if not members or any(b is None for b in bases):
        return None
    return sum(_kept(m, b) for m, b in zip(members, bases, strict=True)), len(members)


# -- the observer --------------------------------------------------------------------------


def observer_text(record: Mapping) -> str:
    """The observer of a learned record in words ('' for a record that is not learned)."""
    if not is_learned(record):
        return ""
    obs = _get(record, "agent.resolved_config.observer_spec")
    if not isinstance(obs, Mapping) or not obs.get("kind"):
        return "none (the raw observation)"
    parts = []
    for kind in str(obs["kind"]).split("+"):
        text = _OBSERVER_PARTS.get(kind, kind)
        if kind == "history":
            text = f"last {obs.get('history', 10)} measurements and inputs"
        parts.append(text)
    text = " + ".join(parts)
    model = observer_model(obs)
    if model is not None:
        text += f", filter on the {'exact ' if model == NOMINAL_PLANT else ''}{model}"
    return text


# -- timing ----------------------------------------------------------------------------------


def _method(record: Mapping) -> str | None:
    how = _get(record, "metrics.agent_time")
    if not isinstance(how, str):
        return None
    return PREDICT if how.startswith("predict") else COMPILED


def timing(records: Sequence[Mapping]) -> dict:
    """Method → ``(mean, std, n)`` of ``metrics.agent_us_per_step`` over ``records``.

    Only records that name their timing method (``metrics.agent_time``) count; a method
    none of them used is ``(None, None, 0)``.
    """
    out = {}
    for method in (PREDICT, COMPILED):
        vals = [float(v) for r in records if _method(r) == method
                for v in [_get(r, "metrics.agent_us_per_step")]
                if isinstance(v, int | float) and not isinstance(v, bool)]
        if not vals:
            out[method] = (None, None, 0)
            continue
        mean = math.fsum(vals) / len(vals)
        std = (math.sqrt(math.fsum((v - mean) ** 2 for v in vals) / (len(vals) - 1))
               if len(vals) > 1 else None)
        out[method] = (mean, std, len(vals))
    return out


def timing_text(mean, std, method: str, fmt: str = ".3g") -> str:
    """A timing cell: ``n/a`` if missing; a clamped compiled-loop 0 as below resolution."""
    if mean is None:
        return "n/a"
    if method == COMPILED and mean <= 0.0:
        return "below resolution"
    s = format(mean, fmt)
    return s if std is None else f"{s} ± {format(std, fmt)}"


# -- the conditions in words -----------------------------------------------------------------


def _budget(members: Sequence[Mapping]) -> str:
    steps = sorted({s for m in members for s in [_get(m, "training.total_timesteps")]
                    if isinstance(s, int | float) and not isinstance(s, bool)
                    and math.isfinite(s)})
    if not steps:
        return "training budget not recorded"
    text = " / ".join(f"{int(s):,}" for s in steps)
    return f"{len(members)} seed{'s' if len(members) != 1 else ''} × {text} steps"


def objective_text(record: Mapping) -> str:
    """What a learned record's policy was trained on beyond the plain setting, in words.

    From ``training.objective`` (:func:`fblin_gym.benchmark.entries.training_objective`):
    the reward relative to the base law, action penalties, a recurrent policy.  '' for the
    environment's reward with a feed-forward policy (and for records without the field).
    """
    obj = _map(_get(record, "training.objective"))
    parts = []
    if obj.get("reward") == "relative-to-base":
        parts.append("reward relative to the base law")
    for key, words in (("smooth_penalty", "action-smoothness penalty"),
                       ("gain_penalty", "low-gain penalty")):
        v = obj.get(key)
        if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0:
            parts.append(f"{words} {v:g}")
    cls, hidden = obj.get("policy"), obj.get("lstm_hidden_size")
    if isinstance(cls, str) and "Lstm" in cls:
        units = f" of {hidden} units" if type(hidden) is int else ""
        parts.append(f"recurrent policy (LSTM{units})")
    elif isinstance(cls, str) and cls:
        parts.append(f"policy {cls}")
    return f"trained with: {', '.join(parts)}" if parts else ""


def conditions_text(records: Mapping[str, Mapping], members: Sequence[Mapping]) -> str:
    """The conditions of one leaderboard row in words (plain text, to be escaped).

    A learned row: its base law and handicap, its observer (and whether it is
    privileged), the seeds that kept their base law, the training budget and what it used
    in training only.  Other rows: the agent and its handicap.
    """
    first = members[0]
    if not is_learned(first):
        return base_law_text(first)
    out = [f"base law: {base_law_text(first)}", f"observer: {observer_text(first)}"]
    why = sorted({w for m in members for w in [privileged_observer(m)] if w})
    if why:
        out.append(f"{PRIVILEGED_OBSERVER} ({'; '.join(why)})")
    kept = kept_base(records, members)
    if kept is not None:
        out.append(f"{kept[0]} of {kept[1]} seeds kept their base law")
    out.append(_budget(members))
    trained_on = objective_text(first)
    if trained_on:
        out.append(trained_on)
    priv = sorted({p for m in members for p in training_privileges(m)})
    if priv:
        out.append(f"{TRAINING_ONLY}: {', '.join(priv)}")
    return "; ".join(out)
