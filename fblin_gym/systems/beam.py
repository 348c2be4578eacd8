"""Flexible beam with a digital hardening spring (thesis chapter 4, Figure 4.3).

The physical beam is not available; its linear part is a two-mode modal model of the middle
collocated voice-coil / fibre-optic pair::

    G(s) = r₁/(s² + 2ζ₁ω₁s + ω₁²) + r₂/(s² + 2ζ₂ω₂s + ω₂²)

with f₁ = 3.565 Hz, ζ₁ = 0.1606, r₁ = 10.32 m/(V s²) (suspended rigid-body mode) and
f₂ = 38.68 Hz, ζ₂ = 0.01554, r₂ = 8.455 m/(V s²) (first flexible mode); DC gain
r₁/ω₁² + r₂/ω₂² = 0.02071 m/V.  Both residues are positive (collocated pair), so the zeros
of G are in the open left half-plane and the relative degree is 2.  The state is modal,
``x = [q₁, q̇₁, q₂, q̇₂]`` with ``y = q₁ + q₂``.

The artificial hardening spring is a *digital* feedback in the sensor–actuator loop at
``fs_sensor`` = 4096 Hz (sensor sample ``j``)::

    y_meas(j) = C x(j) + σ w(j),        w(j) ~ N(0, 1)
    u_act(j)  = u_cmd(j) − kc · y_meas(j − delay)³
    x(j+1)    = A_f x(j) + B_f u_act(j)

with ``(A_f, B_f)`` the exact ZOH discretisation at ``1/fs_sensor``: between sensor samples
the actuator voltage is held and the plant is linear, so the stepping is exact (no
integration error).  The command ``u_cmd`` is held over one agent sample of ``n_fast``
sensor samples.  The noisy sensor reading is fed back, so sensor noise enters the loop.

Initial condition of the delay line: the sample before the first one is taken equal to the
first sensor sample, ``y_meas(−1) := y_meas(0)`` (the environments and
:func:`simulate_beam` follow the same rule).

Do not use thesis Table B.2's identified linear part as the plant: in continuous time it is
non-minimum phase with relative degree 1 (identification artefacts) and with the cubic
feedback it diverges within 2 s at 0.015 V RMS (docs/protocol.md).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import numpy as np
from numba import njit

from .._validate import as_float
from .discretise import zoh
from .lure import LureSystem

__all__ = [
    "BEAM_MODES",
    "BEAM_SENSOR_NOISE",
    "BeamFastPlant",
    "BeamPlant",
    "beam",
    "beam_fast_soa",
    "beam_fast_soa_rows",
    "fast_plant",
    "modal_state_space",
    "simulate_beam",
]

BEAM_MODES = ((3.565, 0.1606, 10.32), (38.68, 0.01554, 8.455))
"""Modal parameters ``(f [Hz], ζ, r [m/(V s²)])`` of the two modes (rigid-body, flexible),
fitted to the linear part of the thesis' identified beam model (docs/protocol.md)."""

BEAM_SENSOR_NOISE = 1e-6
"""Standard deviation σ [m] of the fibre-optic sensor noise: the default of :func:`beam` and
the ``noise_std`` of the realistic beam tasks (in an environment the sensor noise is the
spec's ``noise_std``, in the observation and in the feedback loop)."""

SUPPORTED_DELAYS = (0, 1)
MAX_MODE_HZ = 1e9  # ω² stays far from overflow
MAX_DAMPING = 1e3


