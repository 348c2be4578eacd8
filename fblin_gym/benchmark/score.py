"""The noise-normalised linearisation score of a result record.

``D_tot`` alone does not say how much headroom a task leaves: the best entries sit on the
sensor's noise floor.  The score puts an agent between open loop and that floor, both
measured on the same seeds::

    S = 100 · (D_open − D_agent) / (D_open − D_floor)

0 is open loop, 100 is the noise floor.  ``D_floor`` is the *open loop's* noise estimate at
the detection lines relative to the open loop's excited-line output (so an agent that
amplifies noise raises its own floor but not this one, and cannot raise its score that
way).  With the figures of a record ``D_open − D_floor`` is the open loop's
distortion-to-noise ratio, so ``S = 100 · suppression / dnr_open``.

Two conventions, as for every figure averaged over lines (:data:`CONVENTIONS`):

``power mean`` (``score``, the ranking key)
    ``D`` the power-mean ``d_tot``, ``D_open − D_floor = dnr_tot`` of open loop.
``line-dB mean`` (``score_dbmean``)
    ``D`` the line-dB mean ``d_tot_dbmean`` (mean over the detection lines of the level in
    dB minus the mean over the excited lines); ``D_floor`` the mean over the detection lines
    of the open loop's noise level in dB minus the same excited-line mean, so
    ``D_open − D_floor = dnr_tot_dbmean`` of open loop.

Uncertainty
-----------
The detection-line level of one realisation is the period average ``Ȳ = G + N`` with ``N``
circular complex Gaussian of variance ``σ²`` (the variance of the average, which the
analysis estimates as ``p_noise``): ``Var|Ȳ|² = σ⁴ + 2|G|²σ²``.  Summed over the ``M``
detection lines and ``R`` realisations, with ``|G|² = max(p_det − σ², 0)`` and the ratio
``ρ = p_det/σ² = 10^(dnr/10)``, the relative variance of the mean power is
``(1 + 2 max(ρ − 1, 0)) / (ρ² M R)``.  The noise estimate ``σ̂²`` of ``P`` analysed
periods has ``2(P − 1)`` degrees of freedom per line and realisation: relative variance
``1 / (M R (P − 1))``.  These variances of ``10 log10`` of the agent's and open loop's
detection-line power and of the open loop's noise are propagated to ``S`` to first order,
the three taken as independent; the excited lines lie far above the noise (their relative
variance ``≈ 2/(n_exc R ρ_exc)``) and are neglected.  The line-dB mean uses the same
per-line variances with ``ρ`` from ``dnr_tot_dbmean`` and ``1/M`` for the mean over lines.
The result is the standard uncertainty (one standard deviation) of ``S`` from the noise of
one evaluation; it does not include the spread over training seeds.

Stored score fields are never read: :func:`band_score` and :func:`record_scores` always
recompute from the raw figures (``d_tot``, ``dnr_tot``, their line-dB means, the line counts
and the protocol), and :func:`check_stored` refuses a record whose stored score disagrees.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

__all__ = ["CONVENTIONS", "SCORE_KEYS", "band_score", "check_stored", "figure_variance",
           "plant_scores", "record_scores", "score_from_figures"]

CONVENTIONS = {"power mean": ("d_tot", "dnr_tot"),
               "line-dB mean": ("d_tot_dbmean", "dnr_tot_dbmean")}
"""Convention → (distortion figure, distortion-to-noise figure) of a band block."""

SCORE_KEYS = {"power mean": ("score", "score_std"),
              "line-dB mean": ("score_dbmean", "score_dbmean_std")}
"""Convention → (score key, uncertainty key) in a band block of a record."""

_C = 10.0 / math.log(10.0)  # d(10 log10 x) = _C dx / x
_REL_TOL = 1e-9


def _num(x) -> float | None:
    if x is None or isinstance(x, bool) or not isinstance(x, int | float):
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def figure_variance(dnr_db: float, n_lines: int, n_realisations: int) -> float:
    """Variance [dB²] of ``10 log10`` of a detection-line power estimate.

    Parameters
    ----------
    dnr_db : float
        Detection-line power over the noise variance of the period average, in dB.
    n_lines : int
        Detection lines ``M`` (>= 1).
    n_realisations : int
        Realisations ``R`` (>= 1).

    Returns
    -------
    float
        ``(10/ln 10)² · (1 + 2 max(ρ − 1, 0)) / (ρ² M R)`` with ``ρ = 10^(dnr/10)``.
    """
    _check_count("n_lines", n_lines)
    _check_count("n_realisations", n_realisations)
    rho = 10.0 ** (float(dnr_db) / 10.0)
    return _C ** 2 * (1.0 + 2.0 * max(rho - 1.0, 0.0)) / (rho ** 2 * n_lines * n_realisations)


def _check_count(name: str, n, minimum: int = 1) -> None:
    if isinstance(n, bool) or not isinstance(n, int) or n < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {n!r}")


def score_from_figures(d_agent: float, dnr_agent: float, d_open: float, dnr_open: float,
                       n_lines: int | None = None, n_realisations: int | None = None,
                       n_periods: int | None = None) -> tuple[float | None, float | None]:
    """Score and its standard uncertainty from the figures of one band, one convention.

    Parameters
    ----------
    d_agent, d_open : float
        ``D`` of the agent and of open loop [dBc].
    dnr_agent, dnr_open : float
        Distortion-to-noise ratio of the agent and of open loop [dB]; ``dnr_open`` is
        ``D_open − D_floor`` and must be > 0 (open loop above its noise floor).
    n_lines, n_realisations, n_periods : int, optional
        Detection lines ``M``, realisations ``R`` and analysed periods ``P`` (>= 2) of the
        analysis; the uncertainty is None if any is missing.

    Returns
    -------
    (float, float or None)
        ``S`` and its standard uncertainty; ``(None, None)`` if a figure is missing or open
        loop does not rise above its noise floor.
    """
    d_a, r_a, d_o, b = (_num(v) for v in (d_agent, dnr_agent, d_open, dnr_open))
    if d_a is None or d_o is None or b is None or b <= 0.0:
        return None, None
    a = d_o - d_a
    s = 100.0 * a / b
    if r_a is None or n_lines is None or n_realisations is None or n_periods is None:
        return s, None
    _check_count("n_periods", n_periods, 2)
    v_open = figure_variance(b, n_lines, n_realisations)      # open loop's detection power
    v_agent = figure_variance(r_a, n_lines, n_realisations)   # the agent's
    v_noise = _C ** 2 / (n_lines * n_realisations * (n_periods - 1))  # the open-loop floor
    var = (100.0 / b) ** 2 * (((b - a) / b) ** 2 * v_open + v_agent + (a / b) ** 2 * v_noise)
    return s, math.sqrt(var)


def band_score(agent: Mapping, open_loop: Mapping, n_realisations: int | None,
               n_periods: int | None, convention: str = "power mean"):
    """Score of a band block of a record against open loop's block of the same band.

    Parameters
    ----------
    agent, open_loop : Mapping
        Band figures (``summary.scoring`` and ``summary.scoring.open_loop``, or a plant's
        ``scoring`` and ``open_loop``): ``d_tot``, ``dnr_tot`` (or their ``_dbmean``), and
        ``n_odd``, ``n_even`` for the uncertainty.
    n_realisations, n_periods : int or None
        ``R`` and the analysed periods ``P``.
    convention : str
        A key of :data:`CONVENTIONS`.

    Returns
    -------
    (float or None, float or None)
        Score and standard uncertainty.
    """
    if convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {list(CONVENTIONS)}, got {convention!r}")
    d, dnr = CONVENTIONS[convention]
    agent, open_loop = agent or {}, open_loop or {}
    counts = [agent.get("n_odd"), agent.get("n_even")]
    n_lines = None
    if all(isinstance(c, int) and not isinstance(c, bool) for c in counts) and sum(counts):
        n_lines = int(sum(counts))
    valid = (n_realisations is not None and n_periods is not None and n_periods >= 2
             and n_realisations >= 1)
    return score_from_figures(agent.get(d), agent.get(dnr), open_loop.get(d),
                              open_loop.get(dnr), n_lines,
                              n_realisations if valid else None, n_periods if valid else None)


def _analysed_periods(record: Mapping) -> int | None:
    proto = record.get("protocol") or {}
    used = record.get("summary_periods", proto.get("n_periods"))
    n_tr = proto.get("n_transient", 1)
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (used, n_tr)):
        return None
    return used - n_tr


def _realisations(record: Mapping) -> int | None:
    r = (record.get("protocol") or {}).get("n_realisations")
    return r if isinstance(r, int) and not isinstance(r, bool) else None


def plant_scores(record: Mapping, reference: Mapping | None = None) -> list[dict]:
    """Per-plant scores of a robustness record.

    Each plant is scored against open loop *on that plant*: its ``open_loop`` block, or,
    for a record that does not hold one, the plant of the same name in ``reference`` (the
    open-loop robustness record of the task on the same seeds), accepted only if that
    plant's ``d_tot`` equals the record's ``open_loop_d_tot`` to 1e-9 relative.

    Returns
    -------
    list of dict
        Per plant ``name``, and for each convention the :data:`SCORE_KEYS` values.

    Raises
    ------
    ValueError
        If ``reference`` does not hold the same plants with the same open-loop D_tot.
    """
    R, P = _realisations(record), _analysed_periods(record)
    ref = {p.get("name"): p for p in (reference or {}).get("plants") or []}
    out = []
    for pl in record.get("plants") or []:
        ol = pl.get("open_loop")
        if ol is None and reference is not None:
            rp = ref.get(pl.get("name"))
            want, got = _num(pl.get("open_loop_d_tot")), None
            if rp is not None:
                got = _num((rp.get("scoring") or {}).get("d_tot"))
            if want is None or got is None or not math.isclose(want, got, rel_tol=_REL_TOL):
                raise ValueError(f"reference record does not hold plant {pl.get('name')!r} "
                                 f"with open-loop D_tot {want!r} (found {got!r})")
            ol = rp.get("scoring")
        row = {"name": pl.get("name")}
        for conv, (k, ku) in SCORE_KEYS.items():
            row[k], row[ku] = band_score(pl.get("scoring"), ol, R, P, conv)
        out.append(row)
    return out


def record_scores(record: Mapping, reference: Mapping | None = None) -> dict:
    """Scores of a record's scoring band, recomputed from its raw figures.

    Parameters
    ----------
    record : Mapping
        A result record.  An evaluation is scored from ``summary.scoring`` against
        ``summary.scoring.open_loop``; a robustness record per plant
        (:func:`plant_scores`), its score the worst (lowest) plant's, with that plant's
        uncertainty.
    reference : Mapping, optional
        For a robustness record without per-plant open-loop blocks: the task's open-loop
        robustness record (:func:`plant_scores`).

    Returns
    -------
    dict
        ``score``, ``score_std``, ``score_dbmean``, ``score_dbmean_std`` (None where not
        defined); robustness records add ``plants`` (:func:`plant_scores`) and
        ``worst_plant`` (the plant of lowest score).
    """
    if record.get("kind") == "robustness":
        plants = plant_scores(record, reference)
        out: dict = {"plants": plants}
        for k, ku in SCORE_KEYS.values():
            scored = [p for p in plants if p[k] is not None]
            worst = min(scored, key=lambda p: p[k]) if scored else None
            out[k] = worst[k] if worst else None
            out[ku] = worst[ku] if worst else None
            if k == "score":
                out["worst_plant"] = worst["name"] if worst else None
        return out
    sc = (record.get("summary") or {}).get("scoring") or {}
    R, P = _realisations(record), _analysed_periods(record)
    out = {}
    for conv, (k, ku) in SCORE_KEYS.items():
        out[k], out[ku] = band_score(sc, sc.get("open_loop"), R, P, conv)
    return out


def check_stored(record: Mapping, where: str = "record", rel_tol: float = 1e-9) -> None:
    """Refuse a record whose stored score fields disagree with their recomputation.

    Raises
    ------
    ValueError
        Naming ``where`` and the field, if a stored ``summary.scoring`` score differs from
        :func:`record_scores` (a robustness record's stored per-plant scores included).
    """
    fresh = record_scores(record) if record.get("kind") != "robustness" or all(
        "open_loop" in p for p in record.get("plants") or []) else None
    if fresh is None:
        return
    blocks = [("summary.scoring", ((record.get("summary") or {}).get("scoring") or {}),
               fresh)]
    if record.get("kind") == "robustness":
        blocks += [(f"plants[{i}].scoring", pl.get("scoring") or {}, fp)
                   for i, (pl, fp) in enumerate(zip(record.get("plants") or [],
                                                    fresh["plants"], strict=True))]
    for path, block, ref in blocks:
        for k in (k for pair in SCORE_KEYS.values() for k in pair):
            if k not in block:
                continue
            a, b = _num(block[k]), ref[k]
            same = (a is None and b is None) or (
                a is not None and b is not None and math.isclose(a, b, rel_tol=rel_tol,
                                                                 abs_tol=1e-12))
            if not same:
                raise ValueError(f"{where}: stored {path}.{k} = {block[k]!r} differs from its "
                                 f"recomputation from the raw figures ({b!r})")
