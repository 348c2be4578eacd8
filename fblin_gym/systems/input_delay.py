"""A flexible beam whose commands reach the actuator a few agent samples late.

The agent's command ``u(t)`` is applied over ``[t + d, t + d + 1)`` instead of
``[t, t + 1)``: an input delay of ``d`` agent samples, the latency of the outer controller's
command path.  Its computation takes one sample (the command computed from ``y(t)`` is sent
at ``t + 1``, :func:`beam_delay`'s default); a transfer to the processor of the
sensor–actuator loop, or an amplifier's buffering, adds more.  The digital spring of the
beam runs in that local loop and keeps its own one-sensor-sample delay; only the commands
are late::

    u_del(t) = u(t − d)            (0 before the first command)
    beam(u_del)                    (systems/beam.py: exact sensor-rate stepping)

The state is ``[x (n); u(t−1), …, u(t−d)]``: the beam's modal state and the ``d`` commands
in flight (a FIFO, newest first), so a plant of order ``n + d``.  The linear part is the
beam's linear part followed by the delay; its exact discretisation at the agent rate is
:meth:`InputDelayPlant.discrete_target` (the ZOH of ``G(s) e^{−s d dt}`` is
``z^{−d} G_zoh(z)`` because the delay is a whole number of samples).

:func:`beam_delay` builds the beam of :func:`~fblin_gym.systems.beam` with a third mode, a
flexible mode that the two-mode (4-state) model class lacks.
"""

from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import numpy as np

from .._validate import as_float, as_int
from .beam import (
    BEAM_MODES,
    BEAM_SENSOR_NOISE,
    BeamFastPlant,
    BeamPlant,
    fast_plant,
    modal_state_space,
    simulate_beam,
)
from .discretise import zoh
from .lure import LureSystem

__all__ = ["BEAM_THIRD_MODE", "MAX_INPUT_DELAY", "DelayedBeamFast", "InputDelayPlant",
           "beam_delay", "delayed_beam_fast", "simulate_beam_delay"]

MAX_INPUT_DELAY = 64
"""Largest input delay [agent samples] a plant accepts."""

BEAM_THIRD_MODE = (46.4, 0.01554, 0.3)
"""``(f [Hz], ζ, r [m/(V s²)])`` of the third mode of :func:`beam_delay`: the first flexible
mode in the beam's lateral plane (1.2 × the in-plane 38.68 Hz, a cross-section 1.2 times
wider than thick), with the in-plane flexible mode's structural damping, seen by the pair
through an 11° misalignment of the actuator and sensor axes (residue sin²11° ≈ 0.036 of the
in-plane mode's 8.455, positive: collocated).  Measured at 25° (r = 1.5) with a two-sample
delay: no stable 4-state linear model could be fitted to the task's data."""


def _pad(inner, d: int):
    n = inner.order
    A = np.zeros((n + d, n + d))
    A[:n, :n] = inner.A
    B = np.zeros(n + d)
    B[:n] = inner.B
    C = np.zeros(n + d)
    C[:n] = inner.C
    for a in (A, B, C):
        a.setflags(write=False)
    return A, B, C


