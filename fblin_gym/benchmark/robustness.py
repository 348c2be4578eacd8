"""The robustness protocol: one agent on a fixed, seeded set of perturbed plants.

A perturbed task (``fblin_gym/DuffingPerturbed-v0``, ``fblin_gym/BeamPerturbed-v0``) carries a
:class:`~fblin_gym.envs.spec.RobustnessProtocol`: ``n_random`` plants drawn from its
:class:`~fblin_gym.envs.spec.Perturbation` with a fixed seed, plus named corners (the ±20 %
cubic-gain plants).  Every plant is scored with the distortion protocol against open loop
*on the same plant* (:func:`~fblin_gym.benchmark.protocol.evaluate` with the reset option
``plant_params``: the plant is fixed for all realisations, and the agent — built from the
task's nominal spec — is not told which plant it acts on).

The record (``fblin_gym.result`` version 2, ``kind: "robustness"``) holds the per-plant
figures under ``plants``, and ``summary.scoring`` holds the *worst case* over the plants of
every ``robustness`` metric of :mod:`fblin_gym.benchmark.metrics` (highest D, lowest
suppression, largest deviation, effort, clipping and tracking error: each metric's direction
of worse), so a robustness page ranks by worst-case D_tot; the
means are under ``summary.mean``.
"""

from __future__ import annotations

import functools
import math
import time

from ..envs.registration import env_spec
from .metrics import get_metric, view
from .results import RESULT_FORMAT, provenance
from .score import SCORE_KEYS, record_scores

__all__ = ["evaluate_robustness", "plant_value"]

_SCORING, _METRICS = "summary.scoring.", "metrics."
# what a plant's score is computed from (fblin_gym.benchmark.score), and the score itself
_OPEN_LOOP_FIGURES = ("d_tot", "dnr_tot", "d_tot_dbmean", "dnr_tot_dbmean")
_SCORE_FIGURES = ("n_odd", "n_even", "dnr_tot_dbmean",
                  *(k for pair in SCORE_KEYS.values() for k in pair))


def _worst_case_metrics() -> tuple[list, list]:
    """The registry's ``robustness`` metrics: (scoring-band figures, signal metrics)."""
    ms = view("robustness")
    scoring = [m for m in ms if m.path.startswith(_SCORING)]
    signal = [m for m in ms if m.path.startswith(_METRICS)]
    other = [m.name for m in ms if m not in scoring and m not in signal]
    if other:
        raise ValueError(f"robustness metrics {other} are neither summary.scoring nor "
                         "metrics fields")
    return scoring, signal


def plant_value(plant: dict, metric):
    """The value of a registry ``metric`` in one entry of a robustness record's ``plants``.

    ``summary.scoring.X`` is the plant's ``scoring.X``, ``metrics.X`` its ``metrics.X``;
    None where the plant block does not hold it.
    """
    for prefix, block in ((_SCORING, "scoring"), (_METRICS, "metrics")):
        if metric.path.startswith(prefix):
            return (plant.get(block) or {}).get(metric.path[len(prefix):])
    return None


def _mean(values):
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return math.fsum(vals) / len(vals) if vals else None


def _plant_task(task, agent_factory, spec, proto, agent_info, sine: bool,
                progress: bool) -> dict:
    """Executor task: the distortion protocol on one plant ``(name, params)``."""
    from .protocol import evaluate

    name, params = task
    scoring, signal = _worst_case_metrics()
    ev = evaluate(agent_factory, spec, proto, agent_info=agent_info, sine=sine,
                  progress=progress, reset_options={"plant_params": params})
    rec = ev.record
    sc = (rec["summary"] or {}).get("scoring") or {}
    ol = sc.get("open_loop") or {}
    return {"name": name, "params": params,
            "scoring": {**{m.key: sc.get(m.key) for m in scoring},
                        **{k: sc.get(k) for k in _SCORE_FIGURES}},
            "open_loop_d_tot": ol.get("d_tot"),
            "open_loop": {k: ol.get(k) for k in _OPEN_LOOP_FIGURES},
            "metrics": {k: rec["metrics"].get(k) for k in
                        (*(m.key for m in signal), "terminated", "terminated_at_step",
                         "agent_us_per_step", "agent_time")},
            **({"sine": {"tracking_error_pct": rec["sine"]["tracking_error_pct"]}}
               if sine else {})}


