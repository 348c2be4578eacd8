"""Nonlinear MPC on a PNLSS model: a real-time iteration (RTI) built with CasADi.

The peer of the linearising MPC (:mod:`fblin_gym.control.mpc`): the same cost on the same
model, but the predictions use the nonlinear model itself instead of the linearising
disturbance estimate.  CasADi is an optional dependency (``pip install "fblin-gym[nmpc]"``);
it is imported only when a problem is built.

Problem at agent sample ``i`` (horizon ``N = Np_max``, decision inputs ``u_0 … u_{N−1}``
for ``u(i) … u(i+N−1)``, states ``x_1 … x_N``, multiple shooting)::

    min   Q Σ_j w_j (C x_{j+1} + D u_j − y_ref(i+j+1))²  +  R_Δ Σ_j (u_j − u_{j−1})²
    s.t.  x_{j+1} = A x_j + B u_j + E ζ(C x_j + D u_j) + d,     x_0 = x̂(i),  u_{−1} = u(i−1)
          −u_max ≤ u_j ≤ u_max

with ``w_j = 1`` for ``j < Np = Np_max − i`` and 0 beyond: the dynamic horizon of the
linearising MPC (references known up to the end of the outer period).  The inputs beyond
``Np`` only cost ``R_Δ`` increments, so they settle on ``u_{Np−1}`` and the optimum is that
of the horizon-``Np`` problem.  The predicted output is the environment's sampled output
``y(i+j+1) = C x(i+j+1) + D u(i+j)`` (the ``"sampled"`` convention of
:mod:`~fblin_gym.control.mpc`, equal to its default for ``D = 0``).

Integral action.  The velocity form of the linearising MPC is the positional model plus a
constant state disturbance equal to the last one-step model residual; the NMPC uses that
disturbance explicitly::

    d = x̂(i) − (A x̂(i−1) + B u(i−1) + E ζ(C x̂(i−1) + D u(i−1)))

At an episode start ``x̂(i−1) = x̂(i)`` (the linearising MPC's ``Δx = 0``), exact for a
plant at rest.

Real-time iteration.  One Gauss–Newton step per sample: the residuals and shooting
constraints are linearised at the previous solution shifted by one sample (the gaps are
kept), the linearised states are eliminated (condensing) and the dense box-constrained QP
in the input corrections is solved by CasADi's ``qrqp``.  Linearisation and condensing are
one CasADi function, compiled to machine code with the system C compiler (``jit``) when one
is found and run by CasADi's virtual machine otherwise; :class:`NonlinearMPC` calls the
whole step through CasADi's zero-copy function buffer.

Measured on the ideal Duffing oscillator (horizon 10, one plant, a loaded 2-core machine):
this step costs 5 µs through the buffer and 48 µs through an ordinary call (argument
conversion); ``nlpsol("sqpmethod")`` with ``qrqp`` and ``max_iter=1`` on the same problem
(exact Hessian, jit) costs 346 µs per call, 57 µs of it inside the solver.  With qpOASES
instead of ``qrqp`` the closed-loop step took 1.5× as long (and qpOASES prints its licence
banner for every solver instance).
"""

from __future__ import annotations

import atexit
import importlib
import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass

import numpy as np

from .._validate import as_float
from ..ident.model import PNLSSModel

__all__ = ["NMPC_INSTALL_HINT", "NMPCProblem", "NonlinearMPC", "import_casadi",
           "nmpc_problem"]

NMPC_INSTALL_HINT = 'pip install "fblin-gym[nmpc]"'


def import_casadi():
    """CasADi, or a ``ModuleNotFoundError`` naming the extra that installs it."""
    try:
        return importlib.import_module("casadi")
    except ImportError as exc:
        raise ModuleNotFoundError(f"the NMPC agents need CasADi: {NMPC_INSTALL_HINT}",
                                  name="casadi") from exc


