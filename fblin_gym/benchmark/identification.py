"""The identification protocol of a task, run through its environment.

Data are collected in open loop through the native vector environment: each
sub-environment replays one realisation of a full random-phase multisine as the plant
input (:class:`~fblin_gym.benchmark.open_loop.ReplayAgent`); the measured output is the
environment's noisy measurement.  The pure chain :func:`fblin_gym.ident.identify` turns the
data into a PNLSS model.  The experiment's sizes and the model structure are the task's
:meth:`~fblin_gym.envs.spec.TaskSpec.ident_protocol` (built-in tasks: thesis 3.2.1 and 4.1;
the order and basis derive from the plant unless given).
"""

from __future__ import annotations

import time

import numpy as np

from ..envs.registration import spec_with_env_kwargs
from ..envs.spec import IdentProtocol
from ..signals import full_lines, multisine
from .open_loop import ReplayAgent
from .results import provenance
from .rollout import make_vec, rollout

__all__ = ["collect", "identify_task", "task_protocol"]


def task_protocol(spec, quick: bool = False, **changes) -> IdentProtocol:
    """The task's identification protocol, structure filled in from the plant where it can be.

    As :meth:`~fblin_gym.envs.spec.TaskSpec.ident_protocol`, except for a plant whose
    nonlinearity has a user term (a model file cannot carry code): then, unless a basis is
    given, the basis stays None and :func:`identify_task` chooses it from the data
    (:func:`fblin_gym.ident.select.select_and_identify`).
    """
    if changes.get("basis") is None and spec.plant.continuous_lure().basis.has_user:
        key = "quick" if quick else "thesis"
        if key not in spec.ident:
            raise ValueError(f"{spec.env_id or 'this task'} has no {key!r} identification "
                             "protocol")
        p = spec.ident[key].replace(**changes) if changes else spec.ident[key]
        return p
    return spec.ident_protocol(quick=quick, **changes)


