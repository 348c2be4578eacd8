"""Independent truth for the identification tests: SDOF Lur'e plants under held input.

Not the project's simulator: every sample interval is integrated by scipy's ``solve_ivp``
(DOP853, rtol 1e-10) with the input held constant over it (zero-order hold, as a sampled
experiment applies it); the output ``y(k)`` is the displacement at the start of interval
``k``, beside ``u(k)``.  Plant per row::

    m ÿ + c ẏ + k y + kq y² + kc y³ + ka y|y| + kt tanh(y/at) = u

All rows (realisations, plants) are integrated together as one vector ODE, so a batch of
data sets costs one pass over the samples.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp


@dataclass(frozen=True)
class Plant:
    """Parameters of one SDOF plant (SI units)."""

    m: float = 1.0
    c: float = 10.0
    k: float = 500.0
    kq: float = 0.0
    kc: float = 0.0
    ka: float = 0.0
    kt: float = 0.0
    at: float = 1.0


@dataclass
class Design:
    """A periodic experiment: ``R`` realisations of ``P`` periods of ``N`` samples."""

    plant: Plant
    bins: np.ndarray
    rms: float
    R: int
    P: int
    seed: int
    u: np.ndarray = field(default=None, repr=False)  # (R, P, N)
    y: np.ndarray = field(default=None, repr=False)


def multisine(bins, N, rms, R, seed) -> np.ndarray:
    """Flat-amplitude random-phase multisine on ``bins``, RMS ``rms``, shape (R, N)."""
    rng = np.random.default_rng(seed)
    X = np.zeros((R, N // 2 + 1), dtype=complex)
    X[:, bins] = np.exp(2j * np.pi * rng.random((R, len(bins))))
    x = np.fft.irfft(X, n=N, axis=-1)
    return x * rms / np.sqrt(np.mean(x**2, axis=-1, keepdims=True))


def simulate(designs, N, fs, rtol=1e-10):
    """Fill ``u`` and ``y`` of every design (all rows integrated together)."""
    rows_u, par = [], []
    for d in designs:
        u1 = multisine(d.bins, N, d.rms, d.R, d.seed)
        d.u = np.tile(u1[:, None, :], (1, d.P, 1))
        p = d.plant
        for _ in range(d.R):
            par.append([p.m, p.c, p.k, p.kq, p.kc, p.ka, p.kt, p.at])
        rows_u.append(d.u.reshape(d.R, -1))
    P_max = max(d.P for d in designs)
    n_tot = P_max * N
    U = np.zeros((len(par), n_tot))
    i = 0
    for d, ur in zip(designs, rows_u, strict=True):
        U[i:i + d.R, :ur.shape[1]] = ur
        i += d.R
    m, c, k, kq, kc, ka, kt, at = np.asarray(par, dtype=np.float64).T
    nr = len(par)

    def rhs(_t, x, u):
        y, v = x[:nr], x[nr:]
        f = k * y + kq * y * y + kc * y**3 + ka * y * np.abs(y) + kt * np.tanh(y / at)
        return np.concatenate([v, (u - c * v - f) / m])

    dt = 1.0 / fs
    x = np.zeros(2 * nr)
    Y = np.empty((nr, n_tot))
    for n in range(n_tot):
        Y[:, n] = x[:nr]
        sol = solve_ivp(rhs, (0.0, dt), x, method="DOP853", rtol=rtol, atol=1e-16,
                        args=(U[:, n],), first_step=dt)
        if not sol.success:
            raise RuntimeError(sol.message)
        x = sol.y[:, -1]
    i = 0
    for d in designs:
        d.y = Y[i:i + d.R, :d.P * N].reshape(d.R, d.P, N)
        i += d.R
    return designs


def val_error(model, u, y) -> float:
    """Validation error [%] of ``model`` on one realisation ``u, y`` of shape (P, N)."""
    from fblin_gym.ident.pnlss import validate_model

    return validate_model(model, u, y)[0]
