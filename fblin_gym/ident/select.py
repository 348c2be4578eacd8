"""Model structure chosen from the data: order and basis for :func:`identify` when not given.

:func:`select_and_identify` runs the chain of :func:`~fblin_gym.ident.pnlss.identify` for
a set of candidate structures and keeps the one that validates best:

1. **Order.**  The singular values of the weighted subspace step
   (:func:`~fblin_gym.ident.subspace.singular_values`) are recorded; every order in
   :data:`ORDERS` is fitted as a parametric BLA and validated; the smallest order whose
   linear validation error is within :data:`ORDER_TOL` (relative) of the best is kept.
2. **Which terms.**  The odd and even detection lines of the output
   (:func:`~fblin_gym.analysis.distortion.detection_test`, false-alarm rate 1e-4 per line
   set) decide whether odd terms (``y³``, ``y⁵``, ``y⁷``, ``y|y|``, ``y|y|³``, ``tanh``) and
   even terms (``y²``, ``y⁴``, ``y⁶``) are candidates; without detection lines (a full
   multisine) both are.
3. **Candidates, in two rounds.**  First one representative per family (``y³``, ``y|y|``,
   ``tanh(y/a)`` for ``a`` in :data:`TANH_SCALES` times the output's standard deviation,
   ``y²``, ``y², y³``); then the winner's family is refined (more monomials up to degree
   7, ``y|y|`` with ``y³`` or ``y|y|³``, tanh scales ``a·2^{±1/2}``, an added ``y²``).
4. **Choice.**  A candidate is eligible when its fit was accepted and its validation
   error is below the BLA's by :data:`~fblin_gym.ident.checks.BLA_MARGIN`; of the eligible
   ones within :data:`SIMPLER_TOL` (relative) and :data:`SIMPLER_ABS` (percentage points)
   of the lowest validation error, the one with the fewest basis columns wins.  If none is
   eligible the best is returned with ``accepted = False`` and the reason.

The validation realisation takes part in the choice, so its error is a slightly optimistic
estimate of the chosen model's; check on fresh data where it matters.
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np

from ..analysis.distortion import detection_test
from ..systems.basis import Basis, Term, as_basis
from .bla import bla
from .model import PNLSSModel
from .pnlss import identify, prepare_data, validate_model
from .subspace import parametric_bla, singular_values

__all__ = ["ORDERS", "ORDER_NFEV", "ORDER_TOL", "SIMPLER_ABS", "SIMPLER_TOL", "TANH_SCALES",
           "choose_order", "format_selection", "select_and_identify"]

ORDERS = (1, 2, 3, 4, 5, 6)
"""Orders scanned for the linear model when the order is not given."""
ORDER_TOL = 0.10
"""Keep the smallest order within 10 % (relative) of the best linear validation error
(the BLA's validation error of a nonlinear plant holds its distortions, which differ
between orders by a few per cent: measured 21.9 % at n = 2 and 20.9 % at n = 4 for a
second-order cubic plant)."""
ORDER_NFEV = 200
"""Residual evaluations per linear refinement in the order scan (``r = n+1 … n+5``): the
scan only ranks the orders; the chosen order is then fitted in full.  Unlimited, the
redundant parameters of orders 5 and 6 took 10 000 evaluations (70 s on small data)."""
SIMPLER_TOL = 0.05
"""A basis with more columns must validate more than 5 % (relative) better to be chosen…"""
SIMPLER_ABS = 0.02
"""… and more than 0.02 percentage points better (differences below are not resolved)."""
TANH_SCALES = (0.5, 1.0, 2.0)
"""tanh scales of the first round, in units of the output's standard deviation."""


def _holdout(u, y, u_val, y_val):
    if u_val is None and y_val is None:
        if u.shape[0] < 3:
            raise ValueError("holding out a validation realisation needs R >= 3 (2 remain "
                             "for the BLA); pass u_val, y_val")
        return u[:-1], y[:-1], u[-1], y[-1], "last realisation held out"
    if u_val is None or y_val is None:
        raise ValueError("give both u_val and y_val, or neither")
    return u, y, u_val, y_val, None