def modal_state_space(modes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Modal state space of ``G(s) = Σ_i r_i/(s² + 2ζ_iω_i s + ω_i²)``.

    Parameters
    ----------
    modes : sequence of (f, zeta, r)
        Natural frequency [Hz] (> 0), damping ratio (> 0) and residue of each mode.

    Returns
    -------
    A : ndarray, shape (2m, 2m)
        Block diagonal, block i ``[[0, 1], [-ω_i², -2ζ_iω_i]]``.
    B : ndarray, shape (2m,)
        ``[0, r_1, 0, r_2, …]``.
    C : ndarray, shape (2m,)
        ``[1, 0, 1, 0, …]`` (output = sum of the modal displacements).
    """
    modes = [tuple(float(p) for p in m) for m in modes]
    if not modes or any(len(m) != 3 for m in modes):
        raise ValueError(f"modes must be a non-empty sequence of (f, zeta, r), got {modes!r}")
    n = 2 * len(modes)
    A = np.zeros((n, n))
    B = np.zeros(n)
    C = np.zeros(n)
    for i, (f, zeta, r) in enumerate(modes):
        if not (math.isfinite(f) and 0 < f <= MAX_MODE_HZ):
            raise ValueError(f"mode {i}: frequency must be in (0, {MAX_MODE_HZ:g}] Hz, got {f}")
        if not (math.isfinite(zeta) and 0 < zeta <= MAX_DAMPING):
            raise ValueError(f"mode {i}: damping ratio must be in (0, {MAX_DAMPING:g}], got "
                             f"{zeta}")
        if not math.isfinite(r) or r == 0:
            raise ValueError(f"mode {i}: residue must be finite and nonzero, got {r}")
        w = 2 * math.pi * f
        A[2 * i, 2 * i + 1] = 1.0
        A[2 * i + 1, 2 * i] = -w * w
        A[2 * i + 1, 2 * i + 1] = -2.0 * zeta * w
        B[2 * i + 1] = r
        C[2 * i] = 1.0
    return A, B, C


def _ro(a) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class BeamPlant:
    """Frozen description of a continuous linear plant with a digital cubic output feedback.

    Use :func:`beam` to build the thesis' flexible beam.

    Attributes
    ----------
    A : ndarray, shape (n, n)
        Continuous state matrix of the linear part.
    B : ndarray, shape (n,)
        Input vector (actuator voltage → state).
    C : ndarray, shape (n,)
        Output vector (displacement).
    kc : float
        Cubic feedback gain [V/m³]: ``u_act = u_cmd − kc·y_meas(j − delay)³``.
    delay : int
        Feedback delay in sensor samples (0 or 1).
    fs_sensor : float
        Sensor–actuator loop rate [Hz].
    sensor_noise : float
        Standard deviation σ of the white Gaussian sensor noise [m].
    modes : tuple of (f, zeta, r)
        Modal parameters the linear part was built from.
    name : str
    input_unit, output_unit : str
    D : float
        Direct feedthrough, always 0 (force-to-displacement path).

    Notes
    -----
    Deliberately not a :class:`~fblin_gym.systems.LureSystem` subclass: the nonlinearity is a
    sampled feedback, not a continuous ``E ζ(y)`` term, and environments dispatch their
    kernel on the plant type.  Implements :class:`~fblin_gym.systems.plant.Plant`: it is
    stepped exactly (not ``integrated``), and :meth:`continuous_lure` is only an
    approximation (no sampling, no delay; not ``exact_lure``).  In an environment the sensor
    noise is the spec's ``noise_std``; ``sensor_noise`` is the default of
    :func:`simulate_beam`.
    """

    integrated: ClassVar[bool] = False
    exact_lure: ClassVar[bool] = False

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    kc: float
    delay: int
    fs_sensor: float
    sensor_noise: float
    modes: tuple = ()
    name: str = "beam"
    input_unit: str = "V"
    output_unit: str = "m"
    D: float = 0.0

    def __post_init__(self):
        A = _ro(self.A)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square, got shape {A.shape}")
        n = A.shape[0]
        for name in ("B", "C"):
            v = _ro(getattr(self, name))
            if v.shape != (n,):
                raise ValueError(f"{name} must have shape ({n},), got {v.shape}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "A", A)
        for name in ("A", "B", "C"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"{name} must be finite")
        kc = float(self.kc)
        if not math.isfinite(kc):
            raise ValueError(f"kc must be finite, got {self.kc}")
        if isinstance(self.delay, bool) or int(self.delay) != self.delay \
                or int(self.delay) not in SUPPORTED_DELAYS:
            raise ValueError(f"delay must be 0 or 1 sensor samples, got {self.delay!r} "
                             f"(longer delays are not implemented)")
        fs = float(self.fs_sensor)
        if not (math.isfinite(fs) and fs > 0):
            raise ValueError(f"fs_sensor must be finite and > 0 Hz, got {self.fs_sensor}")
        sig = float(self.sensor_noise)
        if not (math.isfinite(sig) and sig >= 0):
            raise ValueError(f"sensor_noise must be finite and >= 0, got {self.sensor_noise}")
        if float(self.D) != 0.0:
            raise ValueError(f"D must be 0 for a BeamPlant, got {self.D}")
        object.__setattr__(self, "kc", kc)
        object.__setattr__(self, "delay", int(self.delay))
        object.__setattr__(self, "fs_sensor", fs)
        object.__setattr__(self, "sensor_noise", sig)
        object.__setattr__(self, "modes", tuple(tuple(float(p) for p in m) for m in self.modes))
        object.__setattr__(self, "D", 0.0)

    @property
    def order(self) -> int:
        """State dimension n."""
        return self.A.shape[0]

    @property
    def dc_gain(self) -> float:
        """Static gain ``−C A⁻¹ B`` of the linear part [m/V]."""
        return float(-self.C @ np.linalg.solve(self.A, self.B))

    def linear_part(self) -> LureSystem:
        """The linear part ``(A, B, C, 0)`` as a nonlinearity-free :class:`LureSystem`."""
        return LureSystem(self.A, self.B, self.C, 0.0, np.zeros((self.order, 0)), (),
                          self.name + "-linear", self.input_unit, self.output_unit)

    def continuous_lure(self) -> LureSystem:
        """Continuous Lur'e approximation ``ẋ = A x + B u − kc B y³`` (no sampling, no delay).

        The model class (1.3) with ``ζ = [y³]``, ``E = −kc B``; it differs from the digital
        loop by the sensor-rate hold and delay (and ignores the sensor noise).
        """
        E = (-self.kc * self.B)[:, None]
        return LureSystem(self.A, self.B, self.C, 0.0, E, (3,), self.name + "-lure",
                          self.input_unit, self.output_unit)

    def substeps(self, dt: float, max_substeps: int | None = None) -> int:
        """0: the beam is stepped exactly, not integrated.

        Raises ``ValueError`` if the agent rate ``1/dt`` does not divide ``fs_sensor``, or
        if an agent sample holds more than ``max_substeps`` sensor samples.
        """
        m = self.n_fast(1.0 / float(dt))
        if max_substeps is not None and m > max_substeps:
            raise ValueError(f"fs_sensor = {self.fs_sensor:g} Hz gives {m} sensor samples per "
                             f"agent sample of {float(dt):g} s; at most {max_substeps} are "
                             "stepped per agent sample (use a lower fs_sensor)")
        return 0

    def describe(self) -> dict:
        """JSON-ready description: type, name, order, modes, ``kc``, delay, sensor rate."""
        return {"type": type(self).__name__, "name": self.name, "order": int(self.order),
                "modes": [list(m) for m in self.modes], "kc": self.kc, "delay": self.delay,
                "fs_sensor": self.fs_sensor}

    def fast_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """Exact ZOH ``(A_f, B_f)`` at the sensor period ``1/fs_sensor``.

        Returns
        -------
        A_f : ndarray, shape (n, n)
        B_f : ndarray, shape (n,)
        """
        return zoh(self.A, self.B, 1.0 / self.fs_sensor)

    def n_fast(self, fs_agent: float) -> int:
        """Sensor samples per agent sample, ``fs_sensor / fs_agent`` (must be an integer)."""
        fs_agent = float(fs_agent)
        if not (math.isfinite(fs_agent) and fs_agent > 0):
            raise ValueError(f"fs_agent must be finite and > 0 Hz, got {fs_agent}")
        ratio = self.fs_sensor / fs_agent
        m = round(ratio)
        if m < 1 or abs(ratio - m) > 1e-9 * ratio:
            raise ValueError(f"the agent rate must divide the sensor rate {self.fs_sensor} Hz "
                             f"(integer ratio), got fs_agent={fs_agent} Hz")
        return int(m)

    def replace(self, **changes) -> BeamPlant:
        """Return a copy with some fields replaced (like :func:`dataclasses.replace`)."""
        import dataclasses

        return dataclasses.replace(self, **changes)


def beam(f1: float = BEAM_MODES[0][0], zeta1: float = BEAM_MODES[0][1],
         r1: float = BEAM_MODES[0][2], f2: float = BEAM_MODES[1][0],
         zeta2: float = BEAM_MODES[1][1], r2: float = BEAM_MODES[1][2], kc: float = 2e9,
         delay: int = 1, fs_sensor: float = 4096.0,
         sensor_noise: float = BEAM_SENSOR_NOISE) -> BeamPlant:
    """Return the flexible beam with artificial hardening spring of thesis chapter 4.

    Parameters
    ----------
    f1, zeta1, r1 : float
        Rigid-body mode: frequency [Hz], damping ratio, residue [m/(V s²)].
    f2, zeta2, r2 : float
        First flexible mode, likewise.
    kc : float
        Cubic feedback gain [V/m³] (thesis: 2e9; 0 gives the linear beam).
    delay : int
        Feedback delay in sensor samples (thesis: 1; 0 is also supported).
    fs_sensor : float
        Sensor–actuator loop rate [Hz] (thesis: 4096).
    sensor_noise : float
        Sensor noise σ [m] (fibre-optic sensors, ≈ 1 µm).

    Returns
    -------
    BeamPlant

    Examples
    --------
    >>> p = beam()
    >>> round(p.dc_gain, 4)
    0.0207
    """
    # types here (real numbers, not strings or bools: a TypeError naming the parameter);
    # ranges in modal_state_space and BeamPlant
    f1, zeta1, r1, f2, zeta2, r2, kc, fs_sensor, sensor_noise = (
        as_float(k, v) for k, v in (("f1", f1), ("zeta1", zeta1), ("r1", r1), ("f2", f2),
                                    ("zeta2", zeta2), ("r2", r2), ("kc", kc),
                                    ("fs_sensor", fs_sensor), ("sensor_noise", sensor_noise)))
    if isinstance(delay, bool | np.bool_) or not isinstance(delay, numbers.Real):
        raise TypeError(f"delay must be an integer number of sensor samples (0 or 1), got "
                        f"{delay!r} ({type(delay).__name__})")
    modes = ((f1, zeta1, r1), (f2, zeta2, r2))
    A, B, C = modal_state_space(modes)
    return BeamPlant(A, B, C, kc=kc, delay=delay, fs_sensor=fs_sensor,
                     sensor_noise=sensor_noise, modes=modes, name="beam")


class BeamFastPlant(NamedTuple):
    """A beam as the sensor-rate kernels take it (:func:`fast_plant`).

    ``Af`` (n, n), ``Bf``/``C`` (n,), ``kc`` float; for :func:`beam_fast_soa_rows` (a beam
    per column) ``Af`` (B, n, n), ``Bf``/``C`` (B, n), ``kc`` (B,).
    """

    Af: np.ndarray
    """Exact ZOH state matrix at the sensor period."""
    Bf: np.ndarray
    C: np.ndarray
    kc: object
    """Cubic feedback gain [V/m³]."""
    delay: int
    """Feedback delay: 0 or 1 sensor samples."""
    n_fast: int
    """Sensor samples per agent sample."""


def fast_plant(plant: BeamPlant, fs_agent: float) -> BeamFastPlant:
    """:class:`BeamFastPlant` of ``plant`` driven at the agent rate ``fs_agent`` [Hz].

    Writeable C-contiguous copies: the plant's arrays are read-only, a different numba type
    from the writeable arrays an unpickled environment holds (that would compile a second
    kernel).
    """
    Af, Bf = plant.fast_matrices()
    return BeamFastPlant(np.array(Af, order="C"), np.array(Bf, order="C"),
                         np.array(plant.C, order="C"), float(plant.kc), int(plant.delay),
                         int(plant.n_fast(fs_agent)))


@njit(cache=True, inline="always")
def _cols_in(X, YFB, YM, U, lo, x, yfb, ym, u):
    """Copy columns ``lo…lo+m`` of the batch into the local work arrays (m = ``u.size``)."""
    for b in range(u.shape[0]):
        u[b] = U[lo + b]
        yfb[b] = YFB[lo + b]
        ym[b] = YM[lo + b]
        for i in range(x.shape[0]):
            x[i, b] = X[i, lo + b]


@njit(cache=True, inline="always")
def _cols_out(x, yfb, ym, lo, X, YFB, YM):
    """Copy the work arrays back to columns ``lo…`` of the batch."""
    for b in range(yfb.shape[0]):
        YFB[lo + b] = yfb[b]
        YM[lo + b] = ym[b]
        for i in range(x.shape[0]):
            X[i, lo + b] = x[i, b]


@njit(cache=True)
def beam_fast_soa(plant, sigma, X, sensor, U, W, lo, hi):
    """Advance columns ``lo:hi`` of a batch over one agent sample of ``W.shape[0]`` sensor samples.

    Parameters
    ----------
    plant : BeamFastPlant
        Sensor-rate matrices, output vector, cubic gain and delay (``n_fast`` is not read:
        ``W`` sets the number of sensor samples).
    sigma : float
        Sensor noise standard deviation.
    X : ndarray, shape (n, n_plants)
        States at sensor sample ``j``, structure-of-arrays; advanced to ``j + n_fast``.
    sensor : (YFB, YM)
        The last two sensor samples, arrays of shape (n_plants,): ``YFB`` holds
        ``y_meas(j − 1)`` in, ``y_meas(j + n_fast − 1)`` out; ``YM`` ``y_meas(j)`` in,
        ``y_meas(j + n_fast)`` out.
    U : ndarray, shape (n_plants,)
        Command held over the agent sample.
    W : ndarray, shape (n_fast, n_plants)
        Standard normal draws; row ``s`` is the noise of sensor sample ``j + s + 1``.
    lo, hi : int
        Column range.
    """
    Af, Bf, C, kc, delay = plant.Af, plant.Bf, plant.C, plant.kc, plant.delay
    YFB, YM = sensor
    n = X.shape[0]
    n_fast = W.shape[0]
    m = hi - lo
    x = np.empty((n, m))
    xn = np.empty((n, m))
    ua = np.empty(m)
    yfb = np.empty(m)
    ym = np.empty(m)
    u = np.empty(m)
    _cols_in(X, YFB, YM, U, lo, x, yfb, ym, u)
    for s in range(n_fast):
        # plant index innermost (stride 1): LLVM vectorises across plants
        if delay == 0:
            for b in range(m):
                f = ym[b]
                ua[b] = u[b] - kc * (f * f * f)
        else:
            for b in range(m):
                f = yfb[b]
                ua[b] = u[b] - kc * (f * f * f)
        for i in range(n):
            bi = Bf[i]
            for b in range(m):
                xn[i, b] = bi * ua[b]
            for j in range(n):
                aij = Af[i, j]
                for b in range(m):
                    xn[i, b] += aij * x[j, b]
        for i in range(n):
            for b in range(m):
                x[i, b] = xn[i, b]
        for b in range(m):
            yfb[b] = ym[b]
            ym[b] = sigma * W[s, lo + b]
        for j in range(n):
            cj = C[j]
            for b in range(m):
                ym[b] += cj * x[j, b]
    _cols_out(x, yfb, ym, lo, X, YFB, YM)


@njit(cache=True)
def beam_fast_soa_rows(plant, sigma, X, sensor, U, W):
    """:func:`beam_fast_soa` over all columns with a beam per column (perturbed tasks).

    ``plant`` (:class:`BeamFastPlant`) holds beam ``b``'s sensor-rate matrices, output
    vector and cubic gain at index ``b``.  Per beam the operations are those of
    :func:`beam_fast_soa` in the same order, so the results are bitwise the same as one
    call per column (tested), without the per-call overhead.
    """
    PAf, PBf, PC, PKC, delay = plant.Af, plant.Bf, plant.C, plant.kc, plant.delay
    YFB, YM = sensor
    n = X.shape[0]
    n_fast = W.shape[0]
    m = X.shape[1]
    x = np.empty((n, m))
    xn = np.empty((n, m))
    ua = np.empty(m)
    yfb = np.empty(m)
    ym = np.empty(m)
    u = np.empty(m)
    _cols_in(X, YFB, YM, U, 0, x, yfb, ym, u)
    for s in range(n_fast):
        if delay == 0:
            for b in range(m):
                f = ym[b]
                ua[b] = u[b] - PKC[b] * (f * f * f)
        else:
            for b in range(m):
                f = yfb[b]
                ua[b] = u[b] - PKC[b] * (f * f * f)
        for i in range(n):
            for b in range(m):
                xn[i, b] = PBf[b, i] * ua[b]
            for j in range(n):
                for b in range(m):
                    xn[i, b] += PAf[b, i, j] * x[j, b]
        for i in range(n):
            for b in range(m):
                x[i, b] = xn[i, b]
        for b in range(m):
            yfb[b] = ym[b]
            ym[b] = sigma * W[s, b]
        for j in range(n):
            for b in range(m):
                ym[b] += PC[b, j] * x[j, b]
    _cols_out(x, yfb, ym, 0, X, YFB, YM)


@njit(cache=True)
def _simulate_beam(plant, sigma, X, U, WT, Y, YMEAS, YFB, YM):
    C, n_fast = plant.C, plant.n_fast
    n_pl, N = U.shape
    n = X.shape[0]
    u = np.empty(n_pl)
    for b in range(n_pl):
        y = 0.0
        for a in range(n):
            y += C[a] * X[a, b]
        YM[b] = y + sigma * WT[0, b]
        YFB[b] = YM[b]  # y_meas(-1) := y_meas(0)
    for k in range(N):
        for b in range(n_pl):
            y = 0.0
            for a in range(n):
                y += C[a] * X[a, b]
            Y[b, k] = y
            YMEAS[b, k] = YM[b]
            u[b] = U[b, k]
        beam_fast_soa(plant, sigma, X, (YFB, YM), u, WT[1 + k * n_fast: 1 + (k + 1) * n_fast],
                      0, n_pl)


def _noise_draws(rng, noise, shape, sig) -> np.ndarray:
    """The standard normal sensor noise of :func:`simulate_beam`, shape ``(n_plants, n_w)``."""
    n_pl, n_w = shape
    if rng is not None and noise is not None:
        raise ValueError("pass either rng or noise, not both")
    if noise is not None:
        W = np.asarray(noise, dtype=np.float64)
        if W.shape == (n_w,) and n_pl == 1:
            W = W[None]
        if W.shape != (n_pl, n_w):
            raise ValueError(f"noise must have shape ({n_pl}, {n_w}) (n_plants, n_fast·N + 1), "
                             f"got {np.shape(noise)}")
        if not np.all(np.isfinite(W)):
            raise ValueError("noise must be finite")
        return W
    if rng is not None:
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        return rng.standard_normal((n_pl, n_w))
    if sig > 0:
        raise ValueError(f"sensor noise sigma={sig} > 0 needs rng or noise (or pass sigma=0)")
    return np.zeros((n_pl, n_w))


def _initial_states(x0, n_pl: int, n: int) -> np.ndarray:
    """Initial states of :func:`simulate_beam`, structure-of-arrays ``(n, n_plants)``."""
    if x0 is None:
        return np.zeros((n, n_pl))
    x0 = np.asarray(x0, dtype=np.float64)
    try:
        X0 = np.broadcast_to(x0, (n_pl, n))
    except ValueError:
        raise ValueError(f"x0 must have shape ({n},) or ({n_pl}, {n}), got {x0.shape}") \
            from None
    if not np.all(np.isfinite(X0)):
        raise ValueError("x0 must be finite")
    return np.ascontiguousarray(X0.T)


def simulate_beam(plant: BeamPlant, u, fs_agent: float, rng: np.random.Generator | None = None,
                  noise=None, x0=None, sigma: float | None = None,
                  return_state: bool = False):
    """Simulate a batch of beams under a command held at the agent rate.

    Parameters
    ----------
    plant : BeamPlant
    u : ndarray, shape (n_plants, N) or (N,)
        Commands ``u_cmd`` at the agent rate, each held for ``1/fs_agent``.
    fs_agent : float
        Agent rate [Hz]; ``plant.fs_sensor / fs_agent`` must be an integer ``n_fast``.
    rng : numpy.random.Generator, optional
        Draws the standard normal sensor noise, shape (n_plants, n_fast·N + 1).
    noise : ndarray, shape (n_plants, n_fast·N + 1) or (n_fast·N + 1,), optional
        Pre-drawn standard normal noise instead of ``rng``; column ``j`` is the noise of
        sensor sample ``j`` (column ``n_fast·N`` that of the sample after the last one).
    x0 : ndarray, shape (n_plants, n) or (n,), optional
        Initial states (zeros by default).
    sigma : float, optional
        Sensor noise σ [m]; ``plant.sensor_noise`` by default.  With ``sigma > 0`` one of
        ``rng`` or ``noise`` is required.
    return_state : bool
        Also return the final states and last two sensor samples.

    Returns
    -------
    y : ndarray, same shape as ``u``
        True output ``y[k] = C x(k/fs_agent)`` (sampled before the command update at ``k``).
    y_meas : ndarray, same shape as ``u``
        Sensor reading at the same instants, ``y[k] + σ w(n_fast·k)``.
    state : tuple, only if ``return_state``
        ``(x_end, y_meas_prev, y_meas_end)``: final states (n_plants, n) and the sensor
        samples ``y_meas(n_fast·N − 1)``, ``y_meas(n_fast·N)`` (n_plants,); for a 1-D ``u``
        shapes (n,) and floats.

    Examples
    --------
    >>> import numpy as np
    >>> p = beam(kc=0.0)
    >>> y, _ = simulate_beam(p, np.ones(4096), 512.0, sigma=0.0)
    >>> round(float(y[-1]) / p.dc_gain, 3)
    1.0
    """
    if not isinstance(plant, BeamPlant):
        raise TypeError(f"plant must be a BeamPlant, got {type(plant).__name__}")
    u = np.asarray(u, dtype=np.float64)
    squeeze = u.ndim == 1
    U = np.ascontiguousarray(np.atleast_2d(u))
    if U.ndim != 2 or U.shape[1] < 1:
        raise ValueError(f"u must have shape (n_plants, N) or (N,) with N >= 1, got {u.shape}")
    if not np.all(np.isfinite(U)):
        raise ValueError("u must be finite")
    n_pl, N = U.shape
    n_fast = plant.n_fast(fs_agent)
    sig = plant.sensor_noise if sigma is None else float(sigma)
    if not (math.isfinite(sig) and sig >= 0):
        raise ValueError(f"sigma must be finite and >= 0, got {sigma}")
    W = _noise_draws(rng, noise, (n_pl, n_fast * N + 1), sig)
    X = _initial_states(x0, n_pl, plant.order)
    WT = np.ascontiguousarray(W.T)  # time-major (n_w, n_plants)
    Y = np.empty((n_pl, N))
    YMEAS = np.empty((n_pl, N))
    YFB = np.empty(n_pl)
    YM = np.empty(n_pl)
    _simulate_beam(fast_plant(plant, fs_agent), sig, X, U, WT, Y, YMEAS, YFB, YM)
    if squeeze:
        out = (Y[0], YMEAS[0])
        state = (X[:, 0].copy(), float(YFB[0]), float(YM[0]))
    else:
        out = (Y, YMEAS)
        state = (np.ascontiguousarray(X.T), YFB, YM)
    return (*out, state) if return_state else out