def evaluate_robustness(agent_factory, env, base: str | None = None,
                        agent_info: dict | None = None, progress: bool = False,
                        command: list[str] | None = None, sine: bool = False,
                        n_random: int | None = None, parallel: bool = False,
                        address: str | None = None,
                        max_parallel: int | None = None, retries: int | None = None,
                        runtime_env: dict | None = None, allow_mixed: bool = False) -> dict:
    """Score an agent on every plant of a perturbed task's robustness protocol.

    Parameters
    ----------
    agent_factory : callable
        ``agent_factory(spec, n_envs)`` (the nominal spec of the perturbed task).
    env : str or TaskSpec
        A perturbed task.
    base : str, optional
        Distortion protocol per plant (default: the robustness protocol's, ``"thesis"``).
    agent_info : dict, optional
    progress : bool
    command : list of str, optional
    sine : bool
        Also run the sine test on every plant.
    n_random : int, optional
        Override the number of random plants (e.g. fewer for a smoke test).
    parallel, address, max_parallel, retries, runtime_env, allow_mixed
        Run the plants as tasks of :func:`fblin_gym.benchmark.executor.run_tasks`: one
        after another in this process (default), or on Ray (a local Ray with all cores, or
        the cluster at ``address``; at most ``max_parallel`` plants at once; a plant whose
        worker died is run again up to ``retries`` times; the workers' ``runtime_env``;
        nodes running other code refused unless ``allow_mixed``).  Every plant is seeded
        the same way on either path, so the per-plant figures are identical.

    Returns
    -------
    dict
        The robustness record.
    """
    from .executor import DEFAULT_RETRIES, run_tasks

    t0 = time.perf_counter()
    spec = env_spec(env)
    rp = spec.robustness
    if rp is None or spec.perturbation is None:
        raise ValueError(f"{spec.env_id} is not a perturbed task with a robustness protocol; "
                         f"perturbed tasks: fblin_gym/DuffingPerturbed-v0, "
                         f"fblin_gym/BeamPerturbed-v0")
    if n_random is not None:
        rp = rp.replace(n_random=n_random)
    base = base or rp.base
    proto = spec.protocol(base)
    tasks = list(rp.plants(spec.plant_params, spec.perturbation))
    fn = functools.partial(_plant_task, agent_factory=agent_factory, spec=spec, proto=proto,
                           agent_info=agent_info, sine=sine,
                           progress=progress and not parallel)
    plants = [None] * len(tasks)
    where = {"kind": "local"}
    for out in run_tasks(fn, tasks, parallel=parallel, address=address,
                         max_parallel=max_parallel, progress=progress and parallel,
                         desc="plants", retries=DEFAULT_RETRIES if retries is None else retries,
                         runtime_env=runtime_env, allow_mixed=allow_mixed):
        if not out.ok:
            raise out.error
        plants[out.index] = out.value
        where = out.executor  # asked while the executor's Ray runs (it stops at the end)
    scoring, signal = _worst_case_metrics()
    worst = {m.key: m.worst([p["scoring"][m.key] for p in plants]) for m in scoring}
    mean = {m.key: _mean([p["scoring"][m.key] for p in plants]) for m in scoring}
    worst["band"] = list(proto.band)
    mworst = {m.key: m.worst([p["metrics"][m.key] for p in plants]) for m in signal}
    mworst["terminated"] = any(p["metrics"]["terminated"] for p in plants)
    mworst["agent_us_per_step"] = _mean([p["metrics"]["agent_us_per_step"] for p in plants])
    times = {p["metrics"].get("agent_time") for p in plants}
    if len(times) == 1:  # how every plant's time was measured (one method: the same agent)
        mworst["agent_time"] = times.pop()
    d_tot = get_metric("d_tot").key  # the ranking figure
    worst_plant = max(plants, key=lambda p: -math.inf if p["scoring"][d_tot] is None
                      else p["scoring"][d_tot])["name"]
    rec = {
        **RESULT_FORMAT, "kind": "robustness", "env_id": spec.env_id,
        "agent": dict(agent_info or {"name": getattr(agent_factory, "__name__", "agent")}),
        "protocol": {**proto.to_dict(), "robustness": rp.to_dict(),
                     "perturbation": spec.perturbation.to_dict()},
        "env_overrides": spec.overrides_json(),
        "summary": {"scoring": worst, "mean": mean, "worst_plant": worst_plant},
        "metrics": mworst, "plants": plants,
        "wall_seconds": time.perf_counter() - t0,
        "provenance": {**provenance(command),
                       "executor": where}}
    # the worst (lowest) plant score with its own uncertainty; the mean over the plants
    scores = record_scores(rec)
    for k, ku in SCORE_KEYS.values():
        worst[k], worst[ku] = scores[k], scores[ku]
        mean[k] = _mean([p[k] for p in scores["plants"]])
    return rec