def choose_order(b, fs: float, u_val, y_val, orders=ORDERS) -> dict:
    """The model order from the BLA: singular values, then linear validation.

    Parameters
    ----------
    b : BLAEstimate
    fs : float
    u_val, y_val : ndarray, shape (P, N)
        Validation realisation.
    orders : iterable of int

    Returns
    -------
    dict
        ``order``, ``singular_values`` (of the weighted subspace step, ``r = min(F, 12)``),
        ``scan``: per order ``order``, ``cost`` (2.23), ``err_bla_pct``; ``rule``.
    """
    F = b.bins.size
    r = min(F, 12)
    sv = singular_values(b.G, b.freqs, fs, r, b.var_total).tolist() if r >= 2 else []
    scan = []
    for n in orders:
        if n + 1 > F:
            break
        try:
            (A, B, C, D), lin = parametric_bla(b.G, b.freqs, fs, b.var_total, n,
                                               range(n + 1, min(n + 6, F + 1)),
                                               max_nfev=ORDER_NFEV)
        except (RuntimeError, ValueError, np.linalg.LinAlgError):
            scan.append({"order": n, "cost": None, "err_bla_pct": None})
            continue
        m = PNLSSModel(A=A, B=B, C=C, D=D, E=np.zeros((n, 0)), basis=Basis(), dt=1.0 / fs)
        err, _ = validate_model(m, u_val, y_val)
        scan.append({"order": n, "cost": lin["cost"],
                     "err_bla_pct": err if math.isfinite(err) else None})
    ok = [s for s in scan if s["err_bla_pct"] is not None]
    if not ok:
        raise RuntimeError(f"no stable linear model for orders {list(orders)}")
    best = min(s["err_bla_pct"] for s in ok)
    order = min(s["order"] for s in ok if s["err_bla_pct"] <= (1 + ORDER_TOL) * best)
    return {"order": order, "singular_values": sv, "scan": scan,
            "rule": f"smallest order within {100 * ORDER_TOL:.0f} % of the best linear "
                    "validation error"}


def _tanh(a: float) -> Term:
    return Term("tanh", scale=float(f"{a:.3g}"))


def _first_round(odd: bool, even: bool, sy: float) -> list[Basis]:
    out = []
    if odd:
        out += [Basis.parse("y^3"), Basis.parse("y|y|")]
        out += [Basis([_tanh(s * sy)]) for s in TANH_SCALES]
    if even:
        out.append(Basis.parse("y^2"))
    if odd and even:
        out.append(Basis.parse("y^2, y^3"))
    return out


def _second_round(best: Basis, odd: bool, even: bool) -> list[Basis]:
    terms = list(best)
    kinds = {t.kind for t in terms}
    has_even = any(t.kind == "pow" and t.p % 2 == 0 for t in terms)
    pre = [Term("pow", p=2)] if has_even else []
    out = []
    if "tanh" in kinds:
        a = next(t.scale for t in terms if t.kind == "tanh")
        out += [Basis([*pre, _tanh(a * f)]) for f in (2 ** -0.5, 2 ** 0.5)]
    elif "spow" in kinds:
        out += [Basis([*pre, *Basis.parse("y|y|, y^3")]), Basis([*pre, *Basis.parse("y|y|^3")])]
    elif odd and any(t.kind == "pow" and t.p == 3 for t in terms):
        out += [Basis([*pre, *Basis.powers(3, 5)]), Basis([*pre, *Basis.powers(3, 5, 7)])]
        if has_even:
            out.append(Basis.powers(2, 3, 4, 5, 6, 7))
    elif has_even:
        out += [Basis.powers(2, 4), Basis.powers(2, 4, 6)]
    if even and not has_even:
        out.append(Basis([Term("pow", p=2), *terms]))
    return out


