"""The plant protocol, plant/family consistency of a spec, and overrides applied once.

A third plant type, defined here by its physical parameters rather than by matrices, is
registered as its own class plus one kernel registration and runs as an environment.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest

import fblin_gym
from fblin_gym.benchmark.open_loop import OpenLoopAgent
from fblin_gym.benchmark.protocol import evaluate
from fblin_gym.envs import env_spec, lure_kernel, register_env, register_plant_kernel
from fblin_gym.envs.duffing import DUFFING
from fblin_gym.envs.spec import Protocol, plant_description
from fblin_gym.systems import LureSystem, Plant, beam, check_plant, duffing, simulate
from fblin_gym.systems.family import DUFFING_FAMILY, PlantFamily
from fblin_gym.systems.plant import PLANT_MEMBERS


@dataclass(frozen=True, eq=False)
class MassSpring:
    """``m ÿ + c ẏ + k y + kc y³ = u``, described by its physical parameters."""

    m: float = 1.0
    c: float = 1.0
    k: float = 400.0
    kc: float = 5e7
    name: str = "mass-spring"
    input_unit: str = "N"
    output_unit: str = "m"

    integrated: ClassVar[bool] = True
    exact_lure: ClassVar[bool] = True

    def __post_init__(self):
        if not self.m > 0:
            raise ValueError(f"m must be > 0, got {self.m}")

    def continuous_lure(self) -> LureSystem:
        return LureSystem([[0.0, 1.0], [-self.k / self.m, -self.c / self.m]],
                          [0.0, 1.0 / self.m], [1.0, 0.0], 0.0,
                          [[0.0], [-self.kc / self.m]], (3,), name=self.name)

    A = property(lambda self: self.continuous_lure().A)
    B = property(lambda self: self.continuous_lure().B)
    C = property(lambda self: self.continuous_lure().C)
    D = property(lambda self: 0.0)
    order = property(lambda self: 2)

    def substeps(self, dt, max_substeps=None):
        return self.continuous_lure().substeps(dt, max_substeps)

    def linear_part(self) -> LureSystem:
        return self.continuous_lure().linear_part()

    def describe(self) -> dict:
        return {"type": "MassSpring", "name": self.name, "order": 2, "m": self.m,
                "c": self.c, "k": self.k, "kc": self.kc}

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)


def mass_spring(m: float = 1.0, c: float = 1.0, k: float = 400.0,
                kc: float = 5e7) -> MassSpring:
    """The family's constructor."""
    return MassSpring(float(m), float(c), float(k), float(kc))


# the one registration: the environments step it as its continuous Lur'e form
register_plant_kernel(MassSpring, lambda spec: lure_kernel(
    spec.replace(plant=spec.plant.continuous_lure(), family=None, plant_params={})))

MS_FAMILY = PlantFamily("mass-spring", mass_spring, {"m": 1.0, "c": 1.0, "k": 400.0,
                                                     "kc": 5e7})


class NoDescribe:
    """Everything of :class:`MassSpring` but ``describe``."""

    def __init__(self):
        p = MassSpring()
        for name in PLANT_MEMBERS:
            if name != "describe":
                setattr(self, name, getattr(p, name))


def test_protocol_accepts_both_builtin_plants_and_a_user_type():
    for p in (duffing(), beam(), MassSpring()):
        assert check_plant(p) is p
        assert isinstance(p, Plant)
    assert (duffing().integrated, beam().integrated) == (True, False)
    assert (duffing().exact_lure, beam().exact_lure) == (True, False)
    assert beam().substeps(1 / 512) == 0
    assert duffing().substeps(1e-3) == 4  # the rule of systems/simulate.py at 1 kHz


def test_protocol_rejects_a_missing_member_by_name():
    with pytest.raises(TypeError, match=r"plant must be .*without \['describe'\]"):
        check_plant(NoDescribe())
    with pytest.raises(TypeError, match=r"without \['describe'\]"):
        DUFFING.replace(plant=NoDescribe(), family=None, plant_params={})
    with pytest.raises(TypeError, match=r"without \['describe'\]"):
        DUFFING.with_overrides(plant=NoDescribe())
    with pytest.raises(TypeError, match=r"PlantFamily .*without \['describe'\]"):
        register_env("test/NoDescribe-v0", NoDescribe(), overwrite=True)


def test_describe_is_the_record_description():
    d = plant_description(duffing(kc=2e8))
    assert list(d) == ["type", "name", "order", "A", "B", "C", "D", "E", "basis"]
    assert d["E"][1] == [-5e4, -2e8] and d["basis"] == ["y^2", "y^3"]
    assert plant_description(beam()) == {
        "type": "BeamPlant", "name": "beam", "order": 4,
        "modes": [[3.565, 0.1606, 10.32], [38.68, 0.01554, 8.455]], "kc": 2e9, "delay": 1,
        "fs_sensor": 4096.0}