def collect(env, proto: IdentProtocol, progress: bool = False, env_kwargs: dict | None = None):
    """Run the open-loop experiment of ``proto`` on a task.

    Parameters
    ----------
    env : str or TaskSpec
        The task, with any ``gym.make`` overrides applied (``spec.with_overrides(...)``).
    proto : IdentProtocol
    progress : bool
    env_kwargs : dict, optional
        Deprecated: ``gym.make`` overrides applied to ``env`` once.

    Returns
    -------
    u, y : ndarray, shape (R, P, N)
        Plant input and the measurement aligned to it (``y(t)`` beside ``u(t)``).
    lines : MultisineLines
        Excited lines of the input.
    fs : float
        Agent rate [Hz].
    spec : TaskSpec
        The spec the data were taken with (overrides applied).
    """
    spec = spec_with_env_kwargs(env, env_kwargs, "collect")
    venv = make_vec(spec, proto.n_realisations)
    try:
        fs = 1.0 / spec.dt
        N = proto.n_points
        if (proto.n_periods * N) % spec.np_max:
            raise ValueError(f"n_periods × n_points must be a multiple of {spec.np_max} for "
                             f"{spec.env_id} (the episode is a whole number of outer samples)")
        lines = full_lines(N, fs, f_max=proto.f_max)
        rng = np.random.default_rng(proto.seed)
        u_period = multisine(lines, proto.rms, rng, n_realisations=proto.n_realisations)
        u = np.tile(u_period, (1, proto.n_periods))
        if np.max(np.abs(u)) > spec.u_max:
            raise ValueError(f"the identification input reaches {np.max(np.abs(u)):.3g}, beyond "
                             f"the action bound ±{spec.u_max:g} of {spec.env_id}; lower the "
                             "RMS")
        # the task v is irrelevant here (open loop: the replayed input is the plant input);
        # its length sets the episode length
        task = np.zeros(proto.n_periods * N // spec.np_max)
        ro = rollout(ReplayAgent(u), venv, seed=proto.seed, options={"task": task},
                     progress=progress)
    finally:
        venv.close()
    if ro.terminated.any():
        raise ValueError(f"the plant left its safe range |y| <= {spec.y_max:g} during the "
                         f"identification experiment (rows {np.flatnonzero(ro.terminated)})")
    R, P = proto.n_realisations, proto.n_periods
    return (u.reshape(R, P, N), ro.y_meas_aligned().reshape(R, P, N), lines, fs, spec)


def identify_task(env, quick: bool = False, seed: int = 0, env_kwargs: dict | None = None,
                  progress: bool = False, command: list[str] | None = None,
                  **proto_changes):
    """Collect the task's identification data and identify a PNLSS model.

    Parameters
    ----------
    env : str or TaskSpec
        The task, with any ``gym.make`` overrides applied (``spec.with_overrides(...)``;
        stored in the model file as ``env_overrides``).
    quick : bool
        The task's quick identification protocol.
    seed : int
        Seed of the phases and the noise.
    env_kwargs : dict, optional
        Deprecated: ``gym.make`` overrides applied to ``env`` once.
    progress : bool
    command : list of str, optional
        Stored in the model's provenance.
    **proto_changes
        Fields of :class:`~fblin_gym.envs.spec.IdentProtocol` (``order``, ``basis``, …).

    Returns
    -------
    model : PNLSSModel
        With ``meta["report"]`` (validation errors, the thesis' figures, timings).
    report : dict
        :func:`fblin_gym.ident.identify`'s report, with ``timing["collect"]`` and the
        plant's ``input_unit`` and ``output_unit`` (for the figures).
    spec : TaskSpec
    """
    from ..ident import identify
    from ..ident.pnlss import validate_model

    spec = spec_with_env_kwargs(env, env_kwargs, "identify_task")
    proto = task_protocol(spec, quick=quick, seed=seed, **proto_changes)
    t0 = time.perf_counter()
    u, y, lines, fs, spec = collect(spec, proto, progress=progress)
    t_collect = time.perf_counter() - t0
    R = proto.n_realisations
    meta = {"env_id": spec.env_id, "protocol": proto.to_dict(), "seed": proto.seed,
            "validation_realisation": R - 1, "provenance": provenance(command)}
    kw = dict(u_val=u[R - 1], y_val=y[R - 1], excited=lines.excited,
              n_transient=proto.n_transient, max_nfev=proto.max_nfev, meta=meta)
    if proto.basis is None or proto.order is None:  # a user plant: structure from the data
        from ..ident.select import select_and_identify

        model, rep = select_and_identify(u[: R - 1], y[: R - 1], fs, order=proto.order,
                                         **kw)
    else:
        model, rep = identify(u[: R - 1], y[: R - 1], fs, proto.basis, proto.order,
                              progress=True if progress else None, **kw)
    rep["timing"]["collect"] = t_collect
    # the figures' units (measured data carry none)
    rep["input_unit"], rep["output_unit"] = spec.plant.input_unit, spec.plant.output_unit
    rep["timing"]["total"] += t_collect
    ref = dict(spec.reference)
    b1 = None
    if ref.get("ident_model"):
        from ..ident import thesis_models

        b1, _ = validate_model(getattr(thesis_models, f"{ref['ident_model']}_model")(),
                               u[R - 1], y[R - 1])
    stats = {"validation_error_pct": {"bla": rep["err_bla_pct"], "pnlss": rep["err_nl_pct"],
                                      "reference_model": b1},
             "reference_model": ref.get("ident_model"),
             "thesis_validation_error_pct": {"bla": ref.get("ident_bla_pct"),
                                             "pnlss": ref.get("ident_pnlss_pct")},
             "resonance_hz": rep["resonance"], "timing_s": dict(rep["timing"]),
             "choices": rep["choices"]}
    if "selection" in rep:
        stats["selection"] = rep["selection"]["reason"]
    meta_out = {**model.meta, "report": stats}
    if spec.overrides:
        meta_out["env_overrides"] = spec.overrides_json()
    return model.replace(meta=meta_out), rep, spec