def _row(basis, order, model, rep, seconds, error=None) -> dict:
    if error is not None:
        return {"basis": list(basis.labels), "fitted_basis": None, "order": order,
                "err_bla_pct": None, "err_nl_pct": None, "time_s": seconds,
                "accepted": False, "eligible": False, "note": error}
    fit = model.meta["fit"]
    verdict = rep["bla_margin"]
    eligible = bool(fit["accepted"] and verdict["met"] and math.isfinite(rep["err_nl_pct"]))
    notes = list(rep["warnings"])
    return {"basis": list(basis.labels), "fitted_basis": list(model.basis.labels),
            "order": order, "err_bla_pct": rep["err_bla_pct"],
            "err_nl_pct": rep["err_nl_pct"] if math.isfinite(rep["err_nl_pct"]) else None,
            "time_s": seconds, "accepted": bool(fit["accepted"]), "eligible": eligible,
            "note": "; ".join(notes)}


def _choose(rows):
    ok = [i for i, r in enumerate(rows) if r["eligible"]]
    if not ok:
        done = [i for i, r in enumerate(rows) if r["err_nl_pct"] is not None]
        return (min(done, key=lambda i: rows[i]["err_nl_pct"]) if done else None), False
    best = min(rows[i]["err_nl_pct"] for i in ok)
    near = [i for i in ok if rows[i]["err_nl_pct"] <= (1 + SIMPLER_TOL) * best + SIMPLER_ABS]
    return min(near, key=lambda i: (len(rows[i]["fitted_basis"]), rows[i]["err_nl_pct"])), True


def select_and_identify(u, y, fs: float, *, order=None, basis=None, u_val=None, y_val=None,
                        excited=None, n_transient=None, max_nfev: int = 200, progress=None,
                        meta: dict | None = None, orders=ORDERS):
    """Identify a PNLSS model, choosing the order and/or basis that are not given.

    Parameters
    ----------
    u, y, fs, u_val, y_val, excited, n_transient, max_nfev, meta
        As for :func:`~fblin_gym.ident.pnlss.identify`.
    order : int, optional
        Forced order (else :func:`choose_order`).
    basis : Basis or str, optional
        Forced basis (else chosen among the candidates, module docstring).
    progress : callable, optional
        Called as ``progress("candidate", row)`` after each candidate fit.
    orders : iterable of int
        Orders scanned when ``order`` is not given.

    Returns
    -------
    model : PNLSSModel
        The chosen model; ``meta["selection"]`` holds the candidate table, the order scan,
        the detection-line test and the reason of the choice; ``meta["fit"]["accepted"]``
        is False when no candidate improved on the BLA by the margin.
    report : dict
        The chosen candidate's :func:`~fblin_gym.ident.pnlss.identify` report with
        ``selection`` added.
    """
    t0 = time.perf_counter()
    u, y, fs, excited, n_transient, choices = prepare_data(u, y, fs, excited, n_transient)
    u, y, u_val, y_val, held = _holdout(u, y, u_val, y_val)
    b = bla(u, y, excited, n_transient=n_transient, fs=fs)
    uv = np.asarray(u_val, dtype=np.float64).reshape(-1, u.shape[-1])
    yv = np.asarray(y_val, dtype=np.float64).reshape(-1, u.shape[-1])
    if order is None:
        order_info = choose_order(b, fs, uv, yv, orders)
    else:
        order_info = {"order": int(order), "rule": "given"}
    n = order_info["order"]
    det = detection_test(y, excited, n_transient)
    odd = det["odd"]["present"] is not False
    even = det["even"]["present"] is not False
    if not (odd or even):
        odd = True  # no distortion detected: still try the simplest odd term
    sy = float(np.std(b.y_mean))
    common = dict(u_val=uv, y_val=yv, excited=excited, n_transient=n_transient,
                  max_nfev=max_nfev, meta=meta)
    rows, fits, seen = [], [], set()

    def run(cands):
        for bas in cands:
            key = bas.labels
            if key in seen:
                continue
            seen.add(key)
            t1 = time.perf_counter()
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UserWarning)
                    m, rep = identify(u, y, fs, bas, n, **common)
            except (ValueError, RuntimeError, FloatingPointError) as e:
                rows.append(_row(bas, n, None, None, time.perf_counter() - t1, str(e)))
                fits.append(None)
            else:
                rows.append(_row(bas, n, m, rep, time.perf_counter() - t1))
                fits.append((m, rep))
            if callable(progress):
                progress("candidate", rows[-1])

    if basis is not None:
        run([as_basis(basis)])
    else:
        run(_first_round(odd, even, sy))
        first, _ = _choose(rows)
        if first is not None and rows[first]["fitted_basis"]:
            run(_second_round(Basis.parse(", ".join(rows[first]["fitted_basis"])), odd, even))
    i, ok = _choose(rows)
    if i is None:
        raise ValueError("no candidate structure could be fitted: "
                         + "; ".join(f"{r['basis']}: {r['note']}" for r in rows))
    model, rep = fits[i]
    verdict = rep["bla_margin"]
    if ok:
        reason = (f"lowest validation error among the eligible candidates, fewest columns "
                  f"within {100 * SIMPLER_TOL:.0f} %: {verdict['reason']}")
    else:
        reason = ("no candidate improved on the BLA by the margin; the best is returned and "
                  f"not accepted ({verdict['reason']})")
        warnings.warn(f"identification not accepted: {reason}", UserWarning, stacklevel=2)
    selection = {"candidates": rows, "chosen": i, "order": order_info,
                 "detection": {k: (v["present"] if isinstance(v, dict) else v)
                               for k, v in det.items()},
                 "detection_lines": det, "odd_terms": odd, "even_terms": even,
                 "reason": reason, "basis_given": basis is not None,
                 "time_s": time.perf_counter() - t0}
    if held:
        selection["validation"] = held
    fit = {**model.meta["fit"], "accepted": bool(model.meta["fit"]["accepted"] and ok),
           "acceptance": reason}
    model = model.replace(meta={**model.meta, "fit": fit, "selection": selection})
    data = dict(model.meta["data"])
    data["choices"] = {**data["choices"], **{k: choices[k] for k in ("excited_from",
                                                                        "n_transient_from")}}
    if "steady_state" in choices:
        selection["steady_state"] = choices["steady_state"]
    model = model.replace(meta={**model.meta, "data": data})
    rep = {**rep, "selection": selection}
    rep["choices"] = {**rep["choices"], **data["choices"]}
    return model, rep