def _zeta(ca, basis, y):
    """CasADi expressions of the basis functions ``ζ(y)`` (list of length s)."""
    out = []
    for t in basis:
        if t.kind == "pow":
            z = y
            for _ in range(t.p - 1):
                z = z * y
        elif t.kind == "spow":
            z = y
            for _ in range(t.p - 1):
                z = z * ca.fabs(y)
        elif t.kind == "tanh":
            z = ca.tanh(y / t.scale)
        else:  # pragma: no cover - PNLSSModel rejects user terms
            raise ValueError(f"basis term {t.label!r} cannot be used by the NMPC")
        out.append(z)
    return out


def _compiler() -> str | None:
    for name in ("gcc", "cc", "clang"):
        if shutil.which(name):
            return name
    return None


@dataclass(frozen=True, eq=False)
class NMPCProblem:
    """The compiled per-sample problem of :class:`NonlinearMPC` (one per model and tuning).

    Attributes
    ----------
    linearise : casadi.Function
        ``(w, p) -> (H, g, S, s0)``: the condensed Gauss–Newton QP ``½ δuᵀ H δu + gᵀ δu`` in
        the input corrections at the trajectory ``w = [u_0 … u_{N−1}, x_1 … x_N]`` and the
        affine map ``δx = S δu + s0`` of the linearised states.
    qp : casadi.Function
        The box-constrained QP solver (``qrqp``).
    step : casadi.Function
        ``(w, p) -> w_next``: ``iterations`` Gauss–Newton steps (linearise, solve, update).
    model : PNLSSModel
    N : int
        Horizon (``Np_max``).
    Q, R_delta, u_max : float
    iterations : int
        Gauss–Newton steps per sample (1: the real-time iteration).
    compiled : bool
        Whether ``linearise`` runs as machine code (``False``: CasADi's virtual machine).
    """

    linearise: object
    qp: object
    step: object
    model: PNLSSModel
    N: int
    Q: float
    R_delta: float
    u_max: float
    iterations: int
    compiled: bool

    @property
    def n_w(self) -> int:
        """Length of the trajectory vector ``w``."""
        return self.N * (1 + self.model.order)

    @property
    def n_p(self) -> int:
        """Length of the parameter vector ``[x̂(i), x̂(i−1), u(i−1), y_ref (N), w (N)]``."""
        return 2 * self.model.order + 1 + 2 * self.N


_PROBLEMS: dict = {}


def _key(model, *args):
    arrs = (model.A, model.B, model.C, model.E)
    return (tuple(a.tobytes() for a in arrs), float(model.D),
            tuple(t.code for t in model.basis), *args)