@dataclass(frozen=True, eq=False)
class InputDelayPlant:
    """A :class:`~fblin_gym.systems.BeamPlant` whose commands arrive late.

    The commands reach the beam ``input_delay`` agent samples after they are given.
    Implements :class:`~fblin_gym.systems.plant.Plant`.  ``A``, ``B``, ``C`` are the beam's
    linear part padded with the ``input_delay`` states of the command FIFO (zero rows and
    columns: they have no continuous dynamics), so that ``order`` is the environment's
    state size; the target (the linear part with its delay) is :meth:`discrete_target`.
    :meth:`continuous_lure` is the beam's (no delay, no sampling: ``exact_lure`` is False).

    Attributes
    ----------
    beam : BeamPlant
        The undelayed plant.
    input_delay : int
        Delay of the commands [agent samples], 0 … :data:`MAX_INPUT_DELAY`.
    """

    beam: BeamPlant
    input_delay: int

    integrated: ClassVar[bool] = False
    exact_lure: ClassVar[bool] = False

    def __post_init__(self):
        if not isinstance(self.beam, BeamPlant):
            raise TypeError(f"beam must be a BeamPlant, got {type(self.beam).__name__}")
        d = as_int("input_delay", self.input_delay, ge=0, le=MAX_INPUT_DELAY)
        object.__setattr__(self, "input_delay", d)
        A, B, C = _pad(self.beam, d)
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "C", C)

    D = 0.0
    name = property(lambda self: self.beam.name + "-delay")
    input_unit = property(lambda self: self.beam.input_unit)
    output_unit = property(lambda self: self.beam.output_unit)

    @property
    def order(self) -> int:
        """State size: the beam's modal states and the commands in flight."""
        return self.beam.order + self.input_delay

    def substeps(self, dt: float, max_substeps: int | None = None) -> int:
        """0: stepped exactly (a ``ValueError`` if ``1/dt`` does not divide the sensor rate)."""
        return self.beam.substeps(dt, max_substeps)

    def linear_part(self) -> LureSystem:
        """``(A, B, C, 0)`` (the padded beam, without the delay) as a Lur'e system."""
        return LureSystem(self.A, self.B, self.C, 0.0, np.zeros((self.order, 0)), (),
                          self.name + "-linear", self.input_unit, self.output_unit)

    def continuous_lure(self) -> LureSystem:
        """The beam's continuous Lur'e approximation (order ``beam.order``: no delay)."""
        return self.beam.continuous_lure()

    def discrete_target(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The linear part with its delay, exactly discretised at ``dt``: ``(Ad, Bd, C)``.

        State ``[x; v(t−1), …, v(t−d)]``: ``x⁺ = Ad_b x + Bd_b v(t−d)`` with ``(Ad_b, Bd_b)``
        the beam's ZOH at ``dt``, the FIFO shifted by one, ``v(t)`` entering it; ``y = C x``.
        """
        n, d = self.beam.order, self.input_delay
        Ab, Bb = zoh(self.beam.A, self.beam.B, dt)
        A = np.zeros((n + d, n + d))
        A[:n, :n] = Ab
        B = np.zeros(n + d)
        if d == 0:
            B[:] = Bb
        else:
            A[:n, n + d - 1] = Bb
            for j in range(1, d):
                A[n + j, n + j - 1] = 1.0
            B[n] = 1.0
        return A, B, np.array(self.C)

    def describe(self) -> dict:
        """JSON-ready description: the input delay and the beam's description."""
        return {"type": "InputDelayPlant", "name": self.name, "order": self.order,
                "input_delay": self.input_delay, "plant": self.beam.describe()}

    def replace(self, **changes) -> InputDelayPlant:
        """A copy with ``beam`` or ``input_delay`` replaced (validated)."""
        return dataclasses.replace(self, **changes)


def beam_delay(f1: float = BEAM_MODES[0][0], zeta1: float = BEAM_MODES[0][1],
               r1: float = BEAM_MODES[0][2], f2: float = BEAM_MODES[1][0],
               zeta2: float = BEAM_MODES[1][1], r2: float = BEAM_MODES[1][2],
               f3: float = BEAM_THIRD_MODE[0], zeta3: float = BEAM_THIRD_MODE[1],
               r3: float = BEAM_THIRD_MODE[2], kc: float = 2e9, delay: int = 1,
               fs_sensor: float = 4096.0, input_delay: int = 1,
               sensor_noise: float = BEAM_SENSOR_NOISE) -> InputDelayPlant:
    """The beam of :func:`~fblin_gym.systems.beam` with a third mode and an input delay.

    Parameters
    ----------
    f1, zeta1, r1, f2, zeta2, r2 : float
        The two modes of the thesis beam (frequency [Hz], damping ratio, residue
        [m/(V s²)]).
    f3, zeta3, r3 : float
        The third mode (:data:`BEAM_THIRD_MODE`).
    kc : float
        Cubic feedback gain [V/m³].
    delay : int
        Feedback delay of the digital spring [sensor samples] (0 or 1).
    fs_sensor : float
        Sensor–actuator loop rate [Hz].
    input_delay : int
        Delay of the commands [agent samples].
    sensor_noise : float
        Sensor noise σ [m] (the environments use their spec's ``noise_std``).

    Returns
    -------
    InputDelayPlant

    Examples
    --------
    >>> p = beam_delay()
    >>> p.order, p.input_delay, round(p.beam.dc_gain, 4)
    (7, 1, 0.0207)
    """
    f1, zeta1, r1, f2, zeta2, r2, f3, zeta3, r3, kc, fs_sensor, sensor_noise = (
        as_float(k, v) for k, v in (("f1", f1), ("zeta1", zeta1), ("r1", r1), ("f2", f2),
                                    ("zeta2", zeta2), ("r2", r2), ("f3", f3),
                                    ("zeta3", zeta3), ("r3", r3), ("kc", kc),
                                    ("fs_sensor", fs_sensor), ("sensor_noise", sensor_noise)))
    if isinstance(delay, bool | np.bool_) or not isinstance(delay, numbers.Real):
        raise TypeError(f"delay must be an integer number of sensor samples (0 or 1), got "
                        f"{delay!r} ({type(delay).__name__})")
    modes = ((f1, zeta1, r1), (f2, zeta2, r2), (f3, zeta3, r3))
    A, B, C = modal_state_space(modes)
    inner = BeamPlant(A, B, C, kc=kc, delay=delay, fs_sensor=fs_sensor,
                      sensor_noise=sensor_noise, modes=modes, name="beam3")
    return InputDelayPlant(inner, input_delay)


class DelayedBeamFast(NamedTuple):
    """An :class:`InputDelayPlant` for the compiled kernels."""

    beam: BeamFastPlant
    """The beam's sensor-rate bundle (:func:`~fblin_gym.systems.beam.fast_plant`)."""
    n_beam: int
    """The beam's state size: rows ``n_beam … n_beam + delay − 1`` of a state hold the FIFO."""
    delay: int
    """Input delay [agent samples]."""


def delayed_beam_fast(plant: InputDelayPlant, fs_agent: float) -> DelayedBeamFast:
    """:class:`DelayedBeamFast` of ``plant`` driven at the agent rate ``fs_agent`` [Hz]."""
    return DelayedBeamFast(fast_plant(plant.beam, fs_agent), int(plant.beam.order),
                           int(plant.input_delay))


def simulate_beam_delay(plant: InputDelayPlant, u, fs_agent: float, **kw):
    """:func:`~fblin_gym.systems.simulate_beam` of the beam on the delayed commands.

    ``u`` (n_plants, N) or (N,): the commands; the beam receives ``u(t − d)`` (0 for
    ``t < d``).  Keywords as :func:`~fblin_gym.systems.simulate_beam` (``x0`` is the beam's
    modal state; the FIFO starts empty).
    """
    if not isinstance(plant, InputDelayPlant):
        raise TypeError(f"plant must be an InputDelayPlant, got {type(plant).__name__}")
    u = np.asarray(u, dtype=np.float64)
    d = plant.input_delay
    ud = np.zeros_like(u)
    if u.shape[-1] > d:
        ud[..., d:] = u[..., : u.shape[-1] - d]
    return simulate_beam(plant.beam, ud, fs_agent, **kw)