def format_selection(selection: dict) -> str:
    """The candidate table and the choice, as printed by ``fblin-gym identify``."""
    lines = []
    o = selection["order"]
    if "scan" in o:
        scan = ", ".join(f"n={s['order']}: {s['err_bla_pct']:.2f} %" for s in o["scan"]
                         if s["err_bla_pct"] is not None)
        lines.append(f"order {o['order']} ({o['rule']}; linear validation {scan})")
    det = selection["detection_lines"]
    parts = []
    for k in ("odd", "even"):
        d = det[k]
        if d["present"] is None:
            parts.append(f"{k}: no detection lines")
        else:
            parts.append(f"{k}: {'present' if d['present'] else 'absent'} ({d['n_lines']} "
                         f"lines, {d['level_db']:.1f} dB vs noise {d['noise_db']:.1f} dB)")
    lines.append("distortion at the detection lines: " + "; ".join(parts))
    lines.append(f"  {'basis':34s} {'n':>2s} {'BLA %':>8s} {'PNLSS %':>9s} {'time s':>7s}  ")
    for j, r in enumerate(selection["candidates"]):
        mark = "*" if j == selection["chosen"] else " "
        bla_e = "" if r["err_bla_pct"] is None else f"{r['err_bla_pct']:8.3f}"
        nl_e = "" if r["err_nl_pct"] is None else f"{r['err_nl_pct']:9.3f}"
        flag = "" if r["eligible"] else " (not eligible" + (f": {r['note'][:60]}"
                                                             if r["note"] else "") + ")"
        lines.append(f"{mark} {', '.join(r['fitted_basis'] or r['basis']):34s} {r['order']:2d} "
                     f"{bla_e:>8s} {nl_e:>9s} {r['time_s']:7.2f}{flag}")
    lines.append(f"choice: {selection['reason']}")
    return "\n".join(lines)