def nmpc_problem(model: PNLSSModel, Q: float, R_delta: float, Np_max: int, u_max: float,
                 iterations: int = 1, jit: bool = True) -> NMPCProblem:
    """Build (or reuse, within a process) the RTI problem for a model and tuning.

    Parameters
    ----------
    model : PNLSSModel
        Prediction model at the agent rate.
    Q, R_delta : float
        Tracking and input-increment weights, > 0 (the task's tuning).
    Np_max : int
        Horizon, >= 1 (the task's ``np_max``).
    u_max : float
        Input bound, > 0.
    iterations : int
        Gauss–Newton steps per sample, >= 1 (1: the real-time iteration).
    jit : bool
        Compile the linearisation with the C compiler (falls back to CasADi's virtual
        machine, with one warning, when no compiler is found).

    Returns
    -------
    NMPCProblem
    """
    if not isinstance(model, PNLSSModel):
        raise TypeError(f"model must be a PNLSSModel, got {type(model).__name__}")
    Q = as_float("Q", Q, gt=0)
    R_delta = as_float("R_delta", R_delta, gt=0)
    u_max = as_float("u_max", u_max, gt=0)
    if isinstance(Np_max, bool) or not isinstance(Np_max, int | np.integer) or Np_max < 1:
        raise ValueError(f"Np_max must be an int >= 1, got {Np_max!r}")
    if isinstance(iterations, bool) or not isinstance(iterations, int | np.integer) or \
            not 1 <= iterations <= 100:
        raise ValueError(f"iterations must be an int in [1, 100], got {iterations!r}")
    if not isinstance(jit, bool):
        raise TypeError(f"jit must be true or false, got {jit!r}")
    N, iterations = int(Np_max), int(iterations)
    cc = _compiler() if jit else None
    if jit and cc is None:
        warnings.warn("NMPC: no C compiler found (gcc, cc, clang); running the problem in "
                      "CasADi's virtual machine (slower)", RuntimeWarning, stacklevel=2)
    key = _key(model, N, Q, R_delta, u_max, iterations, cc)
    if key in _PROBLEMS:
        return _PROBLEMS[key]
    ca = import_casadi()
    n = model.order
    A, B, C, D, E = (ca.DM(model.A), ca.DM(model.B), ca.DM(model.C).T, model.D,
                     ca.DM(model.E))

    x_ = ca.SX.sym("x", n)
    u_ = ca.SX.sym("u")
    zeta = _zeta(ca, model.basis, ca.mtimes(C, x_) + D * u_)
    fx = ca.mtimes(A, x_) + B * u_
    if zeta:
        fx = fx + ca.mtimes(E, ca.vertcat(*zeta))
    f = ca.Function("f", [x_, u_], [fx])
    fA = ca.Function("fA", [x_, u_], [ca.jacobian(fx, x_), ca.jacobian(fx, u_)])

    w = ca.SX.sym("w", N * (1 + n))
    p = ca.SX.sym("p", 2 * n + 1 + 2 * N)
    U = w[:N]
    X = [w[N + j * n: N + (j + 1) * n] for j in range(N)]
    x0, x_last, u_prev = p[:n], p[n:2 * n], p[2 * n]
    d = x0 - f(x_last, u_prev)  # integral action: the last one-step model residual
    yref = p[2 * n + 1: 2 * n + 1 + N]
    wt = p[2 * n + 1 + N:]
    du = ca.SX.sym("du", N)
    sq, sr = np.sqrt(Q), np.sqrt(R_delta)
    res, dxs = [], []
    dx = ca.SX.zeros(n)
    x_prev = x0
    for j in range(N):
        Aj, Bj = fA(x_prev, U[j])
        gap = f(x_prev, U[j]) + d - X[j]
        dx = ca.mtimes(Aj, dx) + Bj * du[j] + gap
        dxs.append(dx)
        y = ca.mtimes(C, X[j] + dx) + D * (U[j] + du[j])
        res.append(sq * wt[j] * (y - yref[j]))
        x_prev = X[j]
    for j in range(N):
        prev = u_prev if j == 0 else U[j - 1] + du[j - 1]
        res.append(sr * (U[j] + du[j] - prev))
    r = ca.vertcat(*res)
    dX = ca.vertcat(*dxs)
    Jr = ca.jacobian(r, du)
    r0 = ca.substitute(r, du, ca.SX.zeros(N))
    S = ca.jacobian(dX, du)
    s0 = ca.substitute(dX, du, ca.SX.zeros(N))
    H = ca.mtimes(Jr.T, Jr)
    g = ca.mtimes(Jr.T, r0)
    opts = {}
    if cc is not None:  # the generated source and library go to a private temporary folder,
        tmp = tempfile.mkdtemp(prefix="fblin_gym_nmpc_")  # removed when the process exits
        atexit.register(shutil.rmtree, tmp, True)
        opts = {"jit": True, "compiler": "shell", "jit_cleanup": False, "jit_temp_suffix": True,
                "jit_name": "nmpc",
                "jit_options": {"compiler": cc, "flags": ["-O2"], "verbose": False,
                                "cleanup": False,
                                "directory": tmp + os.sep}}
    lin = ca.Function("nmpc_linearise", [w, p], [ca.densify(H), ca.densify(g),
                                                ca.densify(S), ca.densify(s0)],
                      ["w", "p"], ["H", "g", "S", "s0"], opts)
    qp = ca.conic("nmpc_qp", "qrqp", {"h": ca.Sparsity.dense(N, N),
                                         "a": ca.Sparsity(0, N)},
                  {"print_iter": False, "print_header": False, "print_info": False,
                   "error_on_fail": False})
    # one RTI step as a single function: linearise, solve the QP, update the trajectory
    wm = ca.MX.sym("w", N * (1 + n))
    pm = ca.MX.sym("p", 2 * n + 1 + 2 * N)
    wk = wm
    for _ in range(iterations):
        Hk, gk, Sk, s0k = lin(wk, pm)
        sol = qp(h=Hk, g=gk, lbx=-u_max - wk[:N], ubx=u_max - wk[:N])
        duk = sol["x"]
        wk = wk + ca.vertcat(duk, ca.mtimes(Sk, duk) + s0k)
    step = ca.Function("nmpc_step", [wm, pm], [wk], ["w", "p"], ["w_next"])
    prob = NMPCProblem(linearise=lin, qp=qp, step=step, model=model, N=N, Q=Q,
                       R_delta=R_delta, u_max=u_max, iterations=iterations,
                       compiled=cc is not None)
    _PROBLEMS[key] = prob
    return prob


