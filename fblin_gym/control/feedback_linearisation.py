"""Classical feedback-linearisation laws (thesis sections 1.1–1.2), as pure batched functions.

The benchmark compares three classical ways of making the input–output map of a Lur'e plant
``ẋ = A x + B u + E ζ(y)``, ``y = C x`` linear with the plant's underlying linear part
(the target, see docs/protocol.md) against the thesis' linearising MPC.  None of them has
integral action: what a law does not cancel stays in the output.

1. Physics-based cancellation, :func:`physics_cancellation`.  For a *matched*
   nonlinearity — one that enters through the input channel, ``E = −B gᵀ`` (Duffing:
   ``g = [kq, kc]``; the beam's digital spring: ``g = [kc]``; see :func:`matched_gains`) —
   ``u = v + kq y² + kc y³`` turns the plant into ``ẋ = A x + B v``: the linear dynamics
   are preserved, exactly, in continuous time with the exact output and parameters.
2. Textbook input–output linearisation (thesis eq. (1.4)), :func:`lie_derivatives` and
   :func:`io_linearisation`.  With relative degree ρ = 2 (``C B = 0``, ``C E = 0``:
   force-to-displacement) the law ``u = (w − L_f²h(x)) / (L_g L_f h)`` cancels *all*
   dynamics, ``ÿ = w``; the outer linear law :func:`target_outer_law` then imposes the
   target, ``w = C A_t² x + C A_t B_t v``, which for a 2-state target is the pole
   placement ``w = −a₀ y − a₁ ẏ + b₀ v`` with ``s² + a₁ s + a₀`` the target's
   characteristic polynomial (:func:`chain_gains`).  For a matched nonlinearity and an
   outer law built from the plant's own linear part the two stages collapse algebraically
   to law 1 — what differs in practice is the signal each is computed from (the state,
   true or estimated, rather than the measured output) and therefore its sensitivity to
   state estimation.
3. Data-driven one-step inverse of the identified model (1.3), :func:`one_step_inverse`.
   In discrete time the input appears after one step whenever ``C B ≠ 0`` (relative degree
   1 — always the case for a sampled, identified model, thesis 1.2), and
   ``u(k) = (y_ref(k+1) − C A x − C E ζ(y)) / (C B)`` places the next model output on
   the reference: deadbeat.  Its internal (zero) dynamics are the zeros of the model's
   linear part: a ZOH-sampled relative-degree-2 plant has a sampling zero near −1, on or
   just outside the unit circle for an identified model, so the inverse rings or diverges
   at the Nyquist frequency — the thesis' "not reliable in practice", measurable.

All of them are sampled-data implementations in the benchmark: the law is evaluated at
the sample instants and its output held over the sample (ZOH), so the continuous-time
cancellations of laws 1 and 2 are exact only at the sample instants; in between the held
``ζ(y(t))`` lags the true ``ζ(y)`` by about half a sample.

Shapes: batches of plants lead, ``x`` is (n_plants, n), scalar signals (n_plants,); every
function broadcasts a scalar/1-D signal the NumPy way.  Float64 throughout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..ident.model import PNLSSModel
from ..systems.basis import Basis, as_basis

__all__ = [
    "INVERSE_FEEDTHROUGH",
    "IOLaw",
    "chain_gains",
    "inverse_gain",
    "io_law",
    "io_linearisation",
    "lie_derivatives",
    "matched_cancellation",
    "matched_gains",
    "one_step_inverse",
    "physics_cancellation",
    "target_outer_law",
]

INVERSE_FEEDTHROUGH = ("exclude", "sampled")
_RTOL_STRUCT = 1e-12  # structural zeros (C B = 0, C E = 0, matching) relative to their scale


def _finite_scalar(name: str, value) -> float:
    try:
        val = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a real number, got {value!r}") from None
    if not np.isfinite(val):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return val


def _finite_array(name: str, value) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    return a


def physics_cancellation(v, y, kq: float = 0.0, kc: float = 0.0) -> np.ndarray:
    """Physics-based linearisation ``u = v + kq y² + kc y³`` (law 1).

    Parameters
    ----------
    v : array_like, shape (n_plants,) or broadcastable
        Outer-loop input (the input of the linear dynamics to preserve) [N or V].
    y : array_like, same shape as ``v``
        Output the nonlinearity is evaluated on: the measured output, a filtered
        estimate, or the true output [m].
    kq, kc : float
        Quadratic [N/m²] and cubic [N/m³] stiffness of the first-principles model
        (Duffing, Table 3.1: 5e4 and 1e8; the beam's digital spring: ``kq = 0``,
        ``kc = 2e9`` V/m³).

    Returns
    -------
    u : ndarray, broadcast shape of ``v`` and ``y``
        Plant input.

    Notes
    -----
    Assumptions: the nonlinearity is matched, ``E = −B [kq, kc]ᵀ`` (it acts as a force
    on the input channel, :func:`matched_gains`); ``kq``, ``kc`` are the plant's; ``y`` is
    the plant's output at the instant the input acts.  Then
    ``m ÿ + c ẏ + k y + kq y² + kc y³ = u`` becomes ``m ÿ + c ẏ + k y = v`` exactly — the
    linear dynamics are preserved, not replaced.  Violations (parameter error, noise on
    ``y``, the ZOH hold of ``u`` over a sample while ``y`` moves) leave a residual force
    ``Δkq y² + Δkc y³`` (or ``kc (y³ − y_used³)``) with no integral action to remove it.

    Examples
    --------
    >>> float(physics_cancellation(0.1, 1e-3, kq=5e4, kc=1e8))
    0.25
    """
    kq = _finite_scalar("kq", kq)
    kc = _finite_scalar("kc", kc)
    v = _finite_array("v", v)
    y = _finite_array("y", y)
    return v + (kq + kc * y) * (y * y)


def matched_cancellation(v, y, gains, basis) -> np.ndarray:
    """Law 1 for any matched nonlinearity: ``u = v + Σ_j g_j ζ_j(y)``.

    The general form of :func:`physics_cancellation` for a plant whose nonlinearity is
    ``E ζ(y)`` with ``E = −B gᵀ`` (:func:`matched_gains`) and any basis ``ζ``
    (:mod:`fblin_gym.systems.basis`: ``y|y|``, ``tanh``, user functions).

    Parameters
    ----------
    v, y : array_like, shape (n_plants,)
    gains : array_like, shape (s,)
        Input-referred coefficients ``g`` (the believed plant's).
    basis : Basis or tuple of int
        The output functions ``ζ``.

    Returns
    -------
    u : ndarray, shape (n_plants,)

    Examples
    --------
    >>> float(matched_cancellation(0.1, 1e-3, [5e4, 1e8], (2, 3)))
    0.25
    """
    bas = as_basis(basis)
    g = _finite_array("gains", gains)
    if g.shape != (len(bas),):
        raise ValueError(f"gains must have shape ({len(bas)},) (one per basis term), got "
                         f"{g.shape}")
    v = _finite_array("v", v)
    y = _finite_array("y", y)
    return v + bas.eval(y) @ g


def matched_gains(B, E, tol: float = 1e-9) -> np.ndarray:
    """Gains ``g`` with ``E = −B gᵀ``: the nonlinearity acts through the input channel.

    Parameters
    ----------
    B : array_like, shape (n,)
        Input vector of the continuous plant.
    E : array_like, shape (n, s)
        Coefficients of the output monomials.
    tol : float
        Relative tolerance of the matching check, ``‖E + B gᵀ‖ <= tol ‖E‖``.

    Returns
    -------
    g : ndarray, shape (s,)
        Input-referred coefficient of each monomial (Duffing: ``[kq, kc]``).

    Raises
    ------
    ValueError
        If ``E`` is not in the span of ``B`` (no input ``u(y)`` can cancel it exactly).
    """
    B = _finite_array("B", B)
    E = _finite_array("E", E)
    if B.ndim != 1 or E.ndim != 2 or E.shape[0] != B.shape[0]:
        raise ValueError(f"B must have shape (n,) and E shape (n, s), got {B.shape} and "
                         f"{E.shape}")
    bb = float(B @ B)
    if bb == 0.0:
        raise ValueError("B must be non-zero")
    g = -(B @ E) / bb
    resid = np.linalg.norm(E + np.outer(B, g))
    if resid > tol * max(np.linalg.norm(E), np.finfo(float).tiny):
        raise ValueError(f"the nonlinearity is not matched (E is not −B gᵀ; relative "
                         f"residual {resid / np.linalg.norm(E):.2e} > tol={tol}): no "
                         "input-channel cancellation exists")
    return g


def _check_rho2(A, B, C, E):
    A = _finite_array("A", A)
    B = _finite_array("B", B)
    C = _finite_array("C", C)
    n = A.shape[0]
    if A.shape != (n, n) or B.shape != (n,) or C.shape != (n,):
        raise ValueError(f"A must be (n, n), B and C (n,), got {A.shape}, {B.shape}, "
                         f"{C.shape}")
    E = np.zeros((n, 0)) if E is None else _finite_array("E", E)
    if E.ndim != 2 or E.shape[0] != n:
        raise ValueError(f"E must have shape ({n}, s), got {E.shape}")
    cb = float(C @ B)
    scale = np.linalg.norm(C) * np.linalg.norm(B)
    if abs(cb) > _RTOL_STRUCT * scale:
        raise ValueError(f"relative degree is 1 (C B = {cb:.3e} ≠ 0); the ρ = 2 law "
                         "needs C B = 0")
    ce = C @ E
    if E.size and np.any(np.abs(ce) > _RTOL_STRUCT * np.linalg.norm(C)
                         * np.linalg.norm(E, axis=0)):
        raise ValueError(f"C E = {ce} ≠ 0: the nonlinearity reaches ẏ before the input "
                         "does (ρ = 2 law not applicable)")
    cab = float(C @ A @ B)
    if abs(cab) <= _RTOL_STRUCT * np.linalg.norm(C) * np.linalg.norm(A) * np.linalg.norm(B):
        raise ValueError("C A B = 0: relative degree > 2 (not supported)")
    return A, B, C, E, cab


def _basis_for(E, basis) -> Basis:
    bas = as_basis(basis)
    if len(bas) != E.shape[1]:
        raise ValueError(f"basis must have {E.shape[1]} terms (columns of E), got "
                         f"{list(bas.labels)}")
    return bas


def lie_derivatives(x, A, B, C, E=None, basis=()) -> tuple[np.ndarray, np.ndarray]:
    """``L_f² h(x)`` and ``L_g L_f h`` of a continuous Lur'e plant with relative degree 2.

    Plant (1.4) in Lur'e form: ``f(x) = A x + E ζ(C x)``, ``g = B``, ``h(x) = C x``, with
    ``C B = 0`` and ``C E = 0`` so that ``ẏ = L_f h = C A x`` and
    ``ÿ = L_f² h + L_g L_f h · u``.

    Parameters
    ----------
    x : array_like, shape (n_plants, n) or (n,)
        State.
    A : array_like, shape (n, n)
    B, C : array_like, shape (n,)
    E : array_like, shape (n, s), optional
        Coefficients of the output functions (none: linear plant).
    basis : Basis or tuple of int, length s
        ``ζ(y)`` (a tuple of ints: monomials ``y**p``).

    Returns
    -------
    lf2h : ndarray, shape (n_plants,) or ()
        ``C A (A x + E ζ(C x))``.
    lglfh : ndarray, shape ()
        ``C A B`` (constant for a Lur'e plant).

    Raises
    ------
    ValueError
        If the relative degree is not 2 (``C B ≠ 0``, ``C E ≠ 0`` or ``C A B = 0``).
    """
    A, B, C, E, cab = _check_rho2(A, B, C, E)
    bas = _basis_for(E, basis)
    x = _finite_array("x", x)
    if x.shape[-1] != A.shape[0]:
        raise ValueError(f"x must have shape (n_plants, {A.shape[0]}), got {x.shape}")
    CA = C @ A
    lf2h = x @ (CA @ A)
    if len(bas):
        y = x @ C
        cae = CA @ E
        z = bas.eval(y)
        for j in range(len(bas)):
            lf2h = lf2h + cae[j] * z[..., j]
    return lf2h, np.float64(cab)


def io_linearisation(x, w, A, B, C, E=None, basis=()) -> np.ndarray:
    """Textbook input–output linearisation, ρ = 2: ``u = (w − L_f²h(x)) / (L_g L_f h)``.

    Parameters
    ----------
    x : array_like, shape (n_plants, n)
        State of the plant (true, or an estimate).
    w : array_like, shape (n_plants,)
        Commanded second derivative of the output (output of the outer law,
        :func:`target_outer_law`).
    A, B, C, E, basis
        Continuous model of the plant, as in :func:`lie_derivatives`.

    Returns
    -------
    u : ndarray, shape (n_plants,)

    Notes
    -----
    With the exact model and the exact state at the instant ``u`` acts, ``ÿ = w``: the
    input–output map is a chain of two integrators (thesis section 1.1).  Assumptions:
    the model (all of ``A``, ``E``, not only the nonlinearity) is the plant's; the state
    is known; the zero dynamics (order ``n − 2``) are stable — none for the Duffing, the
    collocated (left half-plane) zeros for the beam.
    """
    lf2h, lglfh = lie_derivatives(x, A, B, C, E, basis)
    return (_finite_array("w", w) - lf2h) / lglfh


def chain_gains(A_t, B_t, C) -> tuple[float, float, float]:
    """Outer-law gains ``(a₀, a₁, b₀)`` that give the chain ``ÿ = w`` a 2-state target.

    For a target ``ẋ = A_t x + B_t v``, ``y = C x`` with ``n = 2`` and ``C B_t = 0``, its
    transfer function is ``b₀ / (s² + a₁ s + a₀)`` with ``a₁ = −tr A_t``,
    ``a₀ = det A_t`` and ``b₀ = C A_t B_t``; ``w = −a₀ y − a₁ ẏ + b₀ v`` on
    ``ÿ = w`` reproduces it (Cayley–Hamilton: ``C A_t² x = −a₁ C A_t x − a₀ C x``).
    Duffing: ``a₀ = k/m``, ``a₁ = c/m``, ``b₀ = 1/m``.

    Parameters
    ----------
    A_t : array_like, shape (2, 2)
    B_t, C : array_like, shape (2,)

    Returns
    -------
    a0, a1, b0 : float

    Raises
    ------
    ValueError
        If the target is not 2-state with relative degree 2.
    """
    A_t, B_t, C, _, cab = _check_rho2(A_t, B_t, C, None)
    if A_t.shape != (2, 2):
        raise ValueError(f"chain_gains needs a 2-state target, got A_t of shape "
                         f"{A_t.shape} (use target_outer_law)")
    return float(np.linalg.det(A_t)), float(-np.trace(A_t)), cab


def target_outer_law(x, v, A_t, B_t, C) -> np.ndarray:
    """Outer linear law imposing the target's dynamics on ``ÿ = w``.

    ``w = C A_t² x + C A_t B_t v``: the second derivative the target linear system would
    have at state ``x`` with input ``v``.  For ``n = 2`` this is exactly the pole
    placement ``w = −a₀ y − a₁ ẏ + b₀ v`` of :func:`chain_gains` (same numbers, by
    Cayley–Hamilton); for ``n > 2`` (the beam) it is its state-feedback generalisation.

    Parameters
    ----------
    x : array_like, shape (n_plants, n)
    v : array_like, shape (n_plants,)
        Outer-loop input.
    A_t : array_like, shape (n, n)
    B_t, C : array_like, shape (n,)
        Target linear dynamics (relative degree 2).

    Returns
    -------
    w : ndarray, shape (n_plants,)
    """
    A_t, B_t, C, _, cab = _check_rho2(A_t, B_t, C, None)
    x = _finite_array("x", x)
    if x.shape[-1] != A_t.shape[0]:
        raise ValueError(f"x must have shape (n_plants, {A_t.shape[0]}), got {x.shape}")
    return x @ (C @ A_t @ A_t) + cab * _finite_array("v", v)


@dataclass(frozen=True, eq=False)
class IOLaw:
    """Precomputed ρ = 2 law ``u = (w − L_f²h(x)) / L_gL_fh`` with ``w`` from the outer law.

    Build with :func:`io_law`; ``law(x, v)`` equals
    ``io_linearisation(x, target_outer_law(x, v, A_t, B_t, C), A, B, C, E, basis)``
    without re-validating the matrices at every sample.

    Attributes
    ----------
    kx : ndarray, shape (n,)
        ``(C A_t² − C A²) / C A B``: the state feedback.
    kz : ndarray, shape (s,)
        ``−C A E / C A B``: coefficients of the output functions ``ζ(C x)``.
    kv : float
        ``C A_t B_t / C A B``: gain of the outer input.
    C : ndarray, shape (n,)
    basis : Basis
    """

    kx: np.ndarray
    kz: np.ndarray
    kv: float
    C: np.ndarray
    basis: Basis

    def __call__(self, x, v) -> np.ndarray:
        """Plant input ``u`` (shape (n_plants,)) for states ``x`` (n_plants, n), inputs ``v``."""
        x = np.asarray(x, dtype=np.float64)
        u = x @ self.kx + self.kv * np.asarray(v, dtype=np.float64)
        if len(self.basis):
            z = self.basis.eval(x @ self.C)
            for j in range(len(self.basis)):
                u = u + self.kz[j] * z[..., j]
        return u


def io_law(A, B, C, E, basis, A_t, B_t) -> IOLaw:
    """The textbook ρ = 2 law with the target outer law, precomputed (:class:`IOLaw`).

    Parameters
    ----------
    A : array_like, shape (n, n)
    B, C : array_like, shape (n,)
    E : array_like, shape (n, s)
    basis : Basis or tuple of int, length s
        Continuous model of the plant (as in :func:`lie_derivatives`).
    A_t : array_like, shape (n, n)
    B_t : array_like, shape (n,)
        Target linear dynamics (output ``C x``).

    Returns
    -------
    IOLaw
    """
    A, B, C, E, cab = _check_rho2(A, B, C, E)
    bas = _basis_for(E, basis)
    A_t, B_t, _, _, cab_t = _check_rho2(A_t, B_t, C, None)
    if A_t.shape != A.shape:
        raise ValueError(f"A_t must have shape {A.shape}, got {A_t.shape}")
    CA = C @ A
    kx = (C @ A_t @ A_t - CA @ A) / cab
    kz = -(CA @ E) / cab
    for a in (kx, kz):
        a.setflags(write=False)
    C = C.copy()
    C.setflags(write=False)
    return IOLaw(kx, kz, cab_t / cab, C, bas)


def inverse_gain(model: PNLSSModel, feedthrough: str = "exclude") -> float:
    """One-step input gain of the model: ``C B`` or ``C B + D``.

    Parameters
    ----------
    model : PNLSSModel
    feedthrough : {"exclude", "sampled"}
        ``"exclude"``: the inverse targets the D-free output ``C x(k+1)`` (the thesis'
        target (1.5) excludes D); ``"sampled"``: it targets the sampled output
        ``C x(k+1) + D u(k)`` (the environment's convention, ``y(i) = C x(i) + D u(i−1)``).

    Returns
    -------
    float

    Raises
    ------
    ValueError
        On an unknown ``feedthrough`` or a gain that vanishes (relative degree > 1).
    """
    if not isinstance(model, PNLSSModel):
        raise TypeError(f"model must be a PNLSSModel, got {type(model).__name__}")
    if feedthrough not in INVERSE_FEEDTHROUGH:
        raise ValueError(f"feedthrough must be one of {INVERSE_FEEDTHROUGH}, got "
                         f"{feedthrough!r}")
    g = float(model.C @ model.B) + (model.D if feedthrough == "sampled" else 0.0)
    scale = np.linalg.norm(model.C) * np.linalg.norm(model.B) + abs(model.D)
    if abs(g) <= _RTOL_STRUCT * scale:
        raise ValueError(f"the model's one-step input gain is zero ({g:.3e}): relative "
                         "degree > 1, the one-step inverse does not exist")
    return g


def one_step_inverse(model: PNLSSModel, x, y, y_ref_next,
                     feedthrough: str = "exclude") -> np.ndarray:
    """Data-driven one-step inverse of the PNLSS model (1.3): deadbeat on ``y_ref``.

    ``u(k) = (y_ref(k+1) − C A x(k) − C E ζ(y(k))) / g`` with ``g = C B``
    (``feedthrough="exclude"``: the D-free output ``C x(k+1)`` lands on the reference) or
    ``g = C B + D`` (``"sampled"``: the sampled output ``C x(k+1) + D u(k)`` does).

    Parameters
    ----------
    model : PNLSSModel
        Discrete-time model at the agent rate, order ``n``.
    x : array_like, shape (n_plants, n)
        State estimate ``x̂(k)`` in the model's coordinates.
    y : array_like, shape (n_plants,)
        Output at which ζ is evaluated.  The model's state equation uses
        ``ζ(C x(k) + D u(k))``, which depends on the unknown ``u(k)``; pass the filtered
        output ``C x̂(k) + D u(k−1)`` (exact for ``D = 0``, an ``O(D Δu)`` approximation
        otherwise).
    y_ref_next : array_like, shape (n_plants,)
        Reference ``y_ref(k+1)``.
    feedthrough : {"exclude", "sampled"}
        See :func:`inverse_gain`.

    Returns
    -------
    u : ndarray, shape (n_plants,)

    Notes
    -----
    Assumptions: the model is the plant (the inverse is only as good as the one-step
    prediction); the state is known in the model's coordinates; the zeros of the model's
    linear part lie strictly inside the unit circle — they are the poles of the inverse's
    internal dynamics.  Sampling a relative-degree-2 plant with a ZOH puts a zero near −1
    (exact ZOH of the Duffing: −0.9997; an identified model can land outside, e.g.
    −1.014), so even with a perfect model the input rings at the Nyquist frequency, and
    with an identified one it grows until the actuator saturates.
    """
    g = inverse_gain(model, feedthrough)
    x = _finite_array("x", x)
    n = model.order
    if x.ndim != 2 or x.shape[1] != n:
        raise ValueError(f"x must have shape (n_plants, {n}), got {x.shape}")
    y = _finite_array("y", y)
    r = _finite_array("y_ref_next", y_ref_next)
    free = x @ (model.C @ model.A)
    if model.n_monomials:
        ce = model.C @ model.E
        z = model.zeta(y)
        for j in range(model.n_monomials):
            free = free + ce[j] * z[..., j]
    return (r - free) / g