def test_third_plant_type_runs_as_an_environment():
    spec = register_env("test/MassSpring-v0", MassSpring(), overwrite=True)
    assert spec.family is None and spec.substeps() == MassSpring().substeps(1e-3)
    assert spec.model_basis().labels == ("y^3",)
    assert spec.ident_protocol().order == 2
    env = gym.make("test/MassSpring-v0", n_points=100).unwrapped
    env.reset(seed=3)
    u = np.repeat(env.task_signal, spec.np_max) * 2.0
    ys = [env.step(np.array([x]))[4]["y_true"] for x in u]
    # the same floating-point operations as simulating its continuous Lur'e form
    y_sim = simulate(MassSpring().continuous_lure(), u, spec.dt, n_sub=spec.substeps())
    assert np.array_equal(ys[:-1], y_sim[1:])
    assert np.max(np.abs(ys)) > 1e-4  # the cubic term matters at this amplitude


def test_third_plant_type_family_keywords_and_consistency():
    spec = register_env("test/MassSpringFamily-v0", MS_FAMILY, overwrite=True)
    assert spec.plant.describe() == MassSpring().describe()
    env = gym.make("test/MassSpringFamily-v0", kc=1e8)
    assert env.unwrapped.task_spec.plant.kc == 1e8
    assert env.unwrapped.task_spec.overrides == {"kc": 1e8}
    with pytest.raises(ValueError, match="plant and family/plant_params disagree"):
        spec.replace(plant_params={"kc": 2e8})
    assert spec.replace(plant=None, plant_params={"kc": 2e8}).plant.kc == 2e8


def test_spec_derives_the_plant_from_the_family_or_checks_both():
    s = DUFFING.replace(plant=None, plant_params={"kc": 2e8})
    assert s.plant.E[1, 1] == -2e8
    assert dict(s.plant_params) == {**DUFFING_FAMILY.params, "kc": 2e8}  # completed
    # both given and agreeing: accepted
    assert DUFFING.replace(plant=duffing(kc=2e8), plant_params={"kc": 2e8}).plant.E[1, 1] \
        == -2e8
    # both given and disagreeing: the error names both fields
    with pytest.raises(ValueError, match=r"plant and family/plant_params disagree.*kc"):
        DUFFING.replace(plant=duffing(kc=3e8))
    with pytest.raises(ValueError, match="plant or a family"):
        DUFFING.replace(plant=None, family=None, plant_params={})
    with pytest.raises(ValueError, match=r"plant_params .* need a family"):
        DUFFING.replace(family=None)
    with pytest.raises(TypeError, match="unknown duffing plant parameter"):
        DUFFING.replace(plant=None, plant_params={"bogus": 1.0})


def test_mpc_tuning_and_beam_noise_are_written_once():
    from fblin_gym import _thesis
    from fblin_gym.control import BEAM_TUNING, DUFFING_TUNING
    from fblin_gym.systems.beam import BEAM_SENSOR_NOISE

    for task, mpc, table in (("Duffing-v0", DUFFING_TUNING, _thesis.DUFFING_TUNING),
                             ("Beam-v0", BEAM_TUNING, _thesis.BEAM_TUNING)):
        t = env_spec(f"fblin_gym/{task}").tuning
        assert (t.Q, t.R_delta) == (mpc.Q, mpc.R_delta) == (table["Q"], table["R_delta"])
        assert t.q_ratio == table["q_ratio"]
    assert (DUFFING_TUNING.Q, BEAM_TUNING.Q) == (1e12, 3e8)  # thesis Tables 3.2, 4.1
    assert env_spec("fblin_gym/Beam-v0").noise_std == BEAM_SENSOR_NOISE == beam().sensor_noise
    assert BEAM_SENSOR_NOISE == 1e-6


TINY = Protocol("tiny", n_realisations=2, n_periods=3, band=(0.0, 14.0), n_points=100)


def _results(rec):
    return {k: rec[k] for k in ("env_id", "env_overrides", "summary", "spectra", "protocol")}


def test_overridden_spec_and_deprecated_env_kwargs_give_the_same_record():
    spec = fblin_gym.env_spec("fblin_gym/Duffing-v0").with_overrides(kc=1.5e8)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the new form warns about nothing
        new = evaluate(lambda s, n: OpenLoopAgent(s.observation_layout), spec, TINY,
                       open_loop=False, sine=False).record
    with pytest.warns(DeprecationWarning, match=r"evaluate\(env_kwargs=\.\.\.\)"):
        old = evaluate(lambda s, n: OpenLoopAgent(s.observation_layout),
                       "fblin_gym/Duffing-v0", TINY, open_loop=False, sine=False,
                       env_kwargs={"kc": 1.5e8}).record
    assert new["env_overrides"] == {"kc": 1.5e8}
    assert _results(new) == _results(old)
    base = evaluate(lambda s, n: OpenLoopAgent(s.observation_layout), "fblin_gym/Duffing-v0",
                    TINY, open_loop=False, sine=False).record
    assert base["summary"] != new["summary"]  # the override reached the plant