class NonlinearMPC:
    """Batched NMPC by real-time iteration, one warm-started trajectory per plant.

    Parameters
    ----------
    model : PNLSSModel
        Prediction model at the agent rate.
    Q, R_delta : float
        Tracking and input-increment weights, > 0.
    Np_max : int
        Inner samples per outer sample (the horizon), >= 1.
    u_max : float
        Input bound, > 0.
    iterations : int
        Gauss–Newton steps per sample (1: the real-time iteration).
    jit : bool
        Compile the problem with the C compiler (module docstring).

    Examples
    --------
    Per agent sample ``i`` (as :class:`~fblin_gym.control.mpc.LinearisingMPC`)::

        nmpc.reset(n_plants)
        ...
        u = nmpc.step(x_hat, y_ref_preview, sub, u_prev)
    """

    def __init__(self, model: PNLSSModel, Q: float, R_delta: float, Np_max: int,
                 u_max: float, iterations: int = 1, jit: bool = True):
        self.problem = nmpc_problem(model, Q, R_delta, Np_max, u_max, iterations, jit)
        self.model = model
        N = self.problem.N
        self._mask = np.tril(np.ones((N, N)))[::-1]  # row i: 1 for j < N − i
        self._W = None
        self._x_prev = None
        self._fresh = None

    @property
    def Np_max(self) -> int:
        """Horizon."""
        return self.problem.N

    @property
    def n_plants(self) -> int:
        """Batch size set by :meth:`reset` (0 before)."""
        return 0 if self._fresh is None else self._fresh.shape[0]

    @property
    def trajectories(self) -> np.ndarray:
        """Warm-start trajectories ``[u_0 … u_{N−1}, x_1 … x_N]``, shape (n_plants, n_w)."""
        if self._W is None:
            raise RuntimeError("call reset(n_plants) first")
        return self._W.copy()

    def reset(self, n_plants: int) -> None:
        """Start episodes for ``n_plants`` plants (the next step starts cold)."""
        if isinstance(n_plants, bool) or not isinstance(n_plants, int | np.integer) or \
                n_plants < 1:
            raise ValueError(f"n_plants must be an int >= 1, got {n_plants!r}")
        n_pl, pr = int(n_plants), self.problem
        if self._W is None or self._W.shape[0] != n_pl:
            # row-major (n_plants, ·) arrays are the column-major (·, n_plants) matrices of the
            # mapped function: CasADi reads and writes them in place (no conversion per call)
            self._W = np.zeros((n_pl, pr.n_w))
            self._P = np.zeros((n_pl, pr.n_p))
            self._Wn = np.zeros((n_pl, pr.n_w))
            f = pr.step if n_pl == 1 else pr.step.map(n_pl)
            buf, self._eval = f.buffer()
            buf.set_arg(0, memoryview(self._W.reshape(-1)))
            buf.set_arg(1, memoryview(self._P.reshape(-1)))
            buf.set_res(0, memoryview(self._Wn.reshape(-1)))
            self._buf = (f, buf)  # keep the function and its buffer alive
        self._W[...] = 0.0
        self._x_prev = np.zeros((n_pl, self.model.order))
        self._fresh = np.ones(n_pl, dtype=np.bool_)

    def reset_plants(self, plants) -> None:
        """Restart the episodes of some plants (indices or mask)."""
        if self._fresh is None:
            raise RuntimeError("call reset(n_plants) first")
        self._fresh[np.asarray(plants)] = True

    def step(self, x_hat, y_ref_preview, i, u_prev) -> np.ndarray:
        """Input ``u(i)`` for every plant; shifts each trajectory for the next sample.

        Parameters
        ----------
        x_hat : ndarray, shape (n_plants, n)
            State estimate ``x̂(i)``.
        y_ref_preview : ndarray, shape (n_plants, Np_max)
            ``y_ref(i+1 … i+Np | k)`` in the first ``Np = Np_max − i`` columns.
        i : int or ndarray of int, shape (n_plants,)
            Sub-sample index ``0 … Np_max − 1``.
        u_prev : ndarray, shape (n_plants,)
            ``u(i−1)``.

        Returns
        -------
        u : ndarray, shape (n_plants,)
        """
        if self._fresh is None:
            raise RuntimeError("call reset(n_plants) before step()")
        W, P = self._W, self._P
        n_pl, n, N = W.shape[0], self.model.order, self.problem.N
        x_hat = np.asarray(x_hat, dtype=np.float64)
        if x_hat.shape != (n_pl, n):
            raise ValueError(f"x_hat must have shape {(n_pl, n)}, got {x_hat.shape}")
        y_ref_preview = np.asarray(y_ref_preview, dtype=np.float64)
        if y_ref_preview.shape != (n_pl, N):
            raise ValueError(f"y_ref_preview must have shape {(n_pl, N)}, got "
                             f"{y_ref_preview.shape}")
        ii = np.asarray(i)
        if ii.dtype.kind not in "iu" or ii.shape not in ((), (n_pl,)) or ii.min() < 0 or \
                ii.max() > N - 1:
            raise ValueError(f"i must be integers in [0, Np_max - 1] = [0, {N - 1}], got {i!r}")
        P[:, :n] = x_hat
        P[:, 2 * n] = u_prev
        P[:, 2 * n + 1:2 * n + 1 + N] = y_ref_preview
        P[:, 2 * n + 1 + N:] = self._mask[ii]
        fresh = self._fresh
        if fresh.any():  # cold start: x̂(i−1) = x̂(i), hold u(i−1), stay at x̂(i)
            self._x_prev[fresh] = x_hat[fresh]
            W[fresh, :N] = P[fresh, 2 * n, None]
            W[fresh, N:] = np.tile(x_hat[fresh], (1, N))
        P[:, n:2 * n] = self._x_prev
        if not np.isfinite(P).all():
            raise ValueError("NMPC input is not finite; check that x_hat, u_prev and the "
                             "reference preview are finite")
        self._eval()
        Wn = self._Wn
        if not np.isfinite(Wn).all():
            bad = np.flatnonzero(~np.isfinite(Wn).all(axis=1))
            raise ValueError(f"NMPC solution is not finite for plants {bad.tolist()}")
        u = np.clip(Wn[:, 0], -self.problem.u_max, self.problem.u_max)
        # shift by one sample, repeating the last input and state
        W[:, :N - 1] = Wn[:, 1:N]
        W[:, N - 1] = Wn[:, N - 1]
        W[:, N:-n] = Wn[:, N + n:]
        W[:, -n:] = Wn[:, -n:]
        self._x_prev[...] = x_hat
        fresh[...] = False
        return u
