"""Hostile-input corpus: bad input never runs code, corrupts output or leaves an env broken.

The corpus is data: one list of cases per category, each case ``(id, call, expected,
fragment)`` — ``call`` a callable (or a CLI argv), ``expected`` the exact exception class
(or CLI exit status), ``fragment`` a piece of the message that must appear.  Every list is
parametrised with the case ids; ``docs/developer_notes.md`` ("Hostile-input corpus") gives
the count per category and explains how to add a case.

Categories
----------
``make``       gym.make / gym.make_vec keywords, plant constructors, task specs, protocols
``reset``      reset options and seeds; the env must continue exactly as a twin that
               never saw the rejected call
``step``       actions (single, vector, autoreset step, beam); twin check as for ``reset``
``model``      PNLSS model files (every field's type/shape/value, huge numbers, unstable A,
               special files, size cap)
``data``       identification data files (.npz without pickles, .mat, .csv, special files)
``policy``     trained-policy zips and the JSON beside them (never unpickled)
``records``    result records and the leaderboard pages rendered from them (escaping,
               page names, validation, corrupt files)
``output``     output destinations (devices, /proc, existing folders, unwritable parents)
``files``      the shared readers/writers (size caps, special files, atomic writes)
``cli``        the command line: exit status 2, exactly one line on stderr, no traceback,
               and no work started
"""

from __future__ import annotations

import base64
import contextlib
import copy
import hashlib
import io
import json
import math
import os
import pickle
import re
import shutil
import stat
import time
import zipfile
from importlib.util import find_spec
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from _pytest.mark.structures import ParameterSet

import fblin_gym
from fblin_gym import _atomic
from fblin_gym._atomic import atomic_output, file_mode
from fblin_gym._files import check_regular_file, parse_json, read_limited
from fblin_gym._validate import as_bool, as_float, as_int
from fblin_gym.benchmark.leaderboard import (
    load_records,
    page_name,
    render,
    validate_record,
    write_pages,
)
from fblin_gym.benchmark.outputs import RunOutput, file_sha256, prepare_output
from fblin_gym.benchmark.results import read_json, write_json_atomic
from fblin_gym.cli import main
from fblin_gym.envs import env_spec
from fblin_gym.ident import PeriodicData, load_data, save_npz
from fblin_gym.ident.io import load_model, model_to_dict, save_model
from fblin_gym.ident.model import PNLSSModel
from fblin_gym.systems import LureSystem, beam, duffing

ENV = "fblin_gym/Duffing-v0"
IDEAL = "fblin_gym/DuffingIdeal-v0"
BEAM = "fblin_gym/Beam-v0"
PERT = "fblin_gym/DuffingPerturbed-v0"
TINY = {"n_points": 8}  # 8 outer samples × np_max 10 = 80 agent samples per episode
HAS_SB3 = find_spec("stable_baselines3") is not None and find_spec("torch") is not None
IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0
_NEEDS_PROC = pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs /proc")


# -- corpus plumbing ---------------------------------------------------------------------


def _params(cases):
    """Cases ``(id, ...)`` as pytest params with their ids (marked params pass through)."""
    return [c if isinstance(c, ParameterSet) else pytest.param(*c, id=c[0]) for c in cases]


def _expect(call, exc, fragment, *args):
    """``call(*args)`` raises exactly ``exc`` with ``fragment`` in its message."""
    with pytest.raises(Exception) as info:  # (the class is checked exactly below)
        call(*args)
    msg = str(info.value)
    assert type(info.value) is exc, f"{type(info.value).__name__}: {msg[:300]}"
    assert fragment in msg, f"{fragment!r} not in {msg[:300]!r}"
    return info.value


def _same(a, b) -> bool:
    """Bitwise equality of nested step/reset results (arrays, scalars, dicts, tuples)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k])
                                                                    for k in a)
    if isinstance(a, tuple | list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and a.dtype == b.dtype and bool(np.array_equal(a, b,
                                                                                 equal_nan=True))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


_ACTIONS = np.linspace(-0.3, 0.3, 7)


def _drive(env, n, t0=0):
    """``n`` steps of a fixed action sequence; a single env is reset when an episode ends."""
    vector = hasattr(env, "num_envs")
    out = []
    for t in range(t0, t0 + n):
        a = _ACTIONS[t % len(_ACTIONS)]
        r = env.step(np.full((env.num_envs, 1), a) if vector else np.array([a]))
        out.append(r)
        if not vector and (r[2] or r[3]):
            out.append(env.reset())
    return out


def _twin_check(make, bad_call, exc, fragment, before=30, after=130):
    """Env ``a`` gets the rejected call after ``before`` steps; its twin ``b`` never does.

    Afterwards both run the same actions (across an episode end and its reset) and must
    agree bitwise: the rejected call changed nothing, not even a random stream.
    """
    a, b = make(), make()
    assert _same(a.reset(seed=3), b.reset(seed=3))
    assert _same(_drive(a, before), _drive(b, before))
    _expect(bad_call, exc, fragment, a)
    assert _same(_drive(a, after, before), _drive(b, after, before))
    a.close()
    b.close()


def _single(env_id=ENV, **kw):
    return lambda: gym.make(env_id, **{**TINY, **kw})


def _vector(env_id=ENV, n=3, **kw):
    return lambda: gym.make_vec(env_id, n, **{**TINY, **kw})


# ========================================================================================
# make: gym.make / make_vec keywords, plant constructors, specs and protocols
# ========================================================================================


def _mk(env_id=ENV, **kw):
    return lambda: gym.make(env_id, **kw)


MAKE_CASES = [
    # noise, rates, bounds
    ("noise_std-str", _mk(noise_std="abc"), TypeError, "noise_std must be a real number"),
    ("noise_std-bool", _mk(noise_std=True), TypeError, "noise_std must be a real number"),
    ("noise_std-array", _mk(noise_std=np.array([1e-6, 2e-6])), TypeError,
     "noise_std must be a number"),
    ("noise_std-negative", _mk(noise_std=-1e-6), ValueError, "noise_std must be >= 0"),
    ("noise_std-nan", _mk(noise_std=float("nan")), ValueError, "noise_std must be finite"),
    ("noise_std-above-safe-range", _mk(noise_std=1.0), ValueError,
     "noise_std must be <= y_max"),
    ("np_max-fraction", _mk(np_max=2.5), TypeError, "np_max must be an integer"),
    ("np_max-str", _mk(np_max="10"), TypeError, "np_max must be an integer"),
    ("np_max-zero", _mk(np_max=0), ValueError, "np_max must be an integer in [1, 10000]"),
    ("np_max-huge", _mk(np_max=10**6), ValueError, "np_max must be an integer in [1, 10000]"),
    ("dt-zero", _mk(dt=0.0), ValueError, "dt must be > 0"),
    ("dt-nan", _mk(dt=float("nan")), ValueError, "dt must be finite"),
    ("dt-str", _mk(dt="1e-3"), TypeError, "dt must be a real number"),
    ("dt-too-long-for-the-plant", _mk(dt=10.0), ValueError, "too stiff for the sample time"),
    ("u_max-zero", _mk(u_max=0.0), ValueError, "u_max must be in [1e-12, 1e+12]"),
    ("u_max-huge", _mk(u_max=1e300), ValueError, "u_max must be in [1e-12, 1e+12]"),
    ("u_max-complex", _mk(u_max=1 + 0j), TypeError, "u_max must be a number, got (1+0j)"),
    ("y_max-huge", _mk(y_max=1e308), ValueError, "y_max must be in [1e-12, 1e+12]"),
    ("y_max-negative", _mk(y_max=-0.02), ValueError, "y_max must be in [1e-12, 1e+12]"),
    ("y_scale-tiny", _mk(y_scale=1e-300), ValueError, "y_scale must be in [1e-12, 1e+12]"),
    ("y_scale-inf", _mk(y_scale=float("inf")), ValueError, "y_scale must be finite"),
    ("n_sub-negative", _mk(n_sub=-1), ValueError, "n_sub must be an integer in [0, 10000]"),
    ("n_sub-fraction", _mk(n_sub=1.5), TypeError, "n_sub must be an integer"),
    ("n_sub-huge", _mk(n_sub=10**5), ValueError, "n_sub must be an integer in [0, 10000]"),
    # the default task
    ("n_periods-fraction", _mk(n_periods=2.7), TypeError, "n_periods must be an integer"),
    ("n_periods-zero", _mk(n_periods=0), ValueError, "n_periods must be an integer >= 1"),
    ("n_points-small", _mk(n_points=3), ValueError, "n_points must be an integer in [4, 1e+08]"),
    ("n_points-huge", _mk(n_points=10**12), ValueError, "n_points must be an integer in"),
    ("n_points-list", _mk(n_points=[8]), TypeError, "n_points must be an integer"),
    ("task-too-long", _mk(n_points=10**7, n_periods=100), ValueError,
     "n_points × n_periods must be <="),
    ("rms-zero", _mk(rms=0.0), ValueError, "rms must be > 0"),
    ("rms-inf", _mk(rms=float("inf")), ValueError, "rms must be finite"),
    ("rms-huge", _mk(rms=1e300), ValueError, "rms must be <= 20000"),
    ("sine_amplitude-huge", _mk(sine_amplitude=1e300), ValueError,
     "sine_amplitude must be <= 20000"),
    ("sine_frequency-above-nyquist", _mk(sine_frequency=60.0), ValueError,
     "sine_frequency must be in (0, 50)"),
    ("f_max-negative", _mk(f_max=-1.0), ValueError, "f_max must be > 0"),
    ("f_max-below-first-line", _mk(f_max=1e-9), ValueError, "holds no odd line"),
    ("fs_outer-zero", _mk(fs_outer=0.0), ValueError, "fs_outer must be > 0"),
    ("n_f-one", _mk(n_f=1), ValueError, "n_f must be an integer >= 2"),
    ("lines_seed-negative", _mk(lines_seed=-1), ValueError, "lines_seed must be an integer >= 0"),
    # plant parameters (Duffing family)
    ("m-zero", _mk(m=0.0), ValueError, "m must be > 0"),
    ("m-str", _mk(m="1"), TypeError, "m must be a real number"),
    ("m-tiny-stiff", _mk(m=1e-300), ValueError, "too stiff for the sample time"),
    ("kc-nan", _mk(kc=float("nan")), ValueError, "kc must be finite"),
    ("kc-str", _mk(kc="abc"), TypeError, "kc must be a real number"),
    ("kc-bool", _mk(kc=True), TypeError, "kc must be a real number"),
    ("kq-list", _mk(kq=[1.0]), TypeError, "kq must be a real number"),
    ("D-complex", _mk(D=1j), TypeError, "D must be a real number"),
    ("unknown-keyword", _mk(bogus=1), TypeError, "unknown environment argument(s) ['bogus']"),
    ("spec-field-not-overridable", _mk(ideal=True), TypeError,
     "unknown environment argument(s) ['ideal']"),
    ("plant-not-a-plant", _mk(plant="x"), TypeError, "plant must be a LureSystem or a BeamPlant"),
    ("plant-and-parameters", _mk(plant=duffing(), kc=1.0), TypeError,
     "pass either plant=... or plant parameters"),
    pytest.param("render_mode", _mk(render_mode="ansi"), ValueError,
                 "render_mode must be None or one of ['rgb_array', 'human']",
                 id="render_mode", marks=pytest.mark.filterwarnings("ignore:.*render_mode")),
    # beam family (beam() parameters through fblin_gym._validate)
    ("beam-f1-str", _mk(BEAM, f1="abc"), TypeError, "f1 must be a real number"),
    ("beam-f1-numeric-str", _mk(BEAM, f1="1.0"), TypeError, "f1 must be a real number"),
    ("beam-kc-bool", _mk(BEAM, kc=True), TypeError, "kc must be a real number"),
    ("beam-f2-huge", _mk(BEAM, f2=1e300), ValueError, "mode 1: frequency must be in (0, 1e+09]"),
    ("beam-zeta1-zero", _mk(BEAM, zeta1=0.0), ValueError,
     "mode 0: damping ratio must be in (0, 1000]"),
    ("beam-r1-zero", _mk(BEAM, r1=0.0), ValueError, "mode 0: residue must be finite and nonzero"),
    ("beam-delay-two", _mk(BEAM, delay=2), ValueError, "delay must be 0 or 1 sensor samples"),
    ("beam-delay-fraction", _mk(BEAM, delay=0.5), ValueError,
     "delay must be 0 or 1 sensor samples"),
    ("beam-delay-str", _mk(BEAM, delay="1"), TypeError, "delay must be an integer number"),
    ("beam-fs_sensor-not-a-multiple", _mk(BEAM, fs_sensor=4097.0), ValueError,
     "the agent rate must divide the sensor rate"),
    ("beam-fs_sensor-str", _mk(BEAM, fs_sensor="4096"), TypeError,
     "fs_sensor must be a real number"),
    # vector environments
    ("vec-num_envs-zero", lambda: gym.make_vec(ENV, 0), ValueError,
     "num_envs must be an integer in [1, 1e+07]"),
    ("vec-num_envs-fraction", lambda: gym.make_vec(ENV, 2.5), TypeError,
     "num_envs must be an integer"),
    ("vec-noise_std-str", lambda: gym.make_vec(ENV, 2, noise_std="x"), TypeError,
     "noise_std must be a real number"),
    # plant constructors and user plants
    ("duffing-m-none", lambda: duffing(m=None), TypeError, "m must be a real number"),
    ("duffing-kc-complex", lambda: duffing(kc=1 + 0j), TypeError, "kc must be a real number"),
    ("beam-f1-none", lambda: beam(f1=None), TypeError, "f1 must be a real number"),
    ("beam-sensor_noise-negative", lambda: beam(sensor_noise=-1.0), ValueError,
     "sensor_noise must be finite and >= 0"),
    ("beam-kc-inf", lambda: beam(kc=float("inf")), ValueError, "kc must be finite"),
    ("lure-A-str", lambda: LureSystem("x", [0, 1], [1, 0], 0.0, [[0], [1]], (3,)), TypeError,
     "A must be a real numeric array"),
    ("lure-A-complex", lambda: LureSystem(np.eye(2) * (1 + 1j), [0, 1], [1, 0], 0.0,
                                          [[0], [1]], (3,)), TypeError,
     "complex values are not cast to real"),
    ("lure-A-nan", lambda: LureSystem([[np.nan, 0], [0, 0]], [0, 1], [1, 0], 0.0, [[0], [1]],
                                      (3,)), ValueError, "A must be finite"),
    ("lure-B-shape", lambda: LureSystem(-np.eye(2), [0, 1, 2], [1, 0], 0.0, [[0], [1]], (3,)),
     ValueError, "B must have shape (2,)"),
    ("lure-E-not-reshuffled", lambda: LureSystem(-np.eye(2), [0, 1], [1, 0], 0.0,
                                                 np.zeros((3, 2)), (3, 5, 7)), ValueError,
     "E must have shape (2, 3)"),
    ("lure-D-str", lambda: LureSystem(-np.eye(2), [0, 1], [1, 0], "0", [[0], [1]], (3,)),
     TypeError, "D must be a real number"),
    ("lure-duplicate-terms", lambda: LureSystem(-np.eye(2), [0, 1], [1, 0], 0.0,
                                                np.zeros((2, 2)), (3, 3)), ValueError,
     "duplicate basis term(s) ['y^3']"),
    ("lure-exponent-zero", lambda: LureSystem(-np.eye(2), [0, 1], [1, 0], 0.0, [[0], [1]],
                                              (0,)), ValueError,
     "exponent of a 'pow' term must be an integer in [1, 15]"),
    ("pnlss-A-complex", lambda: PNLSSModel(np.eye(2) * 0.5j, [0, 1], [1, 0], 0.0,
                                           np.zeros((2, 1)), (3,), dt=1e-3), TypeError,
     "A must be a real numeric array"),
    ("pnlss-E-not-reshuffled", lambda: PNLSSModel(np.eye(2) * 0.5, [0, 1], [1, 0], 0.0,
                                                  np.zeros((3, 2)), (2, 3, 5), dt=1e-3),
     ValueError, "E must have shape (2, 3)"),
    ("pnlss-D-str", lambda: PNLSSModel(np.eye(2) * 0.5, [0, 1], [1, 0], "0",
                                       np.zeros((2, 1)), (3,), dt=1e-3), TypeError,
     "D must be a real number"),
    ("pnlss-no-dt", lambda: PNLSSModel(np.eye(2) * 0.5, [0, 1], [1, 0], 0.0,
                                       np.zeros((2, 1)), (3,)), TypeError, "dt (the sample time)"),
    # ids and registration
    ("env_spec-int", lambda: env_spec(5), TypeError, "env_id must be a non-empty string"),
    ("env_spec-unknown", lambda: env_spec("nobody/Nothing-v0"), ValueError,
     "unknown environment id 'nobody/Nothing-v0'"),
    ("env_spec-two-colons", lambda: env_spec("a:b:c"), ValueError,
     "env_id must be 'ns/Name-vN' or 'module:ns/Name-vN'"),
    ("env_spec-missing-module", lambda: env_spec("no_such_module_xyz:a/B-v0"),
     ModuleNotFoundError, "cannot import 'no_such_module_xyz'"),
    ("register_env-colon", lambda: fblin_gym.register_env("bad:id", overwrite=True), ValueError,
     "register_env takes a plain id"),
    ("register_env-taken", lambda: fblin_gym.register_env(ENV), ValueError,
     "is already registered"),
    ("register_env-plant-str", lambda: fblin_gym.register_env("hostile/P-v0", plant="x",
                                                              overwrite=True), TypeError,
     "plant must be a LureSystem, a BeamPlant or a PlantFamily"),
    # protocols
    ("protocol-unknown", lambda: env_spec(ENV).protocol("nope"), ValueError,
     "protocol must be one of ['quick', 'thesis']"),
    ("protocol-R-zero", lambda: env_spec(ENV).protocol("quick", n_realisations=0), ValueError,
     "n_realisations must be an integer >= 1"),
    ("protocol-R-fraction", lambda: env_spec(ENV).protocol("quick", n_realisations=2.5),
     TypeError, "n_realisations must be an integer"),
    ("protocol-P-too-few", lambda: env_spec(ENV).protocol("quick", n_periods=2), ValueError,
     "need n_periods - n_transient >= 2"),
    ("protocol-band-reversed", lambda: env_spec(ENV).protocol("quick", band=(5, 1)), ValueError,
     "band must satisfy 0 <= f_lo < f_hi"),
    ("protocol-band-str", lambda: env_spec(ENV).protocol("quick", band="ab"), TypeError,
     "band must be a pair (f_lo, f_hi) in Hz"),
    ("protocol-band-inf", lambda: env_spec(ENV).protocol("quick", band=(0, math.inf)),
     ValueError, "band must satisfy 0 <= f_lo < f_hi"),
    ("protocol-seed-negative", lambda: env_spec(ENV).protocol("quick", seed=-1), ValueError,
     "seed must be an integer >= 0"),
    ("protocol-n_points-small", lambda: env_spec(ENV).protocol("quick", n_points=4),
     ValueError, "n_points must be an integer >= 8"),
    ("protocol-sine-transient", lambda: env_spec(ENV).protocol("quick",
                                                                sine_transient_seconds=100),
     ValueError, "sine_transient_seconds must be in [0, 4)"),
    ("protocol-unknown-field", lambda: env_spec(ENV).protocol("quick", bogus=1), TypeError,
     "unexpected keyword argument 'bogus'"),
    ("ident-R-two", lambda: env_spec(ENV).ident_protocol(quick=True, n_realisations=2),
     ValueError, "n_realisations must be an integer >= 3"),
    ("ident-order-65", lambda: env_spec(ENV).ident_protocol(quick=True, order=65), ValueError,
     "order must be an integer in [1, 64]"),
    ("ident-basis-bogus", lambda: env_spec(ENV).ident_protocol(quick=True, basis="bogus"),
     ValueError, "unknown basis term 'bogus'"),
    ("ident-seed-fraction", lambda: env_spec(ENV).ident_protocol(quick=True, seed=1.5),
     TypeError, "seed must be an integer"),
    ("ident-n_transient", lambda: env_spec(ENV).ident_protocol(quick=True, n_transient=5),
     ValueError, "n_transient must be an integer in [0, 2)"),
    # the shared argument checks
    ("as_float-str", lambda: as_float("x", "1.0"), TypeError, "x must be a real number"),
    ("as_float-bool", lambda: as_float("x", np.bool_(True)), TypeError,
     "x must be a real number"),
    ("as_float-range", lambda: as_float("x", 5.0, gt=0, lt=5), ValueError,
     "x must be in (0, 5), got 5.0"),
    ("as_int-fraction", lambda: as_int("n", 2.5), TypeError, "n must be an integer"),
    ("as_int-inf", lambda: as_int("n", math.inf), TypeError, "n must be an integer"),
    ("as_int-bool", lambda: as_int("n", True), TypeError, "n must be an integer"),
    ("as_bool-int", lambda: as_bool("flag", 1), TypeError, "flag must be True or False"),
]


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(MAKE_CASES))
def test_make(case, call, exc, fragment):
    _expect(call, exc, fragment)


# ========================================================================================
# reset: options and seeds; the env continues exactly as a twin that never saw the call
# ========================================================================================


def _reset(**kw):
    return lambda env: env.reset(**kw)


def _opts(**options):
    return _reset(options=options)


RESET_CASES = [
    ("options-list", _reset(options=["task"]), TypeError, "reset options must be a dict"),
    ("options-str", _reset(options="multisine"), TypeError, "reset options must be a dict"),
    ("options-unknown-key", _opts(bogus=1), ValueError, "unknown reset option(s) ['bogus']"),
    ("options-int-key", _reset(options={1: 2}), ValueError, "unknown reset option(s) ['1']"),
    ("task-misspelt", _opts(task="Sine"), ValueError,
     "options['task'] must be 'multisine', 'sine' or an array"),
    ("task-scalar", _opts(task=5), ValueError, "options['task'] array must have shape (K,)"),
    ("task-none", _opts(task=None), TypeError, "options['task'] array must be real numbers"),
    ("task-empty", _opts(task=[]), ValueError, "options['task'] array must have shape (K,)"),
    ("task-3d", _opts(task=np.zeros((2, 2, 2))), ValueError,
     "options['task'] array must have shape (K,)"),
    ("task-1e308", _opts(task=np.full(10, 1e308)), ValueError,
     "options['task'] values must satisfy |v| <= 20000"),
    ("task-nan", _opts(task=np.full(10, np.nan)), ValueError, "options['task'] must be finite"),
    ("task-complex", _opts(task=[1 + 1j]), TypeError, "options['task'] array must be real"),
    ("task-strings", _opts(task=["a", "b"]), TypeError, "options['task'] array must be real"),
    ("task-bools", _opts(task=[True]), TypeError, "options['task'] array must be real"),
    ("rms-with-sine", _opts(task="sine", rms=0.1), ValueError,
     "reset option(s) ['rms'] do not apply to a sine task"),
    ("n_points-with-sine", _opts(task="sine", n_points=10), ValueError,
     "do not apply to a sine task"),
    ("amplitude-with-array", _opts(task=np.zeros(5), amplitude=1.0), ValueError,
     "do not apply to a array task"),
    ("n_periods-fraction", _opts(n_periods=2.7), TypeError,
     "options['n_periods'] must be an integer"),
    ("n_periods-zero", _opts(n_periods=0), ValueError, "options['n_periods'] must be an integer"),
    ("n_points-small", _opts(n_points=3), ValueError, "options['n_points'] must be an integer"),
    ("n_points-str", _opts(n_points="8"), TypeError, "options['n_points'] must be an integer"),
    ("task-too-long", _opts(n_points=10**8, n_periods=2), ValueError,
     "options n_points × n_periods must be <="),
    ("rms-zero", _opts(rms=0), ValueError, "options['rms'] must be in (0, 20000]"),
    ("rms-huge", _opts(rms=1e300), ValueError, "options['rms'] must be in (0, 20000]"),
    ("rms-str", _opts(rms="0.1"), TypeError, "options['rms'] must be a real number"),
    ("rms-nan", _opts(rms=float("nan")), ValueError, "options['rms'] must be finite"),
    ("f_max-no-line-seeded", _reset(seed=5, options={"f_max": 1e-9}), ValueError,
     "holds no odd line"),
    ("f_min-above-f_max", _reset(seed=5, options={"f_min": 1e9}), ValueError,
     "options['f_min'] must be below options['f_max']"),
    ("f_min-negative", _opts(f_min=-1.0), ValueError, "options['f_min'] must be >= 0"),
    ("band-reversed", _opts(f_min=30.0, f_max=10.0), ValueError,
     "options['f_min'] must be below options['f_max']"),
    ("n_f-one", _opts(n_f=1), ValueError, "options['n_f'] must be an integer >= 2"),
    ("n_f-fraction", _opts(n_f=2.5), TypeError, "options['n_f'] must be an integer"),
    ("lines_seed-negative", _opts(lines_seed=-1), ValueError,
     "options['lines_seed'] must be an integer >= 0"),
    ("sine-amplitude-1e300", _opts(task="sine", amplitude=1e300), ValueError,
     "options['amplitude'] must be in (0, 20000]"),
    ("sine-amplitude-zero", _opts(task="sine", amplitude=0.0), ValueError,
     "options['amplitude'] must be in (0, 20000]"),
    ("sine-frequency-nyquist", _opts(task="sine", frequency=60.0), ValueError,
     "options['frequency'] must be in (0, 50)"),
    ("sine-n_samples-zero", _opts(task="sine", n_samples=0), ValueError,
     "options['n_samples'] must be an integer"),
    ("sine-n_samples-fraction", _opts(task="sine", n_samples=2.5), TypeError,
     "options['n_samples'] must be an integer"),
    ("x0-str", _opts(x0="ab"), ValueError, "options['x0'] must be a finite real array"),
    ("x0-outside-safe-range", _opts(x0=[1e300, 0.0]), ValueError,
     "outside the safe range |y| <= y_max"),
    ("x0-nan", _opts(x0=[np.nan, 0.0]), ValueError, "options['x0'] must be a finite real array"),
    ("x0-wrong-length", _opts(x0=[0.0, 0.0, 0.0]), ValueError,
     "options['x0'] must be a finite real array of shape (2,)"),
    ("x0-bools", _opts(x0=[True, False]), ValueError, "options['x0'] must be a finite real"),
    ("x0-complex", _opts(x0=[1j, 0.0]), ValueError, "options['x0'] must be a finite real"),
    ("plant_params-fixed-plant", _opts(plant_params={"kc": 1.0}), ValueError,
     "options['plant_params'] applies only to perturbed tasks"),
    ("seed-negative", _reset(seed=-1), TypeError, "seed must be None or an integer >= 0"),
    ("seed-fraction", _reset(seed=1.5), TypeError, "seed must be None or an integer >= 0"),
    ("seed-str", _reset(seed="1"), TypeError, "seed must be None or an integer >= 0"),
    ("seed-bool", _reset(seed=True), TypeError, "seed must be None or an integer >= 0"),
    ("seed-list", _reset(seed=[1]), TypeError, "seed must be None or an integer >= 0"),
]


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(RESET_CASES))
def test_reset(case, call, exc, fragment):
    _twin_check(_single(), call, exc, fragment)


VEC_RESET_CASES = [
    ("seed-list-short", _reset(seed=[1, 2]), ValueError, "seed list must have 3 entries"),
    ("seed-list-negative", _reset(seed=[1, 2, -3]), TypeError,
     "seed must be None or an integer >= 0"),
    ("seed-str", _reset(seed="x"), TypeError, "seed must be None, an integer >= 0 or a list"),
    ("seed-fraction", _reset(seed=2.5), TypeError, "seed must be None, an integer >= 0"),
    ("task-rows", _opts(task=np.zeros((2, 5))), ValueError,
     "options['task'] has 2 rows, need 3 (one per sub-environment)"),
    ("task-rows-inf", _opts(task=np.full((3, 5), np.inf)), ValueError,
     "options['task'] must be finite"),
    ("options-list", _reset(options=["x"]), TypeError, "reset options must be a dict"),
    ("f_max-no-line-seeded", _reset(seed=7, options={"f_max": 1e-9}), ValueError,
     "holds no odd line"),
    ("x0-outside-safe-range", _reset(seed=7, options={"x0": [1.0, 0.0]}), ValueError,
     "outside the safe range"),
    ("rms-with-sine", _reset(seed=7, options={"task": "sine", "rms": 1.0}), ValueError,
     "do not apply to a sine task"),
]


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(VEC_RESET_CASES))
def test_reset_vector(case, call, exc, fragment):
    _twin_check(_vector(), call, exc, fragment)


PERTURBED_RESET_CASES = [
    ("plant_params-unknown", _opts(plant_params={"bogus": 1.0}), ValueError,
     "options['plant_params'] has unknown parameter(s) ['bogus']"),
    ("plant_params-list", _opts(plant_params=[1.0]), TypeError,
     "options['plant_params'] must be a dict"),
    ("plant_params-str-value", _opts(plant_params={"kc": "x"}), TypeError,
     "kc must be a real number"),
    ("plant_params-nan", _opts(plant_params={"kc": float("nan")}), ValueError,
     "kc must be finite"),
    ("plant_params-needs-more-substeps", _reset(seed=9, options={"plant_params": {"m": 0.5}}),
     ValueError, "needs 6 RK4 substeps per sample"),
    ("plant_params-too-stiff", _opts(plant_params={"m": 1e-6}), ValueError,
     "too stiff for the sample time"),
]


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(PERTURBED_RESET_CASES))
def test_reset_perturbed(case, call, exc, fragment):
    _twin_check(_single(PERT), call, exc, fragment)


BEAM_RESET_CASES = [
    ("x0-outside-safe-range", _opts(x0=[1.0, 0.0, 0.0, 0.0]), ValueError,
     "outside the safe range"),
    ("sine-frequency-nyquist", _opts(task="sine", frequency=1e9), ValueError,
     "options['frequency'] must be in (0,"),
    ("task-nan", _opts(task=[np.nan]), ValueError, "options['task'] must be finite"),
]


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(BEAM_RESET_CASES))
def test_reset_beam(case, call, exc, fragment):
    _twin_check(_single(BEAM), call, exc, fragment, before=10, after=90)


# ========================================================================================
# step: actions; twin check (mid-episode, on the autoreset step, beam)
# ========================================================================================


def _step(action):
    return lambda env: env.step(action)


STEP_CASES = [
    ("nan", _step(np.array([np.nan])), ValueError, "action must be finite"),
    ("inf", _step(np.array([np.inf])), ValueError, "action must be finite"),
    ("minus-inf", _step(np.array([-np.inf])), ValueError, "action must be finite"),
    ("nan-float32", _step(np.array([np.nan], dtype=np.float32)), ValueError,
     "action must be finite"),
    ("nan-list", _step([float("nan")]), ValueError, "action must be finite"),
    ("complex", _step(np.array([1 + 1j])), TypeError, "action must be real numbers"),
    ("complex-zero-imaginary", _step(np.array([0.1 + 0j])), TypeError,
     "action must be real numbers"),
    ("shape-2x4", _step(np.zeros((2, 4))), ValueError, "action must have shape (1,)"),
    ("shape-2", _step(np.zeros(2)), ValueError, "action must have shape (1,)"),
    ("shape-1x1", _step(np.zeros((1, 1))), ValueError, "action must have shape (1,)"),
    ("scalar", _step(0.1), ValueError, "action must have shape (1,)"),
    ("empty", _step(np.zeros(0)), ValueError, "action must have shape (1,)"),
    ("str", _step("a"), TypeError, "action must be real numbers"),
    ("numeric-str", _step(np.array(["1.0"])), TypeError, "action must be real numbers"),
    ("bytes", _step(b"\x00"), TypeError, "action must be real numbers"),
    ("none", _step(None), TypeError, "action must be real numbers"),
    ("bool", _step(np.array([True])), TypeError, "action must be real numbers"),
    ("object", _step(np.array([object()])), TypeError, "action must be real numbers"),
    ("dict", _step({"u": 1.0}), TypeError, "action must be real numbers"),
]


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(STEP_CASES))
def test_step(case, call, exc, fragment):
    _twin_check(_single(), call, exc, fragment)


def _vstep(action):
    return lambda env: env.step(action)


VEC_STEP_CASES = [
    ("nan", _vstep(np.full((3, 1), np.nan)), ValueError, "action must be finite"),
    ("one-inf", _vstep(np.array([[np.inf], [0.0], [0.0]])), ValueError,
     "action must be finite"),
    ("complex", _vstep(np.zeros((3, 1), complex)), TypeError, "action must be real numbers"),
    ("shape-2x4-not-reshaped", _vstep(np.zeros((2, 4))), ValueError,
     "action must have shape (3, 1) or (3,)"),
    ("shape-1x3", _vstep(np.zeros((1, 3))), ValueError, "action must have shape (3, 1) or (3,)"),
    ("shape-3x1x1", _vstep(np.zeros((3, 1, 1))), ValueError, "action must have shape (3, 1)"),
    ("shape-2x1", _vstep([[1.0], [2.0]]), ValueError, "action must have shape (3, 1) or (3,)"),
    ("str", _vstep("x"), TypeError, "action must be real numbers"),
    ("none", _vstep(None), TypeError, "action must be real numbers"),
    ("bool", _vstep(np.ones((3, 1), bool)), TypeError, "action must be real numbers"),
]


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(VEC_STEP_CASES))
def test_step_vector(case, call, exc, fragment):
    _twin_check(_vector(), call, exc, fragment)


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(VEC_STEP_CASES))
def test_step_vector_on_the_autoreset_step(case, call, exc, fragment):
    """Finding: a step rejected on an autoreset step left every sub-env inactive."""
    # 80 samples per episode: after 80 steps every sub-env ended, step 81 autoresets
    _twin_check(_vector(), call, exc, fragment, before=80, after=100)


BEAM_STEP_CASES = [
    ("nan", _step(np.array([np.nan])), ValueError, "action must be finite"),
    ("complex", _step(np.array([1j])), TypeError, "action must be real numbers"),
    ("shape", _step(np.zeros((2, 4))), ValueError, "action must have shape (1,)"),
]


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(BEAM_STEP_CASES))
def test_step_beam(case, call, exc, fragment):
    _twin_check(_single(BEAM), call, exc, fragment, before=10, after=90)


def test_step_before_reset_is_refused_and_harmless():
    """Finding: stepping before reset returned zeros with truncated=True, then TypeError."""
    for make in (_single(), _vector()):
        a, b = make(), make()
        vector = hasattr(a, "num_envs")
        act = np.zeros((3, 1)) if vector else np.zeros(1)
        step = a.step if vector else a.unwrapped.step  # (past gym.make's order check)
        _expect(step, RuntimeError, "call reset() before step()", act)
        assert _same(a.reset(seed=1), b.reset(seed=1))
        assert _same(_drive(a, 100), _drive(b, 100))


def test_step_after_episode_end_needs_reset():
    env = gym.make(ENV, **TINY)
    env.reset(seed=0)
    for _ in range(80):
        *_, trunc, _ = env.unwrapped.step(np.zeros(1))
    assert trunc
    _expect(env.unwrapped.step, RuntimeError, "call reset() before step()", np.zeros(1))


def test_rejected_first_call_does_not_break_gym_make_wrappers():
    """A rejected *first* reset or step left Gymnasium's passive checker without its
    reference data: the next step raised an unrelated TypeError."""
    bad_calls = ((False, lambda e: e.reset(options=["task"]), TypeError),
                 (True, lambda e: e.step(np.array([np.nan])), ValueError))
    for reset_first, bad, exc in bad_calls:
        a, b = gym.make(ENV, **TINY), gym.make(ENV, **TINY)
        if reset_first:
            assert _same(a.reset(seed=3), b.reset(seed=3))
        with pytest.raises(exc):
            bad(a)
        assert _same(a.reset(seed=3), b.reset(seed=3))
        assert _same(_drive(a, 100), _drive(b, 100))


@pytest.mark.parametrize("env_id", [ENV, BEAM])
def test_rejected_step_with_a_noise_refill_pending_leaves_the_random_stream(env_id):
    """A rejected step refilled the noise buffer first: the twin's noise diverged."""
    a, b = (gym.make(env_id, n_points=1000) for _ in range(2))
    a.reset(seed=1)
    b.reset(seed=1)
    for _ in range(20000):
        if a.unwrapped._sim._refill:
            break
        assert _same(a.step(np.array([0.01])), b.step(np.array([0.01])))
    assert a.unwrapped._sim._refill
    _expect(a.step, ValueError, "action must be finite", np.array([np.nan]))
    assert _same(a.reset(), b.reset())  # the new episode's noise comes from the same stream
    assert _same(_drive(a, 50), _drive(b, 50))


# ========================================================================================
# model: PNLSS model files
# ========================================================================================

# -- consistency and sizes at make time, and a closed env ------------------------------


def _mkv(n, env_id=ENV, **kw):
    return lambda: gym.make_vec(env_id, n, **kw)


def _proto(name="thesis", env_id=ENV, overrides=None, **changes):
    return lambda: env_spec(env_id).with_overrides(**(overrides or {})).protocol(name, **changes)


_RATE = "must be 1 / (np_max × dt)"

CONSISTENCY_CASES = [
    # the task's outer rate against the agent rate (np_max agent samples per outer sample)
    ("n_points-200-dt-1", _mk(n_points=200, dt=1.0), ValueError,
     f"fs_outer = 100 Hz {_RATE} = 0.1 Hz"),
    ("dt-0.002", _mk(dt=0.002), ValueError, f"fs_outer = 100 Hz {_RATE} = 50 Hz"),
    ("dt-1e-9", _mk(dt=1e-9), ValueError, f"{_RATE} = 1e+08 Hz"),
    ("dt-slightly-off", _mk(dt=1.001e-3), ValueError, _RATE),
    ("np_max-alone", _mk(np_max=20), ValueError, f"{_RATE} = 50 Hz (np_max = 20"),
    ("fs_outer-alone", _mk(fs_outer=50.0), ValueError, f"fs_outer = 50 Hz {_RATE} = 100 Hz"),
    ("beam-dt-alone", _mk(BEAM, dt=1 / 1024), ValueError, f"fs_outer = 102.4 Hz {_RATE}"),
    ("ideal-dt-alone", _mk(IDEAL, dt=5e-4), ValueError, _RATE),
    ("perturbed-dt-alone", _mk(PERT, dt=5e-4), ValueError, _RATE),
    ("vector-dt-alone", _mkv(2, dt=0.002), ValueError, f"{_RATE} = 50 Hz"),
    # sizes, checked before anything is allocated
    ("num_envs-1e7", _mkv(10**7), ValueError, "the state of 10000000 sub-environments would need"),
    ("num_envs-1e7-beam", _mkv(10**7, BEAM), ValueError, "use fewer sub-environments"),
    ("beam-fs_sensor-1e12", _mk(BEAM, fs_sensor=1e12), ValueError,
     "fs_sensor = 1e+12 Hz gives 1953125000 sensor samples per agent sample"),
    ("beam-fs_sensor-above-the-substep-cap", _mk(BEAM, fs_sensor=512.0 * 20_000), ValueError,
     "at most 10000 are stepped per agent sample"),
    ("protocol-dt-1e-9", _proto(overrides={"dt": 1e-9, "fs_outer": 1e8}), ValueError,
     "the 'thesis' protocol needs episodes of 1e+10 agent samples"),
    ("protocol-quick-dt-1e-9", _proto("quick", overrides={"dt": 1e-9, "fs_outer": 1e8}),
     ValueError, "the 'quick' protocol needs episodes of"),
    ("protocol-long-task", _proto(overrides={"n_points": 10**7}), ValueError,
     "n_points = 10000000, n_periods = 5"),
    ("protocol-long-sine", _proto(sine_seconds=1e6, sine_transient_seconds=1.0), ValueError,
     "a 1e+06 s sine test"),
    ("protocol-points-change", _proto(n_points=10**7), ValueError, "needs episodes of 5e+08"),
    ("protocol-realisations-memory", _proto(n_realisations=10**7), ValueError,
     "episodes of 200000 agent samples) would need about"),
]


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(CONSISTENCY_CASES))
def test_make_consistency_and_size(case, call, exc, fragment):
    """Findings: ``gym.make(ID, n_points=200, dt=1.0)`` built a task at another rate than the
    env runs it; ``make_vec(num_envs=10**7)``, ``dt=1e-9`` and a beam ``fs_sensor=1e12`` ran
    into MemoryError or a hang.  Each is refused at make (or protocol) time."""
    _expect(call, exc, fragment)


def test_consistent_rates_and_sizes_are_accepted():
    env = gym.make(ENV, dt=0.002, fs_outer=50.0, n_points=8)
    assert env.unwrapped.task_spec.task.fs_outer == 50.0
    env.close()
    gym.make(ENV, dt=5e-4, np_max=20, n_points=8).close()
    gym.make(BEAM, fs_sensor=8192.0, n_points=8).close()
    assert env_spec(ENV).protocol("thesis").n_realisations == 10


def _closed(make, then):
    def call():
        env = make()
        env.reset(seed=0)
        env.close()
        return then(env)
    return call


_ONE = np.array([0.1])
_THREE = np.zeros((3, 1))

CLOSED_CASES = [
    ("step", _closed(_single(), lambda e: e.step(_ONE)), RuntimeError,
     "the environment is closed"),
    ("reset", _closed(_single(), lambda e: e.reset(seed=1)), RuntimeError,
     "the environment is closed"),
    ("step-after-two-closes", _closed(_single(), lambda e: (e.close(), e.step(_ONE))),
     RuntimeError, "the environment is closed"),
    ("step-bad-action", _closed(_single(), lambda e: e.step(np.array([np.nan]))),
     RuntimeError, "the environment is closed"),
    ("vector-step", _closed(_vector(), lambda e: e.step(_THREE)), RuntimeError,
     "the environment is closed"),
    ("vector-reset", _closed(_vector(), lambda e: e.reset(seed=1)), RuntimeError,
     "the environment is closed"),
    ("beam-step", _closed(_single(BEAM), lambda e: e.step(np.array([0.01]))), RuntimeError,
     "the environment is closed"),
    ("unwrapped-step", _closed(_single(), lambda e: e.unwrapped.step(_ONE)), RuntimeError,
     "the environment is closed"),
]


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(CLOSED_CASES))
def test_closed_env_refuses_step_and_reset(case, call, exc, fragment):
    """Finding: ``step()`` after ``close()`` worked."""
    _expect(call, exc, fragment)


TASK_SHAPE_CASES = [
    ("three-rows-on-a-single-env", _opts(task=np.zeros((3, 80))), ValueError,
     "options['task'] has 3 rows; a single environment takes one task"),
    ("two-rows-on-a-single-env", _opts(task=[[0.0] * 80, [0.1] * 80]), ValueError,
     "options['task'] has 2 rows"),
    ("ragged-rows", _opts(task=[[0.0] * 80, [0.0] * 70]), ValueError,
     "options['task'] array must be rectangular"),
    ("ragged-scalars-and-rows", _opts(task=[0.0, [0.0, 1.0]]), ValueError,
     "options['task'] array must be rectangular"),
]


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(TASK_SHAPE_CASES))
def test_reset_task_shapes(case, call, exc, fragment):
    """Findings: a 3-row ``options["task"]`` on a single env silently used row 0; a ragged
    task raised numpy's own error.  The env continues as its twin."""
    _twin_check(_single(), call, exc, fragment)


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), [
    pytest.param("ragged-rows", _opts(task=[[0.0] * 80, [0.0] * 70, [0.0] * 80]), ValueError,
                 "options['task'] array must be rectangular", id="ragged-rows"),
])
def test_reset_vector_task_shapes(case, call, exc, fragment):
    _twin_check(_vector(), call, exc, fragment)


@pytest.mark.parametrize(("case", "call", "fragment"), [
    pytest.param("multisine", _opts(n_points=10**7, n_periods=10),
                 "the tasks of 2000 sub-environments (100000000 outer samples each) would need",
                 id="multisine"),
    pytest.param("sine", _opts(task="sine", n_samples=10**8), "100000000 outer samples each",
                 id="sine"),
])
def test_reset_vector_tasks_too_big_for_memory(case, call, fragment):
    """2000 rows of 10⁸ outer samples (5 TB) are refused before a task is made."""
    _twin_check(_vector(n=2000), call, ValueError, fragment, before=3, after=20)


_DEFAULT_MODEL = env_spec(ENV).default_model_path()


def _model_dict() -> dict:
    return model_to_dict(load_model(_DEFAULT_MODEL))


def _mfile(mut=None, text=None, raw=None, edit=None, **load_kw):
    """A model-file case: write the default model changed by ``mut`` (dict), ``edit`` (the
    JSON text), or given ``text``/``raw`` bytes, then ``load_model`` it."""

    def run(tmp: Path):
        p = tmp / "model.json"
        if raw is not None:
            p.write_bytes(raw)
        elif text is not None:
            p.write_text(text, encoding="utf-8")
        else:
            d = _model_dict()
            if mut is not None:
                mut(d)
            t = json.dumps(d)
            p.write_text(edit(t) if edit is not None else t, encoding="utf-8")
        return load_model(p, **load_kw)

    return run


def _set(key, value):
    return lambda d: d.__setitem__(key, value)


def _del(key):
    return lambda d: d.pop(key)


def _v1(exponents):
    def mut(d):
        d.pop("basis")
        d["version"] = 1
        d["exponents"] = exponents
    return mut


def _special(kind):
    """A model path that is not a regular file."""

    def run(tmp: Path):
        p = tmp / "model.json"
        if kind == "dir":
            p.mkdir()
        elif kind == "fifo":
            os.mkfifo(p)
        elif kind == "zero-link":
            p.symlink_to("/dev/zero")
        elif kind == "dangling":
            p.symlink_to(tmp / "nowhere.json")
        elif kind == "missing":
            pass
        elif kind == "sparse-huge":  # 65 MiB, no data: refused by its size, never read
            with open(p, "wb") as fh:
                fh.truncate(65 * 1024 * 1024)
        return load_model(p)

    return run


_UNSTABLE_A = [[1.05, 0.0], [0.0, 0.5]]

MODEL_CASES = [
    # tag and version
    ("format-missing", _mfile(_del("format")), ValueError, "format tag must be 'fblin_gym.pnlss'"),
    ("format-wrong", _mfile(_set("format", "pickle")), ValueError, "format tag must be"),
    ("version-3", _mfile(_set("version", 3)), ValueError, "unsupported version 3"),
    ("version-true", _mfile(_set("version", True)), ValueError, "unsupported version True"),
    ("version-float", _mfile(_set("version", 2.0)), ValueError, "unsupported version 2.0"),
    ("version-str", _mfile(_set("version", "2")), ValueError, "unsupported version '2'"),
    # order
    ("order-zero", _mfile(_set("order", 0)), ValueError, "order must be an integer in [1, 64]"),
    ("order-huge", _mfile(_set("order", 10**6)), ValueError, "order must be an integer in [1, 64]"),
    ("order-bool", _mfile(_set("order", True)), ValueError, "order must be an integer in [1, 64]"),
    ("order-float", _mfile(_set("order", 2.0)), ValueError, "order must be an integer in [1, 64]"),
    ("order-str", _mfile(_set("order", "2")), ValueError, "order must be an integer in [1, 64]"),
    ("order-missing", _mfile(_del("order")), ValueError, "order must be an integer in [1, 64]"),
    # basis
    ("basis-str", _mfile(_set("basis", "y^2")), ValueError, "field 'basis' must be a list"),
    ("basis-entry-not-object", _mfile(_set("basis", [2, 3])), ValueError,
     "must be an object with a 'kind'"),
    ("basis-kind-code", _mfile(_set("basis", [{"kind": "__import__('os')"},
                                              {"kind": "pow", "p": 3}])), ValueError,
     ".kind must be 'pow', 'spow' or 'tanh'"),
    ("basis-p-zero", _mfile(_set("basis", [{"kind": "pow", "p": 0}, {"kind": "pow", "p": 3}])),
     ValueError, "exponent of a 'pow' term must be an integer in [1, 15], got 0"),
    ("basis-p-huge", _mfile(_set("basis", [{"kind": "pow", "p": 10**6},
                                           {"kind": "pow", "p": 3}])), ValueError,
     "exponent of a 'pow' term must be an integer in [1, 15]"),
    ("basis-p-negative", _mfile(_set("basis", [{"kind": "pow", "p": -1},
                                               {"kind": "pow", "p": 3}])), ValueError,
     "exponent of a 'pow' term must be an integer in [1, 15]"),
    ("basis-p-float", _mfile(_set("basis", [{"kind": "pow", "p": 2.0},
                                            {"kind": "pow", "p": 3}])), ValueError,
     "p must be an integer, got 2.0"),
    ("basis-p-str", _mfile(_set("basis", [{"kind": "pow", "p": "2"},
                                          {"kind": "pow", "p": 3}])), ValueError,
     "p must be an integer, got '2'"),
    ("basis-p-bool", _mfile(_set("basis", [{"kind": "pow", "p": True},
                                           {"kind": "pow", "p": 3}])), ValueError,
     "p must be an integer, got True"),
    ("basis-tanh-zero", _mfile(_set("basis", [{"kind": "tanh", "scale": 0},
                                              {"kind": "pow", "p": 3}])), ValueError,
     "scale of a tanh term must be a finite number > 0"),
    ("basis-tanh-str", _mfile(_set("basis", [{"kind": "tanh", "scale": "1e-3"},
                                             {"kind": "pow", "p": 3}])), ValueError,
     "scale must be a number"),
    ("basis-extra-field", _mfile(_set("basis", [{"kind": "pow", "p": 2, "code": "x"},
                                                {"kind": "pow", "p": 3}])), ValueError,
     "unknown field(s) ['code']"),
    ("basis-duplicate-terms", _mfile(_set("basis", [{"kind": "pow", "p": 2},
                                                    {"kind": "pow", "p": 2}])), ValueError,
     "duplicate basis term(s) ['y^2']"),
    ("basis-shorter-than-E", _mfile(_set("basis", [{"kind": "pow", "p": 2}])), ValueError,
     "field 'E' must have shape (2, 1)"),
    ("v1-duplicate-exponents", _mfile(_v1([2, 2])), ValueError, "duplicate basis term(s)"),
    ("v1-exponent-float", _mfile(_v1([2.0, 3])), ValueError,
     "exponents must be a list of integers >= 1"),
    ("v1-exponent-huge", _mfile(_v1([2, 10**6])), ValueError,
     "exponent of a 'pow' term must be an integer in [1, 15]"),
    ("v1-exponents-missing", _mfile(_v1(None)), ValueError,
     "exponents must be a list of integers >= 1"),
    # dt
    ("dt-zero", _mfile(_set("dt", 0)), ValueError, "dt must be a number in [1e-12, 1e6] s"),
    ("dt-negative", _mfile(_set("dt", -1e-3)), ValueError, "dt must be a number in"),
    ("dt-str", _mfile(_set("dt", "0.001")), ValueError, "dt must be a number in"),
    ("dt-bool", _mfile(_set("dt", True)), ValueError, "dt must be a number in"),
    ("dt-huge", _mfile(_set("dt", 1e308)), ValueError, "dt must be a number in"),
    ("dt-subnormal", _mfile(_set("dt", 1e-320)), ValueError, "dt must be a number in"),
    ("dt-missing", _mfile(_del("dt")), ValueError, "dt must be a number in"),
    # A
    ("A-string-entry", _mfile(_set("A", [["0.99", 0], [0, 0.5]])), ValueError,
     "field 'A' must be a number, got '0.99'"),
    ("A-bool-entry", _mfile(_set("A", [[True, 0], [0, 0.5]])), ValueError,
     "field 'A' must be a number, got True"),
    ("A-3x3", _mfile(_set("A", np.eye(3).tolist())), ValueError,
     "field 'A' must have shape (2, 2), got a list of 3"),
    ("A-ragged", _mfile(_set("A", [[0.5], [0, 0.5]])), ValueError,
     "field 'A' must have shape (2, 2)"),
    ("A-object", _mfile(_set("A", {"0": 1})), ValueError, "field 'A' must have shape (2, 2)"),
    ("A-null", _mfile(_set("A", None)), ValueError, "field 'A' must have shape (2, 2)"),
    ("A-missing", _mfile(_del("A")), ValueError, "missing field 'A'"),
    ("A-1e200", _mfile(_set("A", [[0.5, 1e200], [0, 0.5]])), ValueError,
     "field 'A' has an entry of magnitude 1e+200 > 1e+150"),
    ("A-unstable", _mfile(_set("A", _UNSTABLE_A)), ValueError,
     "the linear part is unstable (spectral radius of 'A' = 1.05 >= 1)"),
    ("A-marginal", _mfile(_set("A", [[1.0, 0.0], [0.0, 0.5]])), ValueError,
     "spectral radius of 'A' = 1 >= 1"),
    # B, C, D, E
    ("B-1e300", _mfile(_set("B", [1e300, 0.0])), ValueError, "field 'B' has an entry of magnitude"),
    ("B-wrong-length", _mfile(_set("B", [1.0])), ValueError, "field 'B' must have shape (2,)"),
    ("B-str", _mfile(_set("B", "1,0")), ValueError, "field 'B' must have shape (2,)"),
    ("C-zero", _mfile(_set("C", [0, 0])), ValueError, "field 'C' is all zero"),
    ("C-missing", _mfile(_del("C")), ValueError, "missing field 'C'"),
    ("D-true", _mfile(_set("D", True)), ValueError, "field 'D' must be a number, got True"),
    ("D-str", _mfile(_set("D", "0.0")), ValueError, "field 'D' must be a number, got '0.0'"),
    ("D-list", _mfile(_set("D", [0.0])), ValueError, "field 'D' must be a number"),
    ("E-wrong-shape", _mfile(_set("E", [[1, 2, 3], [1, 2, 3]])), ValueError,
     "field 'E' must have shape (2, 2)"),
    ("E-str", _mfile(_set("E", "0")), ValueError, "field 'E' must have shape (2, 2)"),
    ("B-and-E-zero", _mfile(lambda d: (d.__setitem__("B", [0, 0]),
                                       d.__setitem__("E", [[0, 0], [0, 0]]))), ValueError,
     "fields 'B' and 'E' are all zero"),
    # free-form parts
    ("fit-str", _mfile(_set("fit", "x")), ValueError, "must be JSON objects"),
    ("meta-list", _mfile(_set("meta", [1])), ValueError, "must be JSON objects"),
    ("env_overrides-str", _mfile(_set("env_overrides", "kc=1")), ValueError,
     "must be JSON objects"),
    # JSON-level attacks
    ("nan-literal", _mfile(edit=lambda t: t.replace('"D": ', '"D": NaN, "x": ')), ValueError,
     "non-finite number NaN"),
    ("infinity-literal", _mfile(edit=lambda t: t.replace('"D": ', '"D": -Infinity, "x": ')),
     ValueError, "non-finite number -Infinity"),
    ("overflowing-literal", _mfile(edit=lambda t: t.replace('"D": ', '"D": 1e400, "x": ')),
     ValueError, "field 'D' contains non-finite values"),
    ("huge-integer-literal", _mfile(edit=lambda t: t.replace('"D": ', '"D": ' + "9" * 5000
                                                             + ', "x": ')), ValueError,
     "Exceeds the limit (4300 digits)"),
    ("duplicate-key", _mfile(edit=lambda t: t[:-1] + ', "A": [[1.05, 0], [0, 0.5]]}'),
     ValueError, "duplicate key 'A'"),
    ("deep-nesting", _mfile(text='{"meta": ' + "[" * 100_000 + "]" * 100_000 + "}"),
     ValueError, "nested too deeply"),
    ("top-level-list", _mfile(text="[1, 2]"), ValueError, "expected a JSON object, got list"),
    ("top-level-str", _mfile(text='"model"'), ValueError, "expected a JSON object, got str"),
    ("empty-file", _mfile(text=""), ValueError, "not valid JSON (truncated or corrupt)"),
    ("truncated", _mfile(edit=lambda t: t[: len(t) // 2]), ValueError,
     "not valid JSON (truncated or corrupt)"),
    ("utf8-bom", _mfile(edit=lambda t: "\ufeff" + t), ValueError, "not valid JSON"),
    ("latin-1", _mfile(raw='{"format": "fblin_gym.pnlss", "name": "Düffing"}'.encode("latin-1")),
     ValueError, "not a UTF-8 text file"),
    ("nul-bytes", _mfile(raw=b"\x00" * 64), ValueError, "not valid JSON"),
    ("pickle-bytes", _mfile(raw=pickle.dumps({"A": 1})), ValueError, "not a UTF-8 text file"),
    # special files and the size cap
    ("directory", _special("dir"), ValueError, "is a directory; a regular file is needed"),
    ("fifo", _special("fifo"), ValueError, "is a FIFO; a regular file is needed"),
    ("link-to-dev-zero", _special("zero-link"), ValueError, "is a device; a regular file"),
    ("dangling-link", _special("dangling"), FileNotFoundError, "does not exist"),
    ("missing", _special("missing"), FileNotFoundError, "model file"),
    ("over-the-size-cap", _special("sparse-huge"), ValueError,
     "more than the limit of 67108864 bytes"),
    ("over-a-given-cap", _mfile(max_bytes=100), ValueError, "more than the limit of 100 bytes"),
]


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(MODEL_CASES))
def test_model_file(case, call, exc, fragment, tmp_path):
    _expect(call, exc, fragment, tmp_path)


def test_model_file_dev_zero_itself():
    _expect(load_model, ValueError, "/dev/zero is a device", "/dev/zero")


def test_unstable_model_loads_only_when_allowed(tmp_path):
    m = _mfile(_set("A", _UNSTABLE_A), allow_unstable=True)(tmp_path)
    assert np.max(np.abs(np.linalg.eigvals(m.A))) == pytest.approx(1.05)
    assert _mfile()(tmp_path).is_stable()  # the unchanged default model loads


def test_save_model_refuses_unserialisable_meta_and_keeps_the_old_file(tmp_path):
    good = load_model(_DEFAULT_MODEL)
    path = save_model(good, tmp_path / "m.json")
    before = path.read_bytes()
    for meta in ({"x": object()}, {"x": float("nan")}, {"x": 1j}):
        _expect(save_model, ValueError, "model cannot be written as JSON",
                good.replace(meta=meta), path)
        assert path.read_bytes() == before
        assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json"]  # no temp left


# ========================================================================================
# data: identification data files (identify --data)
# ========================================================================================

_R, _P, _N = 4, 3, 16


# -- models an agent cannot use: unreachable output, absurd gains and scales, another plant


def _scaled(key, factor):
    return lambda d: d.__setitem__(key, (np.asarray(d[key]) * factor).tolist())


MODEL_SANITY_CASES = [
    ("B-zero", _mfile(_set("B", [0.0, 0.0])), ValueError,
     "field 'B' is all zero (the input never reaches the state"),
    ("C-times-1e-300", _mfile(_scaled("C", 1e-300)), ValueError,
     "field 'C' has a nonzero entry of magnitude"),
    ("B-times-1e-300", _mfile(_scaled("B", 1e-300)), ValueError,
     "field 'B' has a nonzero entry of magnitude"),
    ("A-tiny-entry", _mfile(lambda d: d["A"][0].__setitem__(1, 1e-200)), ValueError,
     "field 'A' has a nonzero entry of magnitude 1e-200 < 1e-150"),
    ("E-tiny-entry", _mfile(lambda d: d["E"][0].__setitem__(0, -1e-160)), ValueError,
     "field 'E' has a nonzero entry of magnitude 1e-160"),
    ("D-tiny", _mfile(_set("D", 1e-300)), ValueError, "field 'D' has a nonzero entry"),
    ("input-unobservable", _mfile(lambda d: d.update(A=[[0.5, 0.0], [0.0, 0.4]], B=[1.0, 0.0],
                                                     C=[0.0, 1.0])), ValueError,
     "the input never reaches the output through the linear part"),
    ("tanh-scale-1e-300", _mfile(_set("basis", [{"kind": "tanh", "scale": 1e-300},
                                                {"kind": "pow", "p": 3}])), ValueError,
     "the scale of a tanh term must be in [1e-12, 1e+12] (output unit), got 1e-300"),
    ("tanh-scale-1e300", _mfile(_set("basis", [{"kind": "pow", "p": 2},
                                               {"kind": "tanh", "scale": 1e300}])), ValueError,
     "field 'basis'[1]: the scale of a tanh term must be in"),
    ("basis-and-exponents", _mfile(_set("exponents", [2, 3])), ValueError,
     "give either 'basis' (version 2) or 'exponents' (version 1), not both"),
    ("basis-and-exponents-v1", _mfile(lambda d: d.update(version=1, exponents=[2, 3])),
     ValueError, "not both"),
]


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(MODEL_SANITY_CASES))
def test_model_file_sanity(case, call, exc, fragment, tmp_path):
    """Findings: ``B=0`` or ``C×1e-300`` (the input never reaches the output), a tanh scale
    of 1e-300 and a file with both ``basis`` and ``exponents`` were loaded."""
    _expect(call, exc, fragment, tmp_path)


def _use(agent, change=None, env_id=ENV, meta_env=None):
    """Build ``agent`` on ``env_id`` with the default model changed (the model object)."""

    def call():
        from fblin_gym.agents import make_agent

        m = load_model(_DEFAULT_MODEL)
        if change is not None:
            m = change(m)
        if meta_env is not None:
            m = m.replace(meta={**m.meta, "data": {**m.meta["data"], "env_id": meta_env}})
        return make_agent(agent, env_spec(env_id), 1, model=m)

    return call


_OTHER_PLANT = "the model was identified on fblin_gym/Beam-v0 (a beam plant), not on a duffing"
_MODEL_AGENTS = ("mpc-ukf", "nmpc", "mpc-ukf-robust", "fl-inverse", "fl-physics-ukf")
_NEEDS_CASADI = pytest.mark.skipif(find_spec("casadi") is None, reason="needs casadi")


def _agent_param(agent, *rest):
    marks = [_NEEDS_CASADI] if agent == "nmpc" else []
    return pytest.param(*rest, id=rest[0], marks=marks)


MODEL_USE_CASES = [
    *[_agent_param(a, f"{a}-meta-names-Beam-v0", _use(a, meta_env=BEAM), ValueError,
                   _OTHER_PLANT) for a in _MODEL_AGENTS],
    *[_agent_param(a, f"{a}-B-zero", _use(a, lambda m: m.replace(B=m.B * 0)), ValueError,
                   "the model's input never reaches its output") for a in _MODEL_AGENTS],
    *[_agent_param(a, f"{a}-C-times-1e-300", _use(a, lambda m: m.replace(C=m.C * 1e-300)),
                   ValueError, "the model's dynamics have a peak gain of")
      for a in _MODEL_AGENTS],
    *[_agent_param(a, f"{a}-D-1e10", _use(a, lambda m: m.replace(D=1e10)), ValueError,
                   "the model's feedthrough D = 1e+10 m/N exceeds 1e+03")
      for a in _MODEL_AGENTS],
    ("gain-times-1e9", _use("mpc-ukf", lambda m: m.replace(C=m.C * 1e9)), ValueError,
     "the model's dynamics have a peak gain of"),
    ("thesis-beam-model-on-the-duffing",
     _use("mpc-ukf", lambda m: m.replace(meta={"source": "thesis Table B.2",
                                              "system": "beam"})), ValueError,
     "the model describes a beam plant, not the duffing plant of fblin_gym/Duffing-v0"),
    ("meta-env_id-names-Beam-v0",
     _use("mpc-ukf", lambda m: m.replace(meta={"env_id": BEAM})), ValueError, _OTHER_PLANT),
    ("meta-names-a-deadzone-plant", _use("mpc-ukf", meta_env="fblin_gym/DuffingDeadzone-v0"),
     ValueError, "(a duffing-deadzone plant), not on a duffing plant"),
    ("wrong-rate", _use("mpc-ukf", lambda m: m.replace(dt=5e-4)), ValueError,
     "model sample time 0.0005 s does not match the agent rate"),
    ("basis-and-exponents-object", lambda: load_model(_DEFAULT_MODEL).replace(
        basis=(2, 3), exponents=(2, 3)), TypeError, "give either basis or exponents"),
    ("basis-and-exponents-constructor", lambda: PNLSSModel(
        np.eye(2) * 0.5, [1.0, 0.0], [1.0, 0.0], 0.0, np.zeros((2, 2)), basis=(2, 3), dt=1e-3,
        exponents=(2, 3)), TypeError, "give either basis or exponents"),
]


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(MODEL_USE_CASES))
def test_model_used_on_an_env(case, call, exc, fragment):
    """Findings: a model whose meta names Beam-v0 was used on the Duffing by 4 agents;
    ``B=0``, ``C×1e-300`` gave 109–115 % tracking error and ``D=1e10`` 10¹³ %.  Every
    model-based agent refuses them when it is built from the spec."""
    _expect(call, exc, fragment)


def test_models_of_the_same_plant_kind_are_accepted():
    from fblin_gym.agents import make_agent

    # the Duffing model on the tasks sharing its plant family (its meta names Duffing-v0)
    for env_id in (ENV, PERT, "fblin_gym/DuffingStrong-v0", "fblin_gym/DuffingWide-v0"):
        make_agent("mpc-ukf", env_spec(env_id), 1, model=load_model(_DEFAULT_MODEL))


def _experiment():
    rng = np.random.default_rng(0)
    u = np.tile(rng.standard_normal((_R, 1, _N)), (1, _P, 1))
    y = 0.5 * u + 0.2 * np.roll(u, 1, -1) + 1e-3 * rng.standard_normal(u.shape)
    return u, y


class _Touch:
    """Unpickling this creates a file: proof that a loader ran code from a file."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _npz_bytes(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _npy(a, allow_pickle=False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=allow_pickle)
    return buf.getvalue()


def _zip(**members) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, raw in members.items():
            zf.writestr(name.replace("__", "."), raw)
    return buf.getvalue()


def _forged_npy(shape) -> bytes:
    """A .npy header declaring ``shape`` float64, followed by 64 bytes of data."""
    hdr = io.BytesIO()
    np.lib.format.write_array_header_1_0(hdr, {"descr": "<f8", "fortran_order": False,
                                               "shape": shape})
    return hdr.getvalue() + b"\0" * 64  # (the header writer writes the magic string too)


def _dfile(name, content=None, **load_kw):
    """A data-file case: ``content(tmp, u, y)`` gives the bytes or text of ``name``."""

    def run(tmp: Path):
        u, y = _experiment()
        p = tmp / name
        c = content(tmp, u, y) if content is not None else None
        if isinstance(c, bytes):
            p.write_bytes(c)
        elif isinstance(c, str):
            p.write_text(c, encoding="utf-8")
        return load_data(p, **load_kw)

    return run


def _npz(**changes):
    """An .npz of the experiment with arrays changed (``None`` drops one)."""

    def content(tmp, u, y):
        arrays = {"u": u, "y": y, "fs": np.float64(100.0)}
        for k, v in changes.items():
            if v is None:
                arrays.pop(k)
            else:
                arrays[k] = v(u, y) if callable(v) else v
        return _npz_bytes(**arrays)

    return content


def _csv(text):
    return lambda tmp, u, y: text


def _mat(**changes):
    def content(tmp, u, y):
        import scipy.io

        d = {"u": u, "y": y, "fs": 100.0}
        d.update({k: (v(u, y) if callable(v) else v) for k, v in changes.items()})
        buf = io.BytesIO()
        scipy.io.savemat(buf, d)
        return buf.getvalue()

    return content


def _dspecial(kind, name="data.npz"):
    def run(tmp: Path):
        p = tmp / name
        if kind == "dir":
            p.mkdir()
        elif kind == "fifo":
            os.mkfifo(p)
        elif kind == "zero-link":
            p.symlink_to("/dev/zero")
        elif kind == "dangling":
            p.symlink_to(tmp / "nowhere.npz")
        return load_data(p)

    return run


_PERIODIC_CSV = "u,y,realisation\n" + "".join(
    f"{v:.6f},{0.5 * v + 0.01 * np.sin(3 * i):.6f},{r}\n" for r in (0, 1)
    for i, v in enumerate(np.tile(np.sin(np.arange(16) * 0.7 + r), 3)))

DATA_CASES = [
    # .npz: nothing is ever unpickled
    ("npz-object-array", _dfile("o.npz", _npz(u=np.array([object()] * 3, dtype=object))),
     TypeError, "cannot be loaded without unpickling"),
    ("npz-object-fs", _dfile("o.npz", _npz(fs=np.array({"a": 1}, dtype=object))), TypeError,
     "fs holds Python objects"),
    ("npz-pickled-npy-member", _dfile("p.npz", lambda tmp, u, y: _zip(
        u__npy=_npy(np.array([_Touch(tmp / "PWNED")], dtype=object), allow_pickle=True),
        y__npy=_npy(y), fs__npy=_npy(np.float64(100)))), TypeError,
     "cannot be loaded without unpickling"),
    ("npz-is-a-pickle", _dfile("p.npz", lambda tmp, u, y: pickle.dumps(_Touch(tmp / "PWNED"))),
     ValueError, "is not a readable .npz archive"),
    ("npz-forged-header-huge", _dfile("f.npz", lambda tmp, u, y: _zip(
        u__npy=_forged_npy((10**6, 10**6)), y__npy=_npy(y), fs__npy=_npy(np.float64(100)))),
     ValueError, "truncated or forged"),
    ("npz-forged-header", _dfile("f.npz", lambda tmp, u, y: _zip(
        u__npy=_forged_npy((10**4, 10**4)), y__npy=_npy(y), fs__npy=_npy(np.float64(100)))),
     ValueError, "truncated or forged"),
    ("npz-damaged-header", _dfile("f.npz", lambda tmp, u, y: _zip(
        u__npy=b"\x93NUMPY\x01\x00garbage", y__npy=_npy(y))), ValueError,
     "cannot read key 'u'"),
    ("npz-raw-member", _dfile("r.npz", lambda tmp, u, y: _zip(u=b"\x00" * 64, y__npy=_npy(y),
                                                              fs__npy=_npy(np.float64(100)))),
     TypeError, "u must be a real numeric array, got a bytes"),
    ("npz-declared-size-cap", _dfile("v.npz", _npz(), max_bytes=2000), ValueError,
     "more than max_bytes = 2000"),
    ("npz-single-npy", _dfile("a.npz", lambda tmp, u, y: _npy(u)), ValueError,
     "is a single .npy array, not an .npz archive"),
    ("npz-random-bytes", _dfile("g.npz", lambda tmp, u, y: bytes(range(256)) * 4), ValueError,
     "is not a readable .npz archive"),
    ("npz-empty", _dfile("e.npz", lambda tmp, u, y: b""), ValueError,
     "is not a readable .npz archive"),
    ("npz-truncated", _dfile("t.npz", lambda tmp, u, y: _npz()(tmp, u, y)[:200]), ValueError,
     "is not a readable .npz archive"),
    ("npz-complex", _dfile("c.npz", _npz(u=lambda u, y: u + 0j)), TypeError,
     "u must be real, got complex data"),
    ("npz-bool", _dfile("b.npz", _npz(u=lambda u, y: u > 0)), TypeError,
     "must be a real numeric array (integer or float dtype), got dtype bool"),
    ("npz-strings", _dfile("s.npz", _npz(u=np.array(["a", "b"]))), TypeError,
     "got string data"),
    ("npz-record-dtype", _dfile("s.npz", _npz(u=np.zeros(3, dtype=[("a", "f8")]))), TypeError,
     "must be a real numeric array"),
    ("npz-nan", _dfile("n.npz", _npz(y=lambda u, y: y * np.nan)), ValueError,
     "non-finite entries"),
    ("npz-inf", _dfile("n.npz", _npz(u=lambda u, y: u * np.inf)), ValueError,
     "non-finite entries"),
    ("npz-2d", _dfile("d.npz", _npz(u=lambda u, y: u[0], y=lambda u, y: y[0])), ValueError,
     "u and y must be 3-D arrays of equal shape"),
    ("npz-one-realisation", _dfile("r.npz", _npz(u=lambda u, y: u[:1], y=lambda u, y: y[:1])),
     ValueError, "a single realisation"),
    ("npz-not-periodic", _dfile("p.npz", _npz(u=lambda u, y: np.random.default_rng(1)
                                               .standard_normal(u.shape))), ValueError,
     "u is not periodic"),
    ("npz-u-zero", _dfile("z.npz", _npz(u=lambda u, y: 0 * u)), ValueError,
     "u is identically zero"),
    ("npz-y-constant", _dfile("c.npz", _npz(y=lambda u, y: 0 * y + 1)), ValueError,
     "y is constant"),
    ("npz-fs-negative", _dfile("f.npz", _npz(fs=-1.0)), ValueError,
     "fs must be a finite number > 0"),
    ("npz-fs-vector", _dfile("f.npz", _npz(fs=np.array([1.0, 2.0]))), ValueError,
     "fs must be a scalar"),
    ("npz-fs-bool", _dfile("f.npz", _npz(fs=True)), TypeError, "got a bool"),
    ("npz-fs-str", _dfile("f.npz", _npz(fs="100")), TypeError, "fs must be a real number"),
    ("npz-fs-missing", _dfile("f.npz", _npz(fs=None)), ValueError, "the sample rate is unknown"),
    ("npz-y-missing", _dfile("m.npz", _npz(y=None)), ValueError, "missing key 'y'"),
    ("npz-u_val-alone", _dfile("v.npz", _npz(u_val=lambda u, y: u[0])), ValueError,
     "u_val and y_val must be given together"),
    ("npz-period-mismatch", _dfile("v.npz", _npz(), period=8), ValueError,
     "period=8 does not match the file's N = 16"),
    # .mat
    ("mat-cell", _dfile("c.mat", _mat(u=np.array([[1, "a"]], dtype=object))), TypeError,
     "u has MATLAB class 'cell'"),
    ("mat-struct", _dfile("s.mat", _mat(u={"a": 1})), TypeError, "u has MATLAB class 'struct'"),
    ("mat-char-fs", _dfile("f.mat", _mat(fs="abc")), TypeError, "fs has MATLAB class 'char'"),
    ("mat-complex", _dfile("x.mat", _mat(u=lambda u, y: u + 1j)), TypeError,
     "u must be real, got complex data"),
    ("mat-random-bytes", _dfile("g.mat", lambda tmp, u, y: bytes(range(256)) * 4), ValueError,
     "is not a readable MATLAB .mat file"),
    ("mat-empty", _dfile("e.mat", lambda tmp, u, y: b""), ValueError,
     "is not a readable MATLAB .mat file"),
    ("mat-declared-size-cap", _dfile("v.mat", _mat(), max_bytes=1000), ValueError,
     "more than max_bytes = 1000"),
    ("mat-missing-y", _dfile("m.mat", lambda tmp, u, y: _mat_without_y(u)), ValueError,
     "missing variable 'y'"),
    # .csv
    ("csv-no-header", _dfile("a.csv", _csv("1,2\n3,4\n"), fs=10.0), ValueError,
     "missing column 'u'"),
    ("csv-text-values", _dfile("b.csv", _csv("u,y\na,b\n"), fs=10.0), ValueError,
     "cannot parse the CSV data"),
    ("csv-formula", _dfile("f.csv", _csv("u,y\n=cmd|' /C calc'!A0,1\n"), fs=10.0), ValueError,
     "cannot parse the CSV data"),
    ("csv-nan", _dfile("n.csv", _csv("u,y\n" + "nan,1\n" * 32), fs=10.0), ValueError,
     "non-finite entries"),
    ("csv-overflow", _dfile("o.csv", _csv("u,y\n" + "1e400,1\n" * 32), fs=10.0), ValueError,
     "non-finite entries"),
    ("csv-huge-integer", _dfile("h.csv", _csv("u,y\n" + "9" * 5000 + ",1\n"), fs=10.0),
     ValueError, "non-finite entries"),
    ("csv-no-fs", _dfile("e.csv", _csv("u,y\n1,2\n")), ValueError, "the sample rate is unknown"),
    ("csv-duplicate-column", _dfile("d.csv", _csv("u,u,y\n1,2,3\n"), fs=10.0), ValueError,
     "column 'u' appears twice"),
    ("csv-ragged", _dfile("r.csv", _csv("u,y\n1,2\n3\n"), fs=10.0), ValueError,
     "cannot parse the CSV data"),
    ("csv-binary", _dfile("x.csv", lambda tmp, u, y: b"u,y\n\xff\xfe\x00\x01\n", fs=10.0),
     ValueError, "is not a UTF-8 text file"),
    ("csv-empty", _dfile("e.csv", _csv(""), fs=10.0), ValueError, "missing column 'u'"),
    ("csv-header-only", _dfile("h.csv", _csv("u,y\n"), fs=10.0), ValueError,
     "no data rows after the header"),
    ("csv-role-unknown", _dfile("k.csv", _csv("u,y,role\n1,2,zzz\n"), fs=10.0), ValueError,
     "column 'role' must be 'est' or 'val'"),
    ("csv-realisation-fraction", _dfile("l.csv", _csv("u,y,realisation\n1,2,0.5\n"), fs=10.0),
     ValueError, "column 'realisation' must hold integer labels"),
    ("csv-t-nonuniform", _dfile("t.csv", _csv("u,y,t\n1,2,0\n1,2,1\n1,2,5\n")), ValueError,
     "t is not uniformly sampled"),
    ("csv-t-decreasing", _dfile("t.csv", _csv("u,y,t\n1,2,3\n1,2,2\n1,2,1\n")), ValueError,
     "t must increase within every realisation"),
    ("csv-fs-contradicts-t", _dfile("t.csv", _csv("u,y,t\n" + "".join(
        f"{v},{v},{i * 0.01}\n" for i, v in enumerate([1, 2] * 16))), fs=10.0), ValueError,
     "contradicts the time stamps t"),
    ("csv-no-period", _dfile("p.csv", _csv("u,y\n" + "".join(
        f"{np.sin(i ** 1.5)},{i}\n" for i in range(40))), fs=10.0), ValueError,
     "no period found in u"),
    ("csv-period-not-dividing", _dfile("p.csv", _csv(_PERIODIC_CSV), fs=10.0, period=10),
     ValueError, "is not a multiple of period=10"),
    # arguments
    ("fs-str", _dfile("a.csv", _csv("u,y\n1,2\n"), fs="10"), TypeError,
     "fs must be a real number"),
    ("fs-nan", _dfile("a.csv", _csv("u,y\n1,2\n"), fs=float("nan")), ValueError,
     "fs must be a finite number > 0"),
    ("fs-complex", _dfile("a.csv", _csv("u,y\n1,2\n"), fs=1j), TypeError, "got complex"),
    ("period-fraction", _dfile("a.csv", _csv("u,y\n1,2\n"), fs=10.0, period=2.5), TypeError,
     "period must be an integer number of samples"),
    ("period-small", _dfile("a.csv", _csv("u,y\n1,2\n"), fs=10.0, period=4), ValueError,
     "period must be >= 8 samples"),
    ("period-bool", _dfile("a.csv", _csv("u,y\n1,2\n"), fs=10.0, period=True), TypeError,
     "period must be an integer number of samples"),
    ("max_bytes-negative", _dfile("a.csv", _csv("u,y\n1,2\n"), max_bytes=-1), ValueError,
     "max_bytes must be >= 0"),
    ("max_bytes-fraction", _dfile("a.csv", _csv("u,y\n1,2\n"), max_bytes=1.5), TypeError,
     "max_bytes must be an integer number of bytes"),
    ("suffix-txt", _dfile("a.txt", _csv("u,y\n1,2\n"), fs=10.0), ValueError,
     "has the unsupported suffix '.txt'"),
    ("path-int", lambda tmp: load_data(5), TypeError, "path must be a str or os.PathLike"),
    # special files
    ("directory", _dspecial("dir"), ValueError, "is a directory, not a regular file"),
    ("fifo", _dspecial("fifo", "pipe.csv"), ValueError, "is a FIFO (named pipe)"),
    ("link-to-dev-zero", _dspecial("zero-link"), ValueError,
     "(a symbolic link to /dev/zero) is a character device"),
    ("dangling-link", _dspecial("dangling"), FileNotFoundError, "(a dangling symbolic link)"),
    ("missing", _dspecial(None), FileNotFoundError, "does not exist"),
]


DATA_SIZE_CASES = [
    ("fs-1e-300", _dfile("d.npz", _npz(fs=np.float64(1e-300))), ValueError,
     "fs must be in [1e-06, 1e+12] Hz (a model's sample time 1/fs must lie in [1e-12, 1e6] s)"),
    ("fs-1e308", _dfile("d.npz", _npz(fs=np.float64(1e308))), ValueError,
     "fs must be in [1e-06, 1e+12] Hz"),
    ("fs-argument-1e-300", _dfile("d.npz", _npz(fs=None), fs=1e-300), ValueError,
     "fs must be in [1e-06, 1e+12] Hz"),
    ("fs-csv-1e308", _dfile("d.csv", _csv(_PERIODIC_CSV), fs=1e308, period=4), ValueError,
     "fs must be in [1e-06, 1e+12] Hz"),
    ("y-times-1e150", _dfile("d.npz", _npz(y=lambda u, y: y * 1e150)), ValueError,
     "y has an entry of magnitude"),
    ("u-times-1e150", _dfile("d.npz", _npz(u=lambda u, y: u * 1e150)), ValueError,
     "u has an entry of magnitude"),
    ("y-1e31", _dfile("d.npz", _npz(y=lambda u, y: y + 1e31)), ValueError,
     "> 1e+30 (its powers in a model basis overflow float64)"),
    ("y_val-times-1e150", _dfile("d.npz", _npz(u_val=lambda u, y: u[0], y_val=lambda u, y:
                                               y[0] * 1e150)), ValueError,
     "y_val has an entry of magnitude"),
]


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(DATA_SIZE_CASES))
def test_data_file_sizes(case, call, exc, fragment, tmp_path):
    """Findings: ``identify --data`` with ``fs=1e-300`` wrote a model ``load_model`` refuses;
    ``fs=1e308`` raised a RuntimeError; ``y × 1e150`` an OverflowError."""
    _expect(call, exc, fragment, tmp_path)


def _mat_without_y(u):
    import scipy.io

    buf = io.BytesIO()
    scipy.io.savemat(buf, {"u": u, "fs": 100.0})
    return buf.getvalue()


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(DATA_CASES))
def test_data_file(case, call, exc, fragment, tmp_path):
    _expect(call, exc, fragment, tmp_path)
    assert not (tmp_path / "PWNED").exists()  # nothing was unpickled


def test_data_file_valid_formats_still_load(tmp_path):
    u, y = _experiment()
    d = load_data(save_npz(PeriodicData(u, y, 100.0), tmp_path / "v.npz"))
    assert (d.n_realisations, d.n_periods, d.n_points) == (_R, _P, _N)
    (tmp_path / "v.csv").write_text(_PERIODIC_CSV)
    assert load_data(tmp_path / "v.csv", fs=10.0).n_points == 16


# ========================================================================================
# policy: trained-policy zips (fblin-gym evaluate --agent sb3 --model …)
# ========================================================================================

needs_sb3 = pytest.mark.skipif(not HAS_SB3, reason="needs stable-baselines3 and torch")
_RUN = Path(__file__).resolve().parents[1] / "baselines" / "trained" / "ppo_duffing_s0"


def _policy_run(tmp: Path) -> Path:
    """A copy of a committed PPO run (config.json, vecnormalize.json, model.zip)."""
    run = tmp / "run"
    shutil.copytree(_RUN, run)
    return run


def _members(zip_path: Path) -> dict:
    with zipfile.ZipFile(zip_path) as zf:
        return {n: zf.read(n) for n in zf.namelist()}


def _write_zip(zip_path: Path, members: dict, compression=zipfile.ZIP_STORED) -> None:
    with zipfile.ZipFile(zip_path, "w", compression) as zf:
        for n, raw in members.items():
            zf.writestr(n, raw)


def _torch_bytes(obj) -> bytes:
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _serialized_payload(marker: Path) -> dict:
    payload = base64.b64encode(pickle.dumps(_Touch(marker))).decode()
    return {":type:": "<class 'type'>", ":serialized:": payload}


def _pcase(change):
    """A policy case: ``change(run, zip_path)`` damages the run, then the agent is built."""

    def run(tmp: Path):
        from fblin_gym.agents import make_agent

        r = _policy_run(tmp)
        change(r, r / "model.zip")
        return make_agent("sb3", ENV, 1, model=str(r / "model.zip"))

    return run


def _replace_member(name, raw_fn):
    def change(run, z):
        m = _members(z)
        m[name] = raw_fn(run, m)
        _write_zip(z, m)
    return change


def _zip_bytes(raw_fn):
    return lambda run, z: z.write_bytes(raw_fn(z))


def _edit_json(name, fn):
    def change(run, z):
        p = run / name
        d = json.loads(p.read_text())
        fn(d)
        p.write_text(json.dumps(d))
    return change


def _policy_cfg(cls="MlpPolicy", **kwargs):
    """config.json with an explicit ``policy`` entry (the committed runs rebuild it from
    their ``args``)."""
    return _edit_json("config.json", lambda d: d.__setitem__(
        "policy", {"class": cls, "policy_kwargs": {"net_arch": [64, 64], **kwargs}}))


def _policy_bomb(run, z):
    """policy.pth declared at 100 MiB (deflated zeros: 100 KiB on disk)."""
    m = _members(z)
    with zipfile.ZipFile(z, "w", zipfile.ZIP_DEFLATED) as zf:
        for n, raw in m.items():
            if n != "policy.pth":
                zf.writestr(n, raw)
        with zf.open("policy.pth", "w", force_zip64=True) as fh:
            block = bytes(1 << 20)
            for _ in range(100):
                fh.write(block)


def _foreign_weights() -> bytes:
    import torch

    return _torch_bytes({"mlp_extractor.policy_net.0.weight": torch.zeros(3, 3)})


def _nan_weights(run, m):
    import torch

    state = torch.load(io.BytesIO(m["policy.pth"]), weights_only=True)
    for v in state.values():
        v.fill_(float("nan"))
    return _torch_bytes(state)


POLICY_CASES = [
    ("pth-pickled-object", _replace_member("policy.pth", lambda run, m: _torch_bytes(
        {"w": _Touch(run / "PWNED")})), ValueError, "policy.pth is not a plain tensor state dict"),
    ("pth-raw-pickle", _replace_member("policy.pth", lambda run, m: pickle.dumps(
        _Touch(run / "PWNED"))), ValueError, "policy.pth is not a plain tensor state dict"),
    ("pth-random-bytes", _replace_member("policy.pth", lambda run, m: bytes(range(256)) * 8),
     ValueError, "policy.pth is not a plain tensor state dict"),
    ("pth-dict-of-strings", _replace_member("policy.pth", lambda run, m: _torch_bytes(
        {"w": "x"})), ValueError, "policy.pth must hold a dict of tensors"),
    ("pth-list", _replace_member("policy.pth", lambda run, m: _torch_bytes([1, 2])),
     ValueError, "policy.pth must hold a dict of tensors"),
    ("pth-foreign-architecture", _replace_member("policy.pth", lambda run, m: _foreign_weights()),
     ValueError, "the weights do not fit the PPO policy"),
    ("pth-zip-bomb", _policy_bomb, ValueError, "policy.pth is 104857600 bytes, more than"),
    ("zip-without-policy", lambda run, z: _write_zip(z, {"data": b"{}"}), ValueError,
     "has no policy.pth (not an SB3 model zip)"),
    ("not-a-zip", _zip_bytes(lambda z: b"PK\x03\x04" + bytes(range(256))), ValueError,
     "is not a valid zip"),
    ("empty-file", _zip_bytes(lambda z: b""), ValueError, "is not a valid zip"),
    ("truncated", _zip_bytes(lambda z: z.read_bytes()[:1000]), ValueError, "is not a valid zip"),
    ("pickle-as-zip", _zip_bytes(lambda z: pickle.dumps(_Touch(z.parent / "PWNED"))),
     ValueError, "is not a valid zip"),
    ("zip-is-a-link-to-dev-zero", lambda run, z: (z.unlink(), z.symlink_to("/dev/zero")),
     ValueError, "is a device"),
    ("config-format", _edit_json("config.json", lambda d: d.__setitem__("format", "x")),
     ValueError, "format 'x'"),
    ("config-algo", _edit_json("config.json", lambda d: d.__setitem__("algo", "os.system")),
     ValueError, "algo must be one of"),
    ("config-no-action", _edit_json("config.json", lambda d: d.pop("action")), ValueError,
     "lacks algo/action"),
    ("config-policy-class", _policy_cfg(cls="builtins.eval"), ValueError,
     "policy class must be 'MlpPolicy'"),
    ("config-policy-kwargs", _policy_cfg(activation_fn="os.system"), ValueError,
     "policy_kwargs may hold net_arch"),
    ("config-net_arch-huge-layer", _policy_cfg(net_arch=[10**9]), ValueError,
     "layer sizes in [1, 4096]"),
    ("config-net_arch-str", _policy_cfg(net_arch="64,64"), ValueError,
     "net_arch must be a list of 1 to 8 layer sizes"),
    ("config-not-json", lambda run, z: (run / "config.json").write_text("{"), ValueError,
     "not valid JSON"),
    ("config-link-to-dev-zero", lambda run, z: ((run / "config.json").unlink(),
                                                (run / "config.json").symlink_to("/dev/zero")),
     ValueError, "is a device"),
    ("config-missing", lambda run, z: (run / "config.json").unlink(), ValueError,
     "run configuration not found"),
    ("stats-negative-var", _edit_json("vecnormalize.json", lambda d: d.__setitem__(
        "var", [-1.0] * len(d["var"]))), ValueError, "var >= 0"),
    ("stats-wrong-length", _edit_json("vecnormalize.json", lambda d: (
        d.__setitem__("mean", d["mean"][:3]), d.__setitem__("var", d["var"][:3]))), ValueError,
     "was trained on observations of length 3"),
    ("stats-missing-field", _edit_json("vecnormalize.json", lambda d: d.pop("epsilon")),
     ValueError, "observation statistics need mean, var, clip_obs, epsilon"),
    ("stats-missing", lambda run, z: (run / "vecnormalize.json").unlink(), ValueError,
     "observation statistics not found"),
    ("config-deep-nesting", lambda run, z: (run / "config.json").write_text(
        "[" * 100_000 + "]" * 100_000), ValueError, "nested too deeply"),
    ("stats-clip_obs-str", _edit_json("vecnormalize.json", lambda d: d.__setitem__(
        "clip_obs", "abc")), ValueError, "clip_obs"),
    ("pth-nan-weights", _replace_member("policy.pth", _nan_weights), ValueError,
     "non-finite"),
    ("config-action-scale-inf", _edit_json("config.json", lambda d: d["action"].__setitem__(
        "scale", 1e309)), ValueError, "scale"),
]


def _cast_weights(dtype_name):
    def raw(run, m):
        import torch

        state = torch.load(io.BytesIO(m["policy.pth"]), weights_only=True)
        dtype = getattr(torch, dtype_name)
        return _torch_bytes({k: v.to(dtype) for k, v in state.items()})
    return raw


def _stats(key, value):
    return _edit_json("vecnormalize.json", lambda d: d.__setitem__(
        key, [value] * len(d[key]) if key in ("mean", "var") else value))


def _scale(value):
    return _edit_json("config.json", lambda d: d["action"].__setitem__("scale", value))


ARTEFACT_CASES = [
    # the action scale against the task's bound (Duffing-v0: u_max = 20 N)
    ("action-scale-1e9", _scale(1e9), ValueError,
     "action.scale = 1e+09 exceeds the action bound u_max = 20 of fblin_gym/Duffing-v0"),
    ("action-scale-50", _scale(50.0), ValueError, "action.scale = 50 exceeds the action bound"),
    ("action-scale-just-above", _scale(20.001), ValueError, "action.scale = 20.001 exceeds"),
    ("action-scale-negative", _scale(-0.1), ValueError, "action.scale must be > 0"),
    ("action-scale-str", _scale("0.1"), ValueError, "action.scale must be a real number"),
    # tensor dtypes: never cast
    ("pth-int64", _replace_member("policy.pth", _cast_weights("int64")), ValueError,
     "is torch.int64, the policy's is torch.float32"),
    ("pth-int32", _replace_member("policy.pth", _cast_weights("int32")), ValueError,
     "is torch.int32, the policy's is torch.float32"),
    ("pth-float64", _replace_member("policy.pth", _cast_weights("float64")), ValueError,
     "is torch.float64, the policy's is torch.float32"),
    ("pth-float16", _replace_member("policy.pth", _cast_weights("float16")), ValueError,
     "is torch.float16"),
    ("pth-bool", _replace_member("policy.pth", _cast_weights("bool")), ValueError,
     "is torch.bool"),
    # vecnormalize.json statistics
    ("stats-mean-1e300", _stats("mean", 1e300), ValueError,
     "vecnormalize.json: mean has an entry of magnitude 1e+300 > 1e+12"),
    ("stats-var-1e300", _stats("var", 1e300), ValueError,
     "vecnormalize.json: var has an entry of 1e+300 > 1e+24"),
    ("stats-epsilon-1e-300", _stats("epsilon", 1e-300), ValueError,
     "vecnormalize.json: epsilon must be in [1e-12, 1], got 1e-300"),
    ("stats-epsilon-10", _stats("epsilon", 10.0), ValueError, "epsilon must be in [1e-12, 1]"),
    ("stats-clip-1e300", _stats("clip_obs", 1e300), ValueError,
     "clip_obs must be in [0.01, 1e+06], got 1e+300"),
    ("stats-clip-1e-9", _stats("clip_obs", 1e-9), ValueError, "clip_obs must be in [0.01"),
    ("stats-count-negative", _stats("count", -5.0), ValueError,
     "count must be in [0, 1e+15], got -5"),
    ("stats-count-1e300", _stats("count", 1e300), ValueError, "count must be in [0, 1e+15]"),
    # network-size budget, before anything is built
    ("net_arch-4096x8", _policy_cfg(net_arch=[4096] * 8), ValueError,
     "gives networks of 117"),
    ("net_arch-4096x2", _policy_cfg(net_arch=[4096, 4096]), ValueError,
     "more than the budget of 4000000"),
    ("net_arch-2048x2", _policy_cfg(net_arch=[2048, 2048]), ValueError,
     "more than the budget"),
]


@needs_sb3
@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(ARTEFACT_CASES))
def test_policy_artefacts(case, call, exc, fragment, tmp_path):
    """Findings: ``action.scale`` 1e9 or 50 > u_max; int64 tensors silently cast (the policy
    then equals open loop); absurd ``vecnormalize.json`` values; ``net_arch [4096]*8`` ran
    for minutes.  Each is refused when the agent is built."""
    _expect(_pcase(call), exc, fragment, tmp_path)


@needs_sb3
@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(POLICY_CASES))
def test_policy_file(case, call, exc, fragment, tmp_path):
    _expect(_pcase(call), exc, fragment, tmp_path)
    assert not list(tmp_path.rglob("PWNED"))  # nothing was unpickled


@needs_sb3
def test_policy_zip_serialized_payload_never_runs(tmp_path):
    """Finding: a ``":serialized:"`` pickle in the zip's ``data`` ran on evaluate --agent sb3.

    The payload would create a marker file; the agent still loads from the weights and acts
    exactly like the clean one, through the API and through the CLI.
    """
    from fblin_gym.agents import make_agent

    run = _policy_run(tmp_path)
    obs = np.zeros((1, env_spec(ENV).obs_dim))
    u_ref, _ = make_agent("sb3", ENV, 1, model=str(run / "model.zip")).predict(obs)
    marker = tmp_path / "PWNED"
    m = _members(run / "model.zip")
    data = json.loads(m["data"])
    for key in ("policy_class", "observation_space", "action_space", "lr_schedule"):
        data[key] = _serialized_payload(marker)
    m["data"] = json.dumps(data).encode()
    _write_zip(run / "model.zip", m)
    u, _ = make_agent("sb3", ENV, 1, model=str(run / "model.zip")).predict(obs)
    np.testing.assert_array_equal(u, u_ref)
    assert not marker.exists()
    # the CLI builds the agent before it checks --out: /dev/null stops it right after
    rc = main(["evaluate", ENV, "--agent", "sb3", "--model", str(run / "model.zip"), "--quick",
               "--out", "/dev/null"])
    assert rc == 2 and not marker.exists()


@needs_sb3
def test_policy_zip_bomb_in_an_unread_member_is_harmless(tmp_path):
    """A 200 MiB (deflated: 200 KiB) ``data`` member is never read: the agent loads."""
    from fblin_gym.agents import make_agent

    run = _policy_run(tmp_path)
    m = _members(run / "model.zip")
    with zipfile.ZipFile(run / "model.zip", "w", zipfile.ZIP_DEFLATED) as zf:
        for n, raw in m.items():
            if n != "data":
                zf.writestr(n, raw)
        with zf.open("data", "w", force_zip64=True) as fh:
            for _ in range(200):
                fh.write(bytes(1 << 20))
    t0 = time.perf_counter()
    make_agent("sb3", ENV, 1, model=str(run / "model.zip"))
    assert time.perf_counter() - t0 < 10


@needs_sb3
def test_policy_config_with_a_huge_architecture_is_refused_before_building(tmp_path,
                                                                          monkeypatch):
    """64 layers of 4096 units (≈ 1 billion parameters, 4 GiB) pass today's check."""
    import stable_baselines3.ppo

    def refuse(*args, **kwargs):
        raise AssertionError(f"built a policy of net_arch {kwargs.get('net_arch')}")

    monkeypatch.setattr(stable_baselines3.ppo, "MlpPolicy", refuse)
    call = _pcase(_policy_cfg(net_arch=[4096] * 64))
    _expect(call, ValueError, "net_arch", tmp_path)


# ========================================================================================
# records: result records and the leaderboard pages rendered from them
# ========================================================================================

EVIL = ("x|y</td><script>alert(1)</script>\n# INJECTED HEADING\n| a | b |\n"
        "[link](javascript:alert(1))`")


def _record(**kw) -> dict:
    """A complete synthetic version-2 leaderboard record."""
    rec = {"format": "fblin_gym.result", "version": 2, "env_id": ENV,
           "agent": {"name": "agent-x", "config": {}, "model": None, "label": "lab",
                     "group": None},
           "protocol": {"name": "thesis", "n_realisations": 10, "n_periods": 5,
                        "n_transient": 1, "seed": 0, "band": [0.0, 14.0], "n_points": None},
           "env_overrides": {},
           "summary": {"scoring": {"band": [0.0, 14.0], "d_tot": -50.0, "d_odd": -49.0,
                                   "d_even": -51.0, "dnr_tot": 3.0, "suppression_tot": 27.0,
                                   "suppression_tot_dbmean": 30.0,
                                   "linear_dynamics_deviation_db": 0.5}},
           "summary_periods": 5,
           "metrics": {"linear_tracking_error_pct": 1.5, "effort_rms_ratio": 1.01,
                       "agent_us_per_step": 12.0, "u_max_abs": 0.4, "output_rms_m": 3e-4,
                       "clipped_pct": 0.0, "terminated": False, "terminated_at_step": None,
                       "terminated_rows": []},
           "training": None,
           "provenance": {"git_commit": "0123456789abcdef", "git_dirty": False,
                          "date": "2026-01-02T03:04:05+00:00", "versions": {"numpy": "2"},
                          "command": ["fblin-gym", "leaderboard", "--rerun"],
                          "python": "3.11.7", "machine": {"platform": "Linux", "cpu_count": 2}},
           "quick_check": {"protocol": {"name": "quick", "n_realisations": 3, "n_periods": 3,
                                        "seed": 0, "band": [0.0, 14.0]}, "values": {}},
           "wall_seconds": 1.0}
    rec.update(kw)
    return rec


def _put(path, value):
    """Set a dotted path of a record (creating objects on the way)."""

    def mut(rec):
        node = rec
        *parents, leaf = path.split(".")
        for p in parents:
            if not isinstance(node.get(p), dict):
                node[p] = {}
            node = node[p]
        node[leaf] = value
        if path.startswith("training."):
            node.setdefault("seed", 0)
        if path == "metrics.terminated_at_step":
            rec["metrics"]["terminated"] = True
    return mut


def _cells(line: str) -> int:
    return len(re.split(r"(?<!\\)\|", line.strip().strip("|")))


def _assert_page_safe(pages: dict) -> None:
    """No raw script, no injected heading or table row, every table row whole, safe names."""
    for name, text in pages.items():
        assert re.fullmatch(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*\.md", name), name
        low = text.lower()
        assert "<script" not in low and "</td>" not in low, name
        assert not re.search(r"^\s*#+\s*INJECTED", text, re.M), name
        assert not re.search(r"^\s*\|\s*a\s*\|\s*b\s*\|", text, re.M), name
        assert not re.search(r"(?<!\\)\]\(javascript:", text), name  # no live link
        lines = text.splitlines()
        for i, line in enumerate(lines):
            if re.fullmatch(r"\|(-+:?\|)+", line):  # a table: header, rule, rows
                n = _cells(lines[i - 1])
                for row in lines[i + 1:]:
                    if not row.startswith("|"):
                        break
                    assert _cells(row) == n, (name, row)


_CODE_SPAN = ("leaderboard.py: _code() puts record text raw into a Markdown code span: a '|' "
              "still splits a table cell (GFM) and '<script' stays in the page; emit "
              "'<code>' + _esc(text) + '</code>' (HTML-escaped, pipes escaped) instead")

PAGE_CASES = [
    ("agent.label", _put("agent.label", EVIL), None, "&lt;script&gt;"),
    ("agent.group", _put("agent.group", EVIL), None, "&lt;script&gt;"),
    ("agent.config-key-and-value", _put("agent.config", {EVIL: EVIL}), None, "&lt;script&gt;"),
    ("agent.model_sha256", lambda r: r["agent"].update(model="m.json", model_sha256=EVIL), None,
     "(sha256 x\\|y&lt;/td&gt;"),
    ("env_overrides", _put("env_overrides", {EVIL: EVIL}), None, "&lt;script&gt;"),
    ("env_overrides-plant-name", _put("env_overrides", {"plant": {"name": EVIL}}), None,
     "plant=x\\|y&lt;/td&gt;"),
    ("env_id", _put("env_id", "fblin_gym/<script>alert(1)</script>\n# INJECTED HEADING"), None,
     "&lt;script&gt;"),
    ("provenance.git_commit", _put("provenance.git_commit", EVIL), None, "x\\|y&lt;/t"),
    ("provenance.date", _put("provenance.date", EVIL), None, "x\\|y&lt;/td"),
    ("provenance.python", _put("provenance.python", EVIL), None, "python x\\|y&lt;/td&gt;"),
    ("provenance.versions-key", _put("provenance.versions", {EVIL: "1"}), None, "&lt;script&gt;"),
    ("provenance.versions-value", _put("provenance.versions", {"numpy": EVIL}), None,
     "numpy x\\|y&lt;/td&gt;"),
    ("provenance.machine", _put("provenance.machine", {"platform": EVIL, "cpu_count": 2}),
     None, "&lt;script&gt;"),
    ("training.algo", _put("training.algo", EVIL), None, "&lt;script&gt;"),
    ("protocol.name", _put("protocol.name", EVIL), None, "&lt;script&gt;"),
    ("agent.name", _put("agent.name", EVIL), None, "&lt;script&gt;"),
    ("agent.resolved_config.agent", _put("agent.resolved_config", {"agent": EVIL}), None,
           "&lt;script&gt;"),
    ("agent.model", _put("agent.model", EVIL), None, "&lt;script&gt;"),
    ("reproduce.command", _put("reproduce", {"command": EVIL}), None, "&lt;script&gt;"),
    ("provenance.command", _put("provenance.command", ["fblin-gym", EVIL]), None,
           "&lt;script&gt;"),
]


@pytest.mark.parametrize(("case", "mutate", "exc", "fragment"), _params(PAGE_CASES))
def test_pages_escape_record_fields(case, mutate, exc, fragment):
    """Finding: agent labels with ``</td><script>`` or a newline rendered as HTML or a real
    heading.  Every record field is escaped; the escaped text is on the page."""
    rec = _record()
    mutate(rec)
    assert exc is None
    pages = render({"evil.json": rec})
    _assert_page_safe(pages)
    assert any(fragment in text for text in pages.values()), fragment


FILE_NAME_CASES = [
    ("plain", "plain.json", None, "<code>plain.json</code>"),
    ("pipe", "a|b.json", None, "(results/a%7Cb.json)"),
    ("newline", "a\n# INJECTED HEADING.json", None, "(results/a%0A%23%20INJECTED"),
    ("script", "x<script>alert(1)</script>.json", None, "&lt;script&gt;"),
    ("backticks", "``` <script>.json", None, "&lt;script&gt;"),
]


@pytest.mark.parametrize(("case", "fname", "exc", "fragment"), _params(FILE_NAME_CASES))
def test_pages_escape_record_file_names(case, fname, exc, fragment):
    assert exc is None
    pages = render({fname: _record()})
    _assert_page_safe(pages)
    assert fragment in pages["Duffing-v0.md"]


PAGE_NAME_CASES = [
    # a registered fblin_gym task: its own name; any other id: task-<slug>-<hash>
    ("builtin", "fblin_gym/Duffing-v0", None, "Duffing-v0.md"),
    ("builtin-beam", BEAM, None, "Beam-v0.md"),
    ("module-form", "mypkg.envs:user/My Plant<1>-v0", None, "task-mypkg.envs_user_My_Plant_1_-v0-"),
    ("module-form-of-a-builtin", "fblin_gym.envs:fblin_gym/Beam-v0", None,
     "task-fblin_gym.envs_fblin_gym_Beam-v0-"),
    ("traversal", "user/../../etc-v0", None, "task-user_.._.._etc-v0-"),
    ("dotdot", "user/..", None, "task-user-"),
    ("hidden", "user/.bashrc", None, "task-user_.bashrc-"),
    ("script", "fblin_gym/<script>alert(1)</script>", None, "task-fblin_gym__script_alert_1___"),
    ("newline", "a/b\n# x", None, "task-a_b___x-"),
    ("unicode", "user/Düffing-v0", None, "task-user_D_ffing-v0-"),
    ("very-long", "user/" + "x" * 500, None, "task-user_" + "x" * 75 + "-"),
    ("backslash", "user\\..\\evil", None, "task-user_.._evil-"),
    # names of the other pages of the folder, and other tasks' pages
    ("overview", "fblin_gym/README", None, "task-fblin_gym_README-"),
    ("overview-lower-case", "fblin_gym/readme", None, "task-fblin_gym_readme-"),
    ("overview-bare", "README", None, "task-README-"),
    ("overview-with-suffix", "x/README.md", None, "task-x_README.md-"),
    ("suite", "fblin_gym/suite", None, "task-fblin_gym_suite-"),
    ("studies", "fblin_gym/studies", None, "task-fblin_gym_studies-"),
    ("other-namespace-of-a-builtin", "other/Beam-v0", None, "task-other_Beam-v0-"),
    ("no-namespace-of-a-builtin", "Beam-v0", None, "task-Beam-v0-"),
    ("unregistered-fblin_gym", "fblin_gym/Nope-v0", None, "task-fblin_gym_Nope-v0-"),
    ("builtin-wrong-case", "fblin_gym/beam-v0", None, "task-fblin_gym_beam-v0-"),
    ("prefix-lookalike", "x/task-Beam-v0", None, "task-x_task-Beam-v0-"),
    ("empty", "", None, "task-env-"),
    ("nul", "a\x00b", None, "task-a_b-"),
]


@pytest.mark.parametrize(("case", "env_id", "exc", "fragment"), _params(PAGE_NAME_CASES))
def test_page_names_are_sanitised(case, env_id, exc, fragment):
    """Finding: ``fblin_gym/README``, ``other/Beam-v0`` and ``fblin_gym/studies`` named the
    overview, the real Beam-v0 page and studies.md.  Only a registered fblin_gym task keeps
    its name; any other id gets a prefixed slug with a hash of the whole id."""
    assert exc is None
    name = page_name(env_id)
    assert re.fullmatch(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*\.md", name), name
    if fragment.endswith(".md"):
        assert name == fragment
    else:
        digest = hashlib.sha256(env_id.encode()).hexdigest()[:10]
        assert name.startswith(fragment) and name.endswith(f"-{digest}.md"), name
        assert name.casefold() not in {"readme.md", "suite.md", "studies.md"}


def test_no_record_overwrites_another_page(tmp_path):
    """Hostile ids beside real records: every page keeps its content, none is shared."""
    hostile = ["fblin_gym/README", "other/Beam-v0", "fblin_gym/studies", "fblin_gym/suite",
               "Beam-v0", "user/a b", "user/a_b", "user/a:b"]
    recs = {"real.json": _record(env_id=BEAM, agent={**_record()["agent"], "label": "real"})}
    recs |= {f"h{i}.json": _record(env_id=e, agent={**_record()["agent"], "label": f"h{i}"})
             for i, e in enumerate(hostile)}
    pages = render(recs)
    assert len(pages) == 2 + 1 + len(hostile)  # overview, suite, Beam-v0, one per id
    assert pages["README.md"].startswith("# ")
    assert "[real](Beam-v0.md#real-thesis)" in pages["README.md"]
    beam = pages["Beam-v0.md"]
    assert "real" in beam and not any(f"[h{i}]" in beam for i in range(len(hostile)))
    written = write_pages(pages, tmp_path)
    assert {p.name for p in written} == set(pages)
    assert not (tmp_path / "studies.md").exists()


def test_page_file_names_decided_by_env_id_stay_inside_the_folder(tmp_path):
    pages = render({"a.json": _record(env_id="fblin_gym/<script>../../x")})
    _assert_page_safe(pages)
    written = write_pages(pages, tmp_path / "lb")
    assert all(p.parent == tmp_path / "lb" for p in written)
    _expect(write_pages, ValueError, "must be a plain file name", {"../x.md": "x"}, tmp_path)
    _expect(write_pages, ValueError, "must be a plain file name", {".hidden.md": "x"}, tmp_path)


_VALIDATE_TYPES = ("leaderboard.py: validate_record must check the types of the fields the "
                   "pages format (protocol.n_realisations/n_periods/seed integers, "
                   "protocol.band two numbers, wall_seconds a number) and name the field; "
                   "today render() fails with Python's own message")

RECORD_CASES = [
    ("not-an-object", lambda r: [r], ValueError, "a result record must be a JSON object"),
    ("format", lambda r: {**r, "format": "x"}, ValueError, "expected format 'fblin_gym.result'"),
    ("version-1", lambda r: {**r, "version": 1}, ValueError, "unsupported record version 1"),
    ("missing-d_tot", lambda r: (r["summary"]["scoring"].pop("d_tot"), r)[1], ValueError,
     "missing required field(s) ['summary.scoring.d_tot']"),
    ("missing-agent", lambda r: {**r, "agent": "x"}, ValueError,
     "missing required field(s) ['agent.name', 'agent.config'"),
    ("d_tot-str", lambda r: (r["summary"]["scoring"].__setitem__("d_tot", "-99"), r)[1],
     ValueError, "summary.scoring.d_tot must be a finite number, got '-99'"),
    ("d_tot-nan", lambda r: (r["summary"]["scoring"].__setitem__("d_tot", math.nan), r)[1],
     ValueError, "summary.scoring.d_tot must be a finite number, got nan"),
    ("d_tot-bool", lambda r: (r["summary"]["scoring"].__setitem__("d_tot", True), r)[1],
     ValueError, "summary.scoring.d_tot must be a finite number, got True"),
    ("ldd-inf", lambda r: (r["summary"]["scoring"].__setitem__(
        "linear_dynamics_deviation_db", -math.inf), r)[1], ValueError,
     "linear_dynamics_deviation_db must be a finite number"),
    ("env_id-int", lambda r: {**r, "env_id": 5}, ValueError, "env_id must be a string"),
    ("protocol-seed-null", lambda r: (r["protocol"].__setitem__("seed", None), r)[1],
     ValueError, "missing required field(s) ['protocol.seed']"),
    ("protocol-band-str", lambda r: (r["protocol"].__setitem__("band", "ab"), r)[1],
           ValueError, "protocol.band"),
    ("protocol-R-str", lambda r: (r["protocol"].__setitem__("n_realisations",
                                                                  "<script>"), r)[1],
           ValueError, "protocol.n_realisations"),
    ("wall_seconds-str", lambda r: {**r, "wall_seconds": "x"}, ValueError, "wall_seconds"),
]


@pytest.mark.parametrize(("case", "change", "exc", "fragment"), _params(RECORD_CASES))
def test_record_validation(case, change, exc, fragment):
    rec = change(_record())
    _expect(lambda: (validate_record(rec, "r.json"), render({"r.json": rec})), exc, fragment)


def _chg(path, value):
    """Set a dotted path of a record, nothing else (``[i]`` indexes a list)."""

    def mut(rec):
        node = rec
        *parents, leaf = path.split(".")
        for p in parents:
            node = node[int(p)] if isinstance(node, list) else node.setdefault(p, {})
        node[int(leaf) if isinstance(node, list) else leaf] = copy.deepcopy(value)
    return mut


def _all(*muts):
    def mut(rec):
        for m in muts:
            m(rec)
    return mut


def _deep(n):
    v = 1
    for _ in range(n):
        v = [v]
    return v


_SC = "summary.scoring."
_POWERS = _all(_chg(_SC + "p_exc", 1e-9), _chg(_SC + "p_det", 1e-14), _chg(_SC + "d_tot", -50.0))
_TRAIN = _chg("training", {"algo": "ppo", "seed": 0, "total_timesteps": 1000})

# every class of forged or nonsense figure, refused before rendering with the field named
FORGED_CASES = [
    # the ranking flag: a deviation is a largest |dB|, never negative
    ("ldd-minus-1e308", _chg(_SC + "linear_dynamics_deviation_db", -1e308), ValueError,
     "summary.scoring.linear_dynamics_deviation_db: input should be greater than or equal to 0"),
    ("ldd-negative", _chg(_SC + "linear_dynamics_deviation_db", -0.1), ValueError,
     "linear_dynamics_deviation_db: input should be greater than or equal to 0"),
    ("ldd-huge", _chg(_SC + "linear_dynamics_deviation_db", 1e300), ValueError,
     "linear_dynamics_deviation_db: input should be less than or equal to 3100"),
    ("ldd-str", _chg(_SC + "linear_dynamics_deviation_db", "0.1"), ValueError,
     "linear_dynamics_deviation_db must be a finite number, got '0.1'"),
    ("ldd-extended-negative", _chg("summary.extended", {"band": [0.0, 50.0],
                                                        "linear_dynamics_deviation_db": -5.0}),
     ValueError, "summary.extended.linear_dynamics_deviation_db: input should be greater"),
    # dB figures
    ("d_tot-minus-1e308", _chg(_SC + "d_tot", -1e308), ValueError,
     "summary.scoring.d_tot: input should be greater than or equal to -3100"),
    ("d_tot-plus-1e308", _chg(_SC + "d_tot", 1e308), ValueError,
     "summary.scoring.d_tot: input should be less than or equal to 3100"),
    ("d_odd-nan", _chg(_SC + "d_odd", math.nan), ValueError,
     "summary.scoring.d_odd must be a finite number, got nan"),
    ("d_odd-inf", _chg(_SC + "d_odd", math.inf), ValueError,
     "summary.scoring.d_odd must be a finite number, got inf"),
    ("d_odd-str-1e999", _chg(_SC + "d_odd", "1e999"), ValueError,
     "summary.scoring.d_odd: input should be a valid number, got '1e999'"),
    ("d_odd-str-abc", _chg(_SC + "d_odd", "abc"), ValueError,
     "summary.scoring.d_odd: input should be a valid number, got 'abc'"),
    ("d_even-bool", _chg(_SC + "d_even", True), ValueError,
     "summary.scoring.d_even: input should be a valid number, got True"),
    ("d_even-list", _chg(_SC + "d_even", [1.0]), ValueError,
     "summary.scoring.d_even: input should be a valid number"),
    ("dnr_tot-huge", _chg(_SC + "dnr_tot", 1e30), ValueError,
     "summary.scoring.dnr_tot: input should be less than or equal to 3100"),
    ("suppression-huge", _chg(_SC + "suppression_tot", -1e9), ValueError,
     "summary.scoring.suppression_tot: input should be greater than or equal to -3100"),
    ("open-loop-d_tot-nan", _chg(_SC + "open_loop", {"band": [0.0, 14.0], "d_tot": math.nan}),
     ValueError, "summary.scoring.open_loop.d_tot must be a finite number"),
    ("other-band-d_tot-str", _chg("summary.extended", {"band": [0.0, 50.0], "d_tot": "1e999"}),
     ValueError, "summary.extended.d_tot: input should be a valid number"),
    ("other-band-not-a-block", _chg("summary.extended", 5), ValueError,
     "summary.extended: input should be a valid dictionary or instance of BandSummary"),
    ("power-negative", _chg(_SC + "p_exc", -1e-9), ValueError,
     "summary.scoring.p_exc: input should be greater than or equal to 0"),
    ("count-negative", _chg(_SC + "n_excited", -3), ValueError,
     "summary.scoring.n_excited: input should be greater than or equal to 0"),
    ("count-fraction", _chg(_SC + "n_excited", 2.5), ValueError,
     "summary.scoring.n_excited: input should be a valid integer, got 2.5"),
    ("score_std-negative", _chg(_SC + "score_std", -1.0), ValueError,
     "summary.scoring.score_std: input should be greater than or equal to 0"),
    # figures recomputed from the raw figures of the same block
    ("d_tot-not-its-powers", _all(_POWERS, _chg(_SC + "d_tot", -90.0)), ValueError,
     "summary.scoring.d_tot = -90.0 differs from 10 log10(p_det/p_exc) = -50"),
    ("d_odd-not-its-powers", _all(_POWERS, _chg(_SC + "p_odd", 1e-14)), ValueError,
     "summary.scoring.d_odd = -49.0 differs from 10 log10(p_odd/p_exc)"),
    ("open-loop-d_tot-not-its-powers",
     _chg(_SC + "open_loop", {"band": [0.0, 14.0], "d_tot": -10.0, "p_det": 1e-12,
                              "p_exc": 1e-9}), ValueError,
     "summary.scoring.open_loop.d_tot = -10.0 differs from 10 log10(p_det/p_exc)"),
    ("scoring-band-not-the-protocol-band", _chg(_SC + "band", [0.0, 50.0]), ValueError,
     "summary.scoring.band [0.0, 50.0] differs from protocol.band [0.0, 14.0]"),
    ("not-terminated-but-a-step", _chg("metrics.terminated_at_step", 5), ValueError,
     "metrics.terminated is False but metrics.terminated_at_step is 5"),
    ("not-terminated-but-rows", _chg("metrics.terminated_rows", [0]), ValueError,
     "metrics.terminated is False but"),
    ("terminated-without-a-step", _chg("metrics.terminated", True), ValueError,
     "metrics.terminated is True but metrics.terminated_at_step is None"),
    ("summary_periods-above-P", _chg("summary_periods", 99), ValueError,
     "summary_periods = 99 exceeds protocol.n_periods = 5"),
    # protocol
    ("seed-minus-1", _chg("protocol.seed", -1), ValueError,
     "protocol.seed: input should be greater than or equal to 0, got -1"),
    ("seed-huge", _chg("protocol.seed", 2**70), ValueError, "protocol.seed: input should be less"),
    ("seed-float", _chg("protocol.seed", 1.0), ValueError,
     "protocol.seed must be an integer, got 1.0"),
    ("band-reversed", _chg("protocol.band", [14.0, 0.0]), ValueError,
     "protocol.band: a band must satisfy 0 <= low < high, got [14.0, 0.0]"),
    ("band-empty-interval", _chg("protocol.band", [5.0, 5.0]), ValueError,
     "protocol.band: a band must satisfy 0 <= low < high"),
    ("band-negative", _chg("protocol.band", [-1.0, 14.0]), ValueError,
     "a band must satisfy 0 <= low < high, got [-1.0, 14.0]"),
    ("band-three", _chg("protocol.band", [0.0, 14.0, 20.0]), ValueError,
     "protocol.band must be two numbers"),
    ("extended-band-reversed", _chg("protocol.extended_band", [50.0, 0.0]), ValueError,
     "protocol.extended_band: a band must satisfy 0 <= low < high"),
    ("R-1e30-float", _chg("protocol.n_realisations", 1e30), ValueError,
     "protocol.n_realisations must be an integer, got 1e+30"),
    ("R-10-to-the-30", _chg("protocol.n_realisations", 10**30), ValueError,
     "protocol.n_realisations: input should be less than or equal to 1000000"),
    ("R-zero", _chg("protocol.n_realisations", 0), ValueError,
     "protocol.n_realisations: input should be greater than or equal to 1"),
    ("P-negative", _chg("protocol.n_periods", -5), ValueError,
     "protocol.n_periods: input should be greater than or equal to 1"),
    ("n_transient-negative", _chg("protocol.n_transient", -1), ValueError,
     "protocol.n_transient: input should be greater than or equal to 0"),
    ("n_points-str", _chg("protocol.n_points", EVIL), ValueError,
     "protocol.n_points: input should be a valid integer, got 'x|y</td>"),
    ("rms-zero", _chg("protocol.rms", 0.0), ValueError,
     "protocol.rms: input should be greater than 0"),
    ("quick-check-protocol-seed", _chg("quick_check.protocol.seed", -1), ValueError,
     "quick_check.protocol.seed: input should be greater than or equal to 0"),
    ("quick-check-value-str", _chg("quick_check.values", {"summary.scoring.d_tot": "x"}),
     ValueError, "quick_check.values.summary.scoring.d_tot: input should be a valid number"),
    # times and signal metrics
    ("wall_seconds-negative", _chg("wall_seconds", -1.0), ValueError,
     "wall_seconds: input should be greater than or equal to 0, got -1.0"),
    ("wall_seconds-inf", _chg("wall_seconds", math.inf), ValueError,
     "wall_seconds must be a finite number, got inf"),
    ("us-per-step-negative", _chg("metrics.agent_us_per_step", -12.0), ValueError,
     "metrics.agent_us_per_step: input should be greater than or equal to 0"),
    ("rollout-seconds-negative", _chg("metrics.rollout_seconds", -1.0), ValueError,
     "metrics.rollout_seconds: input should be greater than or equal to 0"),
    ("clipped-above-100", _chg("metrics.clipped_pct", 150.0), ValueError,
     "metrics.clipped_pct: input should be less than or equal to 100"),
    ("clipped-negative", _chg("metrics.clipped_pct", -1.0), ValueError,
     "metrics.clipped_pct: input should be greater than or equal to 0"),
    ("effort-negative", _chg("metrics.effort_rms_ratio", -1.0), ValueError,
     "metrics.effort_rms_ratio: input should be greater than or equal to 0"),
    ("effort-str", _chg("metrics.effort_rms_ratio", "1"), ValueError,
     "metrics.effort_rms_ratio: input should be a valid number, got '1'"),
    ("tracking-negative", _chg("metrics.linear_tracking_error_pct", -1.0), ValueError,
     "metrics.linear_tracking_error_pct: input should be greater than or equal to 0"),
    ("u_max_abs-nan", _chg("metrics.u_max_abs", math.nan), ValueError,
     "metrics.u_max_abs must be a finite number, got nan"),
    ("terminated-str", _chg("metrics.terminated", "false"), ValueError,
     "metrics.terminated: input should be a valid boolean, got 'false'"),
    ("terminated-int", _chg("metrics.terminated", 0), ValueError,
     "metrics.terminated: input should be a valid boolean, got 0"),
    ("terminated-at-step-str", _all(_chg("metrics.terminated", True),
                                    _chg("metrics.terminated_at_step", EVIL)), ValueError,
     "metrics.terminated_at_step: input should be a valid integer"),
    ("terminated-rows-negative", _all(_chg("metrics.terminated", True),
                                      _chg("metrics.terminated_at_step", 3),
                                      _chg("metrics.terminated_rows", [-1])), ValueError,
     "metrics.terminated_rows[0]: input should be greater than or equal to 0"),
    ("sine-frequency-zero", _chg("sine", {"amplitude": 0.1, "frequency": 0.0, "seconds": 10.0,
                                          "tracking_error_pct": 1.0}), ValueError,
     "sine.frequency: input should be greater than 0"),
    # training
    ("training-seed-minus-1", _all(_TRAIN, _chg("training.seed", -1)), ValueError,
     "training.seed: input should be greater than or equal to 0, got -1"),
    ("training-seed-str", _all(_TRAIN, _chg("training.seed", "3")), ValueError,
     "training.seed: input should be a valid integer, got '3'"),
    ("training-seed-script", _all(_TRAIN, _chg("training.seed", EVIL)), ValueError,
     "training.seed: input should be a valid integer"),
    ("training-seed-fraction", _all(_TRAIN, _chg("training.seed", 1.5)), ValueError,
     "training.seed: input should be a valid integer, got 1.5"),
    ("training-steps-str", _all(_TRAIN, _chg("training.total_timesteps", EVIL)), ValueError,
     "training.total_timesteps: input should be a valid integer"),
    ("training-steps-negative", _all(_TRAIN, _chg("training.total_timesteps", -10)), ValueError,
     "training.total_timesteps: input should be greater than or equal to 0"),
    ("training-seconds-negative", _all(_TRAIN, _chg("training.train_seconds", -60.0)),
     ValueError, "training.train_seconds: input should be greater than or equal to 0"),
    ("training-not-an-object", _chg("training", "ppo"), ValueError,
     "training: input should be a valid dictionary or instance of Training"),
    # types of the text fields and the open blocks
    ("agent-name-int", _chg("agent.name", 5), ValueError,
     "agent.name: input should be a valid string, got 5"),
    ("agent-label-list", _chg("agent.label", ["a"]), ValueError,
     "agent.label: input should be a valid string"),
    ("agent-config-list", _chg("agent.config", [1]), ValueError,
     "agent.config: input should be a valid dictionary"),
    ("agent-config-nan", _chg("agent.config", {"k": math.nan}), ValueError,
     "agent.config.k must be a finite number, got nan"),
    ("agent-config-deep", _chg("agent.config", {"k": _deep(100)}), ValueError,
     "nested more than 64 levels deep"),
    ("env-overrides-inf", _chg("env_overrides", {"noise_std": math.inf}), ValueError,
     "env_overrides.noise_std must be a finite number, got inf"),
    ("provenance-command-str", _chg("provenance.command", "fblin-gym evaluate"), ValueError,
     "provenance.command: input should be a valid list"),
    ("provenance-versions-int", _chg("provenance.versions", {"numpy": 2}), ValueError,
     "provenance.versions.numpy: input should be a valid string, got 2"),
    ("provenance-cpu-count-zero", _chg("provenance.machine", {"platform": "x", "cpu_count": 0}),
     ValueError, "provenance.machine.cpu_count: input should be greater than or equal to 1"),
    ("provenance-python-missing", lambda r: r["provenance"].pop("python"), ValueError,
     "provenance.python is missing"),
    ("unknown-top-level-key", _chg("ranked", True), ValueError,
     "ranked: extra inputs are not permitted, got True"),
    ("kind-unknown", _chg("kind", "evaluation"), ValueError,
     "kind: input should be 'robustness', got 'evaluation'"),
]


@pytest.mark.parametrize(("case", "mutate", "exc", "fragment"), _params(FORGED_CASES))
def test_forged_records_are_refused_before_rendering(case, mutate, exc, fragment, tmp_path):
    """Finding: ``linear_dynamics_deviation_db = -1e308`` cleared the ranking flag; NaN,
    ``"1e999"``, negative wall times, ``seed=-1``, a ``[14, 0]`` band, ``n_realisations=1e30``
    were printed as given.  Each is refused in one line naming the field, by
    ``validate_record`` and by ``render``; read from a file, by ``load_records``; no page is
    written."""
    rec = _record()
    mutate(rec)
    err = _expect(validate_record, exc, fragment, rec, "r.json")
    assert "\n" not in str(err) and str(err).startswith("r.json: ")
    _expect(render, exc, fragment, {"r.json": rec})
    folder = tmp_path / "results"
    folder.mkdir()
    try:
        text = json.dumps(rec)  # NaN/inf are written as JSON's NaN/Infinity
    except (TypeError, ValueError):
        return
    (folder / "r.json").write_text(text)
    _expect(load_records, exc, fragment, folder)


def _rfile(content, name="r.json"):
    """A results-folder case: the folder holds one hostile file; ``load_records`` reads it."""

    def run(tmp: Path):
        folder = tmp / "results"
        folder.mkdir()
        p = folder / name
        if content == "dir":
            p.mkdir()
        elif content == "fifo":
            os.mkfifo(p)
        elif content == "zero-link":
            p.symlink_to("/dev/zero")
        elif content == "sparse-huge":
            with open(p, "wb") as fh:
                fh.truncate(65 * 1024 * 1024)
        elif isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content, encoding="utf-8")
        return load_records(folder)

    return run


RECORD_FILE_CASES = [
    ("not-json", _rfile("{not json"), ValueError, "not valid JSON"),
    ("deep-nesting", _rfile("[" * 100_000 + "]" * 100_000), ValueError, "nested too deeply"),
    ("duplicate-key", _rfile(json.dumps(_record())[:-1] + ', "env_id": "fblin_gym/Beam-v0"}'),
     ValueError, "duplicate key 'env_id'"),
    ("latin-1", _rfile('{"x": "Düffing"}'.encode("latin-1")), ValueError,
     "not a UTF-8 text file"),
    ("foreign-format", _rfile(json.dumps({"format": "x"})), ValueError,
     "expected a 'fblin_gym.result' file"),
    ("incomplete", _rfile(json.dumps({"format": "fblin_gym.result", "version": 2})), ValueError,
     "missing required field(s)"),
    ("directory", _rfile("dir"), ValueError, "is a directory; a regular file is needed"),
    ("fifo", _rfile("fifo"), ValueError, "is a FIFO; a regular file is needed"),
    ("link-to-dev-zero", _rfile("zero-link"), ValueError, "is a device"),
    ("over-the-size-cap", _rfile("sparse-huge"), ValueError, "more than the limit of"),
    ("no-folder", lambda tmp: load_records(tmp / "nope"), ValueError, "does not exist"),
]


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(RECORD_FILE_CASES))
def test_record_files(case, call, exc, fragment, tmp_path):
    _expect(call, exc, fragment, tmp_path)


def test_read_json_refuses_special_files_and_deep_nesting(tmp_path):
    _expect(read_json, ValueError, "is a device", "/dev/zero")
    (tmp_path / "deep.json").write_text("[" * 50_000 + "]" * 50_000)
    _expect(read_json, ValueError, "nested too deeply", tmp_path / "deep.json")


# ========================================================================================
# output: destinations, validated before any work
# ========================================================================================


def _dest(kind):
    """An output destination of some kind, made in ``tmp``."""

    def make(tmp: Path):
        if kind == "existing-json":
            (tmp / "r.json").write_text("{}")
            return tmp / "r.json"
        if kind == "folder-named-json":
            (tmp / "r.json").mkdir()
            return tmp / "r.json"
        if kind == "existing-file-as-folder":
            (tmp / "run").write_text("x")
            return tmp / "run"
        if kind == "non-empty-folder":
            (tmp / "run").mkdir()
            (tmp / "run" / "record.json").write_text("{}")
            return tmp / "run"
        if kind == "below-a-file":
            (tmp / "f.txt").write_text("x")
            return tmp / "f.txt" / "r.json"
        if kind == "deep-below-a-file":
            (tmp / "f.txt").write_text("x")
            return tmp / "f.txt" / "a" / "b" / "r.json"
        if kind == "fifo":
            os.mkfifo(tmp / "r.json")
            return tmp / "r.json"
        if kind == "link-to-dev-null":
            (tmp / "r.json").symlink_to("/dev/null")
            return tmp / "r.json"
        if kind == "name-too-long":
            return tmp / ("a" * 300 + ".json")
        if kind == "nul-byte":
            return str(tmp / "a\0b.json")
        if kind == "unwritable-parent":
            (tmp / "ro").mkdir()
            os.chmod(tmp / "ro", 0o500)
            return tmp / "ro" / "r.json"
        return Path(kind)

    return make


OUTPUT_CASES = [
    ("dev-null", _dest("/dev/null"), ValueError, "--out /dev/null is a device or special file"),
    pytest.param("proc", _dest("/proc/r.json"), ValueError, "--out: cannot create files in /proc",
                 id="proc", marks=_NEEDS_PROC),
    pytest.param("proc-folder", _dest("/proc/self/run"), ValueError,
                 "--out: cannot create files in", id="proc-folder", marks=_NEEDS_PROC),
    pytest.param("sys", _dest("/sys/fblin_gym/r.json"), ValueError,
                 "--out: cannot create files in /sys", id="sys",
                 marks=pytest.mark.skipif(not os.path.isdir("/sys"), reason="needs /sys")),
    ("below-dev-null", _dest("/dev/null/r.json"), ValueError,
     "--out: /dev/null is not a directory"),
    ("existing-json-without-force", _dest("existing-json"), ValueError,
     "exists; pass --force to replace it"),
    ("folder-named-json", _dest("folder-named-json"), ValueError, "is an existing folder"),
    ("existing-file-as-folder", _dest("existing-file-as-folder"), ValueError,
     "is an existing file; give a folder or a .json path"),
    ("non-empty-folder-without-force", _dest("non-empty-folder"), ValueError,
     "already holds a run; pass --force"),
    ("below-a-file", _dest("below-a-file"), ValueError, "f.txt is not a directory"),
    ("deep-below-a-file", _dest("deep-below-a-file"), ValueError, "f.txt is not a directory"),
    ("fifo", _dest("fifo"), ValueError, "is a device or special file"),
    ("link-to-dev-null", _dest("link-to-dev-null"), ValueError, "is a device or special file"),
    ("name-too-long", _dest("name-too-long"), ValueError, "cannot be used: File name too long"),
    ("nul-byte", _dest("nul-byte"), ValueError, "cannot be used: embedded null byte"),
    pytest.param("unwritable-parent", _dest("unwritable-parent"), ValueError,
                 "cannot create files in", id="unwritable-parent",
                 marks=pytest.mark.skipif(IS_ROOT, reason="root can write anywhere")),
]


@pytest.mark.parametrize(("case", "make", "exc", "fragment"), _params(OUTPUT_CASES))
def test_output_destination(case, make, exc, fragment, tmp_path):
    dest = make(tmp_path)
    _expect(prepare_output, exc, fragment, dest)
    assert not [p for p in tmp_path.rglob(".fblin_gym-probe-*")]  # the probe cleaned up


def test_output_destination_accepted_with_force(tmp_path):
    for kind in ("existing-json", "non-empty-folder"):
        sub = tmp_path / kind
        sub.mkdir()
        path, is_file = prepare_output(_dest(kind)(sub), force=True)
        assert is_file == (kind == "existing-json")
    path, _ = prepare_output(tmp_path / "new" / "deeper" / "r.json")
    assert path.parent.is_dir() and stat.S_IMODE(path.parent.stat().st_mode) == file_mode(True)


# ========================================================================================
# files: the shared readers and writers
# ========================================================================================


def _fspecial(kind, reader):
    def run(tmp: Path):
        p = tmp / "f.bin"
        if kind == "dir":
            p.mkdir()
        elif kind == "fifo":
            os.mkfifo(p)
        elif kind == "zero-link":
            p.symlink_to("/dev/zero")
        elif kind == "big":
            p.write_bytes(b"x" * 2000)
        return reader(p)

    return run


FILE_CASES = [
    ("read_limited-dir", _fspecial("dir", read_limited), ValueError, "is a directory"),
    ("read_limited-fifo", _fspecial("fifo", read_limited), ValueError, "is a FIFO"),
    ("read_limited-dev-zero", _fspecial("zero-link", read_limited), ValueError, "is a device"),
    ("read_limited-missing", _fspecial(None, read_limited), FileNotFoundError, "does not exist"),
    ("read_limited-cap", _fspecial("big", lambda p: read_limited(p, 1000)), ValueError,
     "2000 bytes, more than the limit of 1000 bytes"),
    ("check_regular_file-dev-null", lambda tmp: check_regular_file("/dev/null"), ValueError,
     "is a device"),
    ("sha256-dev-zero", _fspecial("zero-link", file_sha256), ValueError, "is a device"),
    ("sha256-fifo", _fspecial("fifo", file_sha256), ValueError, "is a FIFO"),
    ("sha256-dir", _fspecial("dir", file_sha256), ValueError, "is a directory"),
    ("sha256-cap", _fspecial("big", lambda p: file_sha256(p, max_bytes=100)), ValueError,
     "more than the limit of 100 bytes"),
    ("parse_json-duplicate", lambda tmp: parse_json('{"a": 1, "a": 2}', "x.json"), ValueError,
     "x.json: duplicate key 'a'"),
    ("parse_json-deep", lambda tmp: parse_json("[" * 100_000, "x.json"), ValueError,
     "x.json: not valid JSON here (nested too deeply)"),
    ("parse_json-nan", lambda tmp: parse_json("[NaN]", "x.json", constants=False), ValueError,
     "x.json: non-finite number NaN"),
    ("parse_json-garbage", lambda tmp: parse_json("{", "x.json"), ValueError,
     "x.json: not valid JSON (truncated or corrupt)"),
    ("atomic-mode", lambda tmp: atomic_output(tmp / "a", "a").__enter__(), ValueError,
     "mode must be 'w' or 'wb'"),
    ("atomic-no-parent", lambda tmp: atomic_output(tmp / "no" / "a", make_parents=False)
     .__enter__(), ValueError, "does not exist"),
    ("save_npz-suffix", lambda tmp: save_npz(PeriodicData(*_experiment(), 100.0), tmp / "a.npy"),
     ValueError, "path must end in .npz"),
    ("save_npz-not-data", lambda tmp: save_npz({"u": 1}, tmp / "a.npz"), TypeError,
     "data must be a PeriodicData"),
]


@pytest.mark.parametrize(("case", "call", "exc", "fragment"), _params(FILE_CASES))
def test_files(case, call, exc, fragment, tmp_path):
    _expect(call, exc, fragment, tmp_path)
    assert not list(tmp_path.rglob("*.tmp"))


@contextlib.contextmanager
def _umask(mask):
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


def test_atomic_write_failure_leaves_target_and_no_temp(tmp_path):
    target = tmp_path / "r.json"
    target.write_text("old")
    with pytest.raises(RuntimeError, match="disk on fire"), atomic_output(target) as fh:
        fh.write("new, half written")
        raise RuntimeError("disk on fire")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]
    with pytest.raises(KeyboardInterrupt), atomic_output(tmp_path / "n.bin", "wb") as fh:
        fh.write(b"x")
        raise KeyboardInterrupt
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]


def test_atomic_writers_share_permissions(tmp_path):
    """Finding: three atomic writers with different permissions: every file is 0644 and
    every folder 0755 under the usual umask 022."""
    with _umask(0o022):
        with atomic_output(tmp_path / "a.txt") as fh:
            fh.write("x")
        write_json_atomic({"a": 1}, tmp_path / "b.json")
        save_model(load_model(_DEFAULT_MODEL), tmp_path / "m.json")
        save_npz(PeriodicData(*_experiment(), 100.0), tmp_path / "d.npz")
        run = RunOutput(tmp_path / "run", is_file=False)
        with atomic_output(run.artefact_path("plot"), "wb") as fh:
            fh.write(b"png")
        run.add_artefact("plot", run.artefact_path("plot"))
        run.commit("{}")
        prepare_output(tmp_path / "p" / "q" / "r.json")
    for name in ("a.txt", "b.json", "m.json", "d.npz", "run/record.json", "run/plot.png"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644, name
    for name in ("run", "p", "p/q"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o755, name


def test_rl_artefact_writer_follows_the_umask_like_the_package(tmp_path):
    from fblin_gym.benchmark.runs import write_run_config

    with _umask(0o027):
        write_run_config(tmp_path, {})
        with atomic_output(tmp_path / "ref.json") as fh:
            fh.write("{}")
    assert stat.S_IMODE((tmp_path / "config.json").stat().st_mode) == \
        stat.S_IMODE((tmp_path / "ref.json").stat().st_mode) == 0o640


def test_stale_temp_files_of_killed_writers_are_removed(tmp_path):
    """Finding: one SIGKILL left a 0-byte temp file.  The next write of the same target
    removes leftovers older than STALE_SECONDS, and keeps fresh ones (a live writer)."""
    old = tmp_path / ".r.json.abc123.tmp"
    fresh = tmp_path / ".r.json.def456.tmp"
    other = tmp_path / ".other.json.abc123.tmp"
    for p in (old, fresh, other):
        p.write_bytes(b"")
    past = time.time() - _atomic.STALE_SECONDS - 60
    os.utime(old, (past, past))
    os.utime(other, (past, past))
    write_json_atomic({"a": 1}, tmp_path / "r.json")
    assert not old.exists() and fresh.exists() and other.exists()
    # the same for the staging folders of a killed run
    stage = tmp_path / ".run.tmp-zzz"
    stage.mkdir()
    (stage / "record.json").write_text("{}")
    os.utime(stage, (past, past))
    RunOutput(tmp_path / "run", is_file=False).abort()
    assert not stage.exists()


# ========================================================================================
# interrupted runs: the destination holds the complete old run or the complete new one
# ========================================================================================


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


@pytest.fixture(scope="module")
def quick_evaluation():
    """One real quick-protocol evaluation (open loop), reused by the CLI runs below."""
    from fblin_gym.benchmark.open_loop import OpenLoopAgent
    from fblin_gym.benchmark.protocol import evaluate

    return evaluate(lambda spec, n: OpenLoopAgent(spec.observation_layout), ENV, "quick",
                    agent_info={"name": "open-loop", "config": {}})


@pytest.fixture
def fast_cli(monkeypatch, quick_evaluation):
    """``fblin-gym evaluate`` with the evaluation replaced by a copy of a real one and
    plots replaced by small files written through the run's output set; ``plots.fail_at``
    makes the n-th plot raise ``plots.error``."""
    import fblin_gym.benchmark.protocol as protocol_mod
    import fblin_gym.benchmark.warmup as warmup_mod
    import fblin_gym.viz.report as report_mod

    class Plots:
        fail_at = None
        error = OSError(28, "No space left on device")
        tag = b"plot"

    def fake_plots(ev, run, title, analyse_only=False):
        out = []
        for i, kind in enumerate(("distortion_scoring", "sine")):
            if Plots.fail_at == i:
                raise Plots.error
            path = run.artefact_path(kind)
            with atomic_output(path, "wb") as fh:
                fh.write(Plots.tag + kind.encode())
            run.add_artefact(kind, path)
            out.append(path)
        return out

    monkeypatch.setattr(protocol_mod, "evaluate",
                        lambda *a, **k: copy.deepcopy(quick_evaluation))
    monkeypatch.setattr(warmup_mod, "warm_up", lambda *a, **k: None)
    monkeypatch.setattr(report_mod, "save_evaluation_plots", fake_plots)
    return Plots


def _evaluate_argv(out, *extra):
    return ["evaluate", ENV, "--agent", "open-loop", "--quick", "--no-progress", "--out",
            str(out), *extra]


@pytest.mark.parametrize("dest", ["run", "r.json"])
@pytest.mark.parametrize(("fail_at", "error", "status"), [
    (1, OSError(28, "No space left on device"), 1),
    (0, KeyboardInterrupt(), 130),
])
def test_interrupted_run_keeps_the_previous_run(tmp_path, fast_cli, capsys, dest, fail_at,
                                                error, status):
    """Finding: an interrupted run left a folder mixing the new record with the previous
    run's plots.  A plot fails half-way: the destination holds the complete old run."""
    out = tmp_path / "out" / dest
    fast_cli.tag = b"old-"
    assert main(_evaluate_argv(out)) == 0
    before = _snapshot(tmp_path / "out")
    assert len(before) == 4  # the record, two plots and the sine-test trace
    fast_cli.tag, fast_cli.fail_at, fast_cli.error = b"new-", fail_at, error
    assert main(_evaluate_argv(out, "--force")) == status
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert _snapshot(tmp_path / "out") == before
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(
        {Path(k).parts[0] for k in before})  # no staging or backup folder left
    # and an uninterrupted run replaces the whole set
    fast_cli.fail_at = None
    assert main(_evaluate_argv(out, "--force")) == 0
    after = _snapshot(tmp_path / "out")
    assert after.keys() == before.keys() and all(
        v.startswith(b"new-") for k, v in after.items() if k.endswith(".png"))


@pytest.mark.parametrize("dest", ["run", "r.json"])
def test_interrupted_first_run_leaves_nothing(tmp_path, fast_cli, dest):
    fast_cli.fail_at = 1
    assert main(_evaluate_argv(tmp_path / "out" / dest)) == 1
    assert not _snapshot(tmp_path / "out")
    assert not [p for p in (tmp_path / "out").iterdir() if p.name.startswith(".")]


def test_failed_commit_puts_the_previous_json_run_back(tmp_path, monkeypatch):
    """The record write itself fails after the old set was moved aside: it is put back."""
    import fblin_gym.benchmark.outputs as outputs_mod

    def write(run, tag):
        for kind in ("a", "b"):
            with atomic_output(run.artefact_path(kind), "wb") as fh:
                fh.write(tag + kind.encode())
            run.add_artefact(kind, run.artefact_path(kind))
        return json.dumps({"artefacts": run.manifest(), "tag": tag.decode()})

    run = RunOutput(tmp_path / "r.json", is_file=True)
    run.commit(write(run, b"old"))
    before = _snapshot(tmp_path)
    run = RunOutput(tmp_path / "r.json", is_file=True, force=True)
    text = write(run, b"new")
    real = outputs_mod.atomic_output

    def failing(path, mode="w", make_parents=True):
        if Path(path).name == "r.json":
            raise OSError(5, "Input/output error")
        return real(path, mode, make_parents)

    monkeypatch.setattr(outputs_mod, "atomic_output", failing)
    monkeypatch.setattr(outputs_mod, "fallback_dir", lambda: tmp_path / "fallback")
    with pytest.raises(OSError, match="the finished result was saved to"):
        run.commit(text)
    monkeypatch.setattr(outputs_mod, "atomic_output", real)
    fallback = _snapshot(tmp_path / "fallback")
    assert len(fallback) == 1 and b'"tag": "new"' in next(iter(fallback.values()))
    shutil.rmtree(tmp_path / "fallback")
    assert _snapshot(tmp_path) == before


def test_interrupted_identify_keeps_the_previous_model(tmp_path, monkeypatch):
    import fblin_gym.benchmark.identification as ident_mod
    import fblin_gym.viz.report as report_mod

    model = load_model(_DEFAULT_MODEL)
    rep = {"choices": {"n_excited": 1, "excited_from": "x", "n_transient": 1,
                       "n_transient_from": "x"},
           "resonance": {"f_bla_peak": 1.0, "f_bla_peak_smooth": 1.0, "f_modes": [1.0]},
           "timing": {"total": 0.0}}
    meta = {"report": {"validation_error_pct": {"bla": 1.0, "pnlss": 1.0,
                                                "reference_model": None}}}
    run = {"at": None, "tag": "old"}
    monkeypatch.setattr(ident_mod, "identify_task", lambda spec, **k: (
        model.replace(meta={**meta, "tag": run["tag"]}), rep, env_spec(ENV)))

    def plots(report, fs, folder, stem, title):
        out = []
        for i, kind in enumerate(("bla", "validation")):
            if run["at"] == i:
                raise OSError(28, "No space left on device")
            p = Path(folder) / f"{stem}_{kind}.png"
            p.write_bytes(run["tag"].encode())
            out.append(p)
        return out

    monkeypatch.setattr(report_mod, "save_identification_plots", plots)
    out = tmp_path / "m.json"
    argv = ["identify", ENV, "--quick", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    before = _snapshot(tmp_path)
    run.update(at=1, tag="new")
    main([*argv, "--force"])
    assert _snapshot(tmp_path) == before


# ========================================================================================
# unsafe episodes: a plant leaving its safe range gives a record, not an unrelated error
# ========================================================================================


def test_evaluate_records_an_unsafe_run(tmp_path, capsys):
    """Finding: a plant that left its safe range during evaluate aborted with an unrelated
    error and no record."""
    out = tmp_path / "unsafe.json"
    rc = main(["evaluate", ENV, "--agent", "open-loop", "--quick", "--no-progress",
               "--no-plots", "--env", "y_max=2e-4", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    rec = json.loads(out.read_text())
    m = rec["metrics"]
    assert m["terminated"] is True and m["terminated_at_step"] > 0 and m["terminated_rows"]
    assert rec["summary"] is None and rec["summary_periods"] == 0
    assert "UNSAFE" in capsys.readouterr().out


# ========================================================================================
# cli: exit status 2, exactly one line on stderr, no traceback, no work started
# ========================================================================================


@pytest.fixture(scope="module")
def hostile(tmp_path_factory) -> Path:
    """A folder of hostile input files for the CLI cases."""
    d = tmp_path_factory.mktemp("hostile")
    u, y = _experiment()
    save_npz(PeriodicData(u, y, 100.0), d / "valid.npz")
    save_npz(PeriodicData(u[:2], y[:2], 100.0), d / "two.npz")
    save_npz(PeriodicData(u[:3], y[:3], 100.0, u_val=u[3], y_val=y[3]), d / "withval.npz")
    (d / "obj.npz").write_bytes(_npz_bytes(u=np.array([1, "a"], dtype=object), y=y, fs=100.0))
    (d / "pickle.npz").write_bytes(pickle.dumps(_Touch(d / "PWNED")))
    (d / "forged.npz").write_bytes(_zip(u__npy=_forged_npy((10**6, 10**6)), y__npy=_npy(y),
                                        fs__npy=_npy(np.float64(100))))
    (d / "cell.mat").write_bytes(_mat(u=np.array([[1, "a"]], dtype=object))(d, u, y))
    (d / "text.csv").write_text("u,y\na,b\n")
    (d / "notes.txt").write_text("u,y\n1,2\n")
    os.mkfifo(d / "fifo.npz")
    os.mkfifo(d / "fifo.json")
    (d / "dir.npz").mkdir()
    (d / "dir.json").mkdir()
    (d / "zero.npz").symlink_to("/dev/zero")
    (d / "zero.json").symlink_to("/dev/zero")
    m = _model_dict()
    (d / "unstable.json").write_text(json.dumps({**m, "A": _UNSTABLE_A}))
    (d / "string.json").write_text(json.dumps({**m, "A": [["0.99", 0], [0, 0.5]]}))
    (d / "deep.json").write_text('{"meta": ' + "[" * 100_000 + "]" * 100_000 + "}")
    (d / "dup.json").write_text(json.dumps(m)[:-1] + ', "A": [[1.05, 0], [0, 0.5]]}')
    with open(d / "big.json", "wb") as fh:
        fh.truncate(65 * 1024 * 1024)
    (d / "existing.json").write_text("{}")
    for name, text in (("deep", "[" * 100_000 + "]" * 100_000),
                       ("dup", json.dumps(_record())[:-1] + ', "version": 1}'),
                       ("old", json.dumps(_record(version=1)))):
        (d / f"records-{name}").mkdir()
        (d / f"records-{name}" / "r.json").write_text(text)
    (d / "records-ok").mkdir()
    write_json_atomic(_record(), d / "records-ok" / "r.json")
    (d / "sweep-bad.json").write_text('{"format": "fblin_gym.sweep"')
    (d / "sweep-deep.json").write_text("[" * 100_000 + "]" * 100_000)
    if _RUN.is_dir():
        notzip = d / "notzip"
        shutil.copytree(_RUN, notzip)
        (notzip / "model.zip").write_bytes(b"PK\x03\x04 not a zip")
    return d


class _WorkStarted(Exception):
    """Raised by the patched entry points of every expensive step."""


@pytest.fixture
def no_work(monkeypatch):
    """Any evaluation, warm-up, identification or sweep raises: inputs are checked first."""
    import fblin_gym.benchmark.identification as ident_mod
    import fblin_gym.benchmark.protocol as protocol_mod
    import fblin_gym.benchmark.robustness as robustness_mod
    import fblin_gym.benchmark.warmup as warmup_mod
    import fblin_gym.ident as ident_pkg

    def started(*args, **kwargs):
        raise _WorkStarted("work started before the inputs were validated")

    for mod, name in ((protocol_mod, "evaluate"), (warmup_mod, "warm_up"),
                      (ident_mod, "identify_task"), (ident_pkg, "identify"),
                      (robustness_mod, "evaluate_robustness")):
        monkeypatch.setattr(mod, name, started)
    with contextlib.suppress(ImportError):
        import fblin_gym.benchmark.sweep as sweep_mod

        monkeypatch.setattr(sweep_mod, "run_sweep", started)


def _run_cli(argv, capsys):
    t0 = time.perf_counter()
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:  # argparse's own errors
        rc = e.code
    out, err = capsys.readouterr()
    return rc, out, err, time.perf_counter() - t0


def _ev(*args):
    return lambda d: ["evaluate", ENV, *[a(d) if callable(a) else a for a in args]]


def _ev_out(*args):
    """evaluate with a fresh --out (so only the case's own input can fail)."""
    return lambda d: ["evaluate", ENV, *[a(d) if callable(a) else a for a in args], "--out",
                      d / f"out-{time.perf_counter_ns()}.json"]


def _f(name):
    return lambda d: d / name


def _id(*args):
    return lambda d: ["identify", *[a(d) if callable(a) else a for a in args]]


def _id_out(*args):
    return lambda d: ["identify", *[a(d) if callable(a) else a for a in args], "--out",
                      d / f"model-{time.perf_counter_ns()}.json", "--no-plots"]


_RERUN_STRIDE = ("cli.py: cmd_evaluate must check --rerun-stride >= 1 before any work "
                 "(today the whole evaluation runs and log_evaluation refuses the stride)")
_ROBUSTNESS = ("cli.py: cmd_evaluate must check that --robustness applies (spec.robustness "
               "is not None) before warm_up(), not after it")
_ORDER = ("cli.py: _identify_from_data must check --order with as_int('--order', ge=1, le=64) "
          "before identify() (order 100 runs the fit and ends in a RuntimeError traceback "
          "from ident/subspace.py)")

CLI_CASES = [
    # agent and configuration
    ("config-unknown-key", _ev("--config", "bogus=1", "--quick"), 2,
     "agent 'mpc-ukf' does not accept configuration key(s) ['bogus']"),
    ("config-not-json-names-the-key", _ev("--config", "Q=notjson", "--quick"), 2,
     "agent 'mpc-ukf': Q must be a real number"),
    ("config-infinite", _ev("--config", "Q=1e400", "--quick"), 2, "Q must be finite"),
    ("config-no-equals", _ev("--config", "Q", "--quick"), 2, "--config takes KEY=VALUE"),
    ("config-empty-key", _ev("--config", "=1", "--quick"), 2, "--config takes KEY=VALUE"),
    ("config-twice", _ev("--config", "Q=1", "--config", "Q=2", "--quick"), 2,
     "--config Q given twice"),
    ("config-open-loop-takes-none", _ev("--agent", "open-loop", "--config", "x=1"), 2,
     "accepted: none"),
    ("agent-unknown", _ev("--agent", "nope"), 2, "unknown agent 'nope'"),
    ("agent-path", _ev("--agent", "../../etc/passwd"), 2, "unknown agent '../../etc/passwd'"),
    ("agent-needs-model", _ev("--agent", "sb3", "--quick"), 2, "agent 'sb3' needs --model FILE"),
    # environment ids and overrides
    ("env-id-unknown", lambda d: ["evaluate", "bogus/Env-v0", "--quick"], 2,
     "unknown environment id 'bogus/Env-v0'"),
    ("env-id-missing-module", lambda d: ["evaluate", "no_such_mod:x/Y-v0"], 2,
     "No module named 'no_such_mod'"),
    ("env-id-two-colons", lambda d: ["evaluate", "a:b:c"], 2,
     "env_id must be 'ns/Name-vN' or 'module:ns/Name-vN'"),
    ("env-unknown-keyword", _ev("--env", "bogus=1"), 2, "--env: unknown environment argument"),
    ("env-no-equals", _ev("--env", "n_points"), 2, "--env takes KEY=VALUE"),
    ("env-twice", _ev("--env", "kc=1", "--env", "kc=2"), 2, "--env kc given twice"),
    ("env-str-value", _ev("--env", "kc=abc"), 2, "--env: kc must be a real number"),
    ("env-list-value", _ev("--env", "kc=[1,2]"), 2, "--env: kc must be a real number"),
    ("env-object-value", _ev("--env", 'kc={"a":1}'), 2, "--env: kc must be a real number"),
    ("env-nan", _ev("--env", "dt=NaN"), 2, "--env: dt must be finite"),
    ("env-negative-noise", _ev("--env", "noise_std=-1"), 2, "--env: noise_std must be >= 0"),
    ("env-n_periods-fraction", _ev("--env", "n_periods=2.7"), 2,
     "--env: n_periods must be an integer"),
    ("env-rms-huge", _ev("--env", "rms=1e300"), 2, "--env: rms must be <= 20000"),
    ("env-u_max-huge", _ev("--env", "u_max=1e300"), 2, "--env: u_max must be in [1e-12, 1e+12]"),
    ("env-stiff-plant", _ev("--env", "m=1e-300"), 2, "too stiff for the sample time"),
    ("env-plant", _ev("--env", "plant=1"), 2, "--env: plant must be a LureSystem"),
    ("seed-negative", _ev("--agent", "open-loop", "--seed", "-1", "--quick"), 2,
     "seed must be an integer >= 0"),
    ("seed-not-int", _ev("--seed", "abc"), 2, "argument --seed: invalid int value: 'abc'"),
    ("unknown-option", _ev("--bogus-option"), 2, "unrecognized arguments: --bogus-option"),
    ("no-command", lambda d: [], 2, "the following arguments are required: COMMAND"),
    # model files
    ("model-missing", _ev("--model", "/nonexistent.json", "--quick"), 2,
     "--model /nonexistent.json: the model file does not exist"),
    ("model-unstable", _ev("--model", _f("unstable.json"), "--quick"), 2,
     "pass allow_unstable=True (CLI: --allow-unstable)"),
    ("model-unstable-allowed", _ev("--model", _f("unstable.json"), "--allow-unstable",
                                   "--quick", "--out", "/dev/null"), 2,
     "--out /dev/null is a device"),  # the model is accepted: the next check fails
    ("model-string-entry", _ev("--model", _f("string.json"), "--quick"), 2,
     "field 'A' must be a number, got '0.99'"),
    ("model-deep-nesting", _ev("--model", _f("deep.json"), "--quick"), 2, "nested too deeply"),
    ("model-duplicate-key", _ev("--model", _f("dup.json"), "--quick"), 2, "duplicate key 'A'"),
    ("model-over-the-cap", _ev("--model", _f("big.json"), "--quick"), 2,
     "more than the limit of 67108864 bytes"),
    ("model-fifo", _ev("--model", _f("fifo.json"), "--quick"), 2, "is a FIFO"),
    ("model-directory", _ev("--model", _f("dir.json"), "--quick"), 2, "is a directory"),
    ("model-link-to-dev-zero", _ev("--model", _f("zero.json"), "--quick"), 2, "is a device"),
    ("model-dev-zero", _ev("--model", "/dev/zero", "--quick"), 2, "is a device"),
    ("model-npz-for-mpc", _ev("--model", _f("valid.npz"), "--quick"), 2,
     "not a UTF-8 text file"),
    pytest.param("policy-not-a-zip", lambda d: ["evaluate", ENV, "--agent", "sb3", "--model",
                                                d / "notzip" / "model.zip", "--quick"], 2,
                 "is not a valid zip", id="policy-not-a-zip",
                 marks=pytest.mark.skipif(not HAS_SB3, reason="needs stable-baselines3")),
    # output locations
    ("out-proc", _ev("--agent", "open-loop", "--quick", "--out", "/proc/r.json"), 2,
     "--out: cannot create files in /proc"),
    ("out-dev-null", _ev("--agent", "open-loop", "--quick", "--out", "/dev/null"), 2,
     "--out /dev/null is a device or special file"),
    ("out-existing-folder", _ev("--agent", "open-loop", "--quick", "--out", lambda d: d), 2,
     "already holds a run; pass --force"),
    ("out-folder-named-json", _ev("--agent", "open-loop", "--quick", "--out",
                                  _f("dir.json")), 2, "is an existing folder"),
    ("out-existing-file", _ev("--agent", "open-loop", "--quick", "--out",
                              _f("existing.json")), 2, "exists; pass --force to replace it"),
    ("out-below-a-file", _ev("--agent", "open-loop", "--quick", "--out",
                             lambda d: d / "existing.json" / "r.json"), 2,
     "existing.json is not a directory"),
    ("out-fifo", _ev("--agent", "open-loop", "--quick", "--out", _f("fifo.json")), 2,
     "is a device or special file"),
    ("analyse-out-dev-null", lambda d: ["analyse", ENV, "--quick", "--out", "/dev/null"], 2,
     "--out /dev/null is a device or special file"),
    ("rerun-suffix", _ev_out("--agent", "open-loop", "--quick", "--rerun", "x.txt"), 2,
     "--rerun must end in .rrd"),
    ("rerun-proc", _ev_out("--agent", "open-loop", "--quick", "--rerun", "/proc/x.rrd"), 2,
     "--rerun: cannot create files in /proc"),
    ("robustness-out-dev-null", lambda d: ["evaluate", PERT, "--agent", "open-loop",
                                           "--robustness", "--quick", "--out", "/dev/null"], 2,
     "--out /dev/null is a device"),
    ("rerun-stride-zero", _ev_out("--agent", "open-loop", "--quick", "--rerun",
                                        lambda d: d / "x.rrd", "--rerun-stride", "0"), 2,
           "--rerun-stride"),
    ("robustness-on-a-fixed-plant", _ev_out("--agent", "open-loop", "--robustness",
                                                  "--quick"), 2,
           "--robustness: fblin_gym/Duffing-v0 is not a perturbed task"),
    # identify: data files
    ("data-missing", _id("--data", "/nonexistent.npz", "--order", "2", "--basis", "y^3"), 2,
     "--data /nonexistent.npz: the file does not exist"),
    ("data-dev-zero", _id("--data", "/dev/zero", "--order", "2", "--basis", "y^3"), 2,
     "is a device"),
    ("data-link-to-dev-zero", _id("--data", _f("zero.npz"), "--order", "2", "--basis", "y^3"),
     2, "is a device"),
    ("data-fifo", _id("--data", _f("fifo.npz"), "--order", "2", "--basis", "y^3"), 2,
     "is a FIFO"),
    ("data-directory", _id("--data", _f("dir.npz"), "--order", "2", "--basis", "y^3"), 2,
     "is a directory"),
    ("data-object-array", _id_out("--data", _f("obj.npz"), "--order", "2", "--basis", "y^3"),
     2, "cannot be loaded without unpickling"),
    ("data-pickle", _id_out("--data", _f("pickle.npz"), "--order", "2", "--basis", "y^3"), 2,
     "is not a readable .npz archive"),
    ("data-forged-header", _id_out("--data", _f("forged.npz"), "--order", "2", "--basis",
                                   "y^3"), 2, "truncated or forged"),
    ("data-mat-cell", _id_out("--data", _f("cell.mat"), "--order", "2", "--basis", "y^3"), 2,
     "u has MATLAB class 'cell'"),
    ("data-csv-text", _id_out("--data", _f("text.csv"), "--fs", "10", "--order", "2",
                              "--basis", "y^3"), 2, "cannot parse the CSV data"),
    ("data-suffix", _id_out("--data", _f("notes.txt"), "--order", "2", "--basis", "y^3"), 2,
     "has the unsupported suffix '.txt'"),
    ("data-fs-negative", _id_out("--data", _f("valid.npz"), "--fs", "-1", "--order", "2",
                                 "--basis", "y^3"), 2, "fs must be a finite number > 0"),
    ("data-fs-nan", _id_out("--data", _f("valid.npz"), "--fs", "nan", "--order", "2",
                            "--basis", "y^3"), 2, "fs must be a finite number > 0"),
    ("data-period-zero", _id_out("--data", _f("valid.npz"), "--period", "0", "--order", "2",
                                 "--basis", "y^3"), 2, "period must be >= 8 samples"),
    ("data-validation-out-of-range", _id_out("--data", _f("valid.npz"), "--validation", "99",
                                             "--order", "2", "--basis", "y^3"), 2,
     "--validation must be a realisation index in [0, 3]"),
    ("data-validation-and-file-validation", _id_out("--data", _f("withval.npz"),
                                                    "--validation", "0", "--order", "2",
                                                    "--basis", "y^3"), 2,
     "the data file carries its own validation data"),
    ("data-two-realisations", _id_out("--data", _f("two.npz"), "--order", "2", "--basis",
                                      "y^3"), 2, "holding one out for validation needs R >= 3"),
    ("data-with-env", _id("--data", _f("valid.npz"), "--env", "kc=1"), 2,
     "--env applies to identification through an environment, not to --data"),
    ("data-order-100", _id_out("--data", _f("valid.npz"), "--order", "100", "--basis",
                                     "y^3"), 2, "--order"),
    # identify: structure and outputs
    ("identify-nothing", _id(), 2, "give an environment id or --data FILE"),
    ("basis-exponent-huge", _id_out("--data", _f("valid.npz"), "--order", "2", "--basis",
                                    "y^100"), 2,
     "--basis: exponent of a 'pow' term must be an integer in [1, 15]"),
    ("basis-code", _id_out("--data", _f("valid.npz"), "--order", "2", "--basis",
                           "__import__('os')"), 2, "--basis: unknown basis term"),
    ("basis-and-exponents", _id_out("--data", _f("valid.npz"), "--basis", "y^3",
                                    "--exponents", "3"), 2,
     "give --basis or --exponents, not both"),
    ("identify-order-zero", _id_out(ENV, "--quick", "--order", "0"), 2,
     "order must be an integer in [1, 64]"),
    ("identify-seed-negative", _id_out(ENV, "--quick", "--seed", "-5"), 2,
     "seed must be an integer >= 0"),
    ("identify-env-bad", _id_out(ENV, "--quick", "--env", "kc=abc"), 2,
     "--env: kc must be a real number"),
    ("identify-out-proc", _id(ENV, "--quick", "--out", "/proc/x.json"), 2,
     "--out: cannot create files in /proc"),
    ("identify-out-dev-null", _id("--data", _f("valid.npz"), "--order", "2", "--basis", "y^3",
                                  "--out", "/dev/null"), 2, "--out /dev/null is a device"),
    ("identify-out-not-json", _id("--data", _f("valid.npz"), "--order", "2", "--basis",
                                  "y^3", "--out", lambda d: d / "m.txt"), 2,
     "--out must be a .json model file"),
    ("identify-out-exists", _id(ENV, "--quick", "--out", _f("existing.json")), 2,
     "exists; pass --force to replace it"),
    ("identify-plots-dev-null", _id("--data", _f("valid.npz"), "--order", "2", "--basis", "y^3",
                                    "--plots", "/dev/null", "--out",
                                    lambda d: d / f"p-{time.perf_counter_ns()}.json"), 2,
     "--plots: /dev/null is not a directory"),
    # leaderboard
    ("leaderboard-no-results", lambda d: ["leaderboard", "--results", "/nonexistent"], 2,
     "results folder /nonexistent does not exist"),
    ("leaderboard-results-dev-null", lambda d: ["leaderboard", "--results", "/dev/null"], 2,
     "results folder /dev/null does not exist"),
    ("leaderboard-deep-record", lambda d: ["leaderboard", "--results", d / "records-deep"], 2,
     "nested too deeply"),
    ("leaderboard-duplicate-key", lambda d: ["leaderboard", "--results", d / "records-dup"], 2,
     "duplicate key 'version'"),
    ("leaderboard-old-record", lambda d: ["leaderboard", "--results", d / "records-old"], 2,
     "unsupported record version 1"),
    ("leaderboard-out-dev-null", lambda d: ["leaderboard", "--results", d / "records-ok",
                                            "--out", "/dev/null"], 2,
     "/dev/null is not a directory"),
    ("leaderboard-out-proc", lambda d: ["leaderboard", "--results", d / "records-ok",
                                        "--out", "/proc/lb"], 2,
     "cannot create the directory /proc/lb"),
    # sweep
    ("sweep-missing", lambda d: ["sweep", "/nonexistent.json", "--out", d / "sw", "--no-ray"], 2,
     "does not exist"),
    ("sweep-dev-zero", lambda d: ["sweep", "/dev/zero", "--out", d / "sw", "--no-ray"], 2,
     "is a device"),
    ("sweep-fifo", lambda d: ["sweep", d / "fifo.json", "--out", d / "sw", "--no-ray"], 2,
     "is a FIFO"),
    ("sweep-not-json", lambda d: ["sweep", d / "sweep-bad.json", "--out", d / "sw", "--no-ray"],
     2, "not valid JSON"),
    ("sweep-deep", lambda d: ["sweep", d / "sweep-deep.json", "--out", d / "sw", "--no-ray"], 2,
     "nested too deeply"),
    ("sweep-max-parallel", lambda d: ["sweep", d / "sweep-bad.json", "--out", d / "sw",
                                      "--max-parallel", "0"], 2, "--max-parallel must be >= 1"),
]


@pytest.mark.parametrize(("case", "argv", "status", "fragment"), _params(CLI_CASES))
def test_cli(case, argv, status, fragment, hostile, no_work, capsys):
    rc, out, err, seconds = _run_cli(argv(hostile), capsys)
    assert rc == status, err
    assert err.count("\n") == 1 and err.endswith("\n"), err  # exactly one line
    assert "Traceback" not in err and "error" in err, err
    assert fragment in err, err
    assert not re.search(r"evaluating|analysing|collecting|rollout|robustness", out), out
    assert seconds < 10, seconds  # (no work: the checks alone)
    assert not (hostile / "PWNED").exists()


def _deep_value(n):
    return "[" * n + "]" * n


def _data_file(name, make):
    """A data file written into the hostile folder on first use."""

    def path(d):
        p = d / name
        if not p.exists() and not p.is_symlink():
            make(p)
        return p
    return path


def _npz_fs(fs):
    def make(p):
        u, y = _experiment()
        p.write_bytes(_npz_bytes(u=u, y=y, fs=np.float64(fs)))
    return make


def _npz_scaled_y(factor):
    def make(p):
        u, y = _experiment()
        p.write_bytes(_npz_bytes(u=u, y=y * factor, fs=np.float64(100.0)))
    return make


def _record_folder(name, mutate):
    def path(d):
        folder = d / f"records-{name}"
        if not folder.exists():
            folder.mkdir()
            rec = _record()
            mutate(rec)
            (folder / "r.json").write_text(json.dumps(rec))
        return folder
    return path


_LB = ("leaderboard", "--out")

CLI_CASES_2 = [
    # rates and sizes refused before the run
    ("env-dt-0.002", _ev_out("--agent", "open-loop", "--quick", "--env", "dt=0.002"), 2,
     "--env: the task's outer rate fs_outer = 100 Hz must be 1 / (np_max × dt) = 50 Hz"),
    ("env-n_points-200-dt-1", _ev_out("--agent", "open-loop", "--quick", "--env",
                                      "n_points=200", "dt=1.0"), 2, "must be 1 / (np_max × dt)"),
    ("env-dt-1e-9-consistent", _ev_out("--agent", "open-loop", "--quick", "--env", "dt=1e-9",
                                       "fs_outer=1e8"), 2,
     "the 'quick' protocol needs episodes of"),
    ("env-beam-fs_sensor-1e12", lambda d: ["evaluate", BEAM, "--agent", "open-loop", "--quick",
                                           "--env", "fs_sensor=1e12", "--out",
                                           d / f"o-{time.perf_counter_ns()}.json"], 2,
     "--env: fs_sensor = 1e+12 Hz gives"),
    # JSON values nested too deeply
    ("config-20000-deep", _ev_out("--agent", "open-loop", "--quick", "--config",
                                  "k=" + _deep_value(20_000)), 2,
     "--config k: the value is nested too deeply"),
    ("config-100-deep", _ev_out("--agent", "open-loop", "--quick", "--config",
                                "k=" + _deep_value(100)), 2,
     "--config k: nested more than 64 levels deep"),
    ("env-20000-deep", _ev_out("--agent", "open-loop", "--quick", "--env",
                               "kc=" + _deep_value(20_000)), 2,
     "--env kc: the value is nested too deeply"),
    # identification data: sample rates and magnitudes, before any fit or file is written
    ("data-fs-1e-300", _id_out("--data", _data_file("fs-tiny.npz", _npz_fs(1e-300)),
                               "--order", "2", "--basis", "y^3"), 2,
     "fs must be in [1e-06, 1e+12] Hz"),
    ("data-fs-1e308", _id_out("--data", _data_file("fs-huge.npz", _npz_fs(1e308)),
                              "--order", "2", "--basis", "y^3"), 2, "fs must be in [1e-06"),
    ("data-fs-option-1e-300", _id_out("--data", _f("valid.npz"), "--fs", "1e-300",
                                      "--order", "2", "--basis", "y^3"), 2, "fs must be in"),
    ("data-y-times-1e150", _id_out("--data", _data_file("y-huge.npz", _npz_scaled_y(1e150)),
                                   "--order", "2", "--basis", "y^3"), 2,
     "y has an entry of magnitude"),
    pytest.param("data-csv-link-to-proc-environ",
                 _id_out("--data", _data_file("env.csv", lambda p: p.symlink_to(
                     "/proc/self/environ")), "--order", "2", "--basis", "y^3"), 2,
                 "pseudo-filesystem, not a data file", marks=_NEEDS_PROC,
                 id="data-csv-link-to-proc-environ"),
    pytest.param("model-link-to-proc-environ",
                 _ev_out("--agent", "mpc-ukf", "--quick", "--model", _data_file(
                     "env.json", lambda p: p.symlink_to("/proc/self/environ"))), 2,
                 "pseudo-filesystem", marks=_NEEDS_PROC, id="model-link-to-proc-environ"),
    # forged records: one line naming the field, no page written
    ("records-ldd-minus-1e308", lambda d: [*_LB, d / "lb-1", "--results", _record_folder(
        "ldd", _chg(_SC + "linear_dynamics_deviation_db", -1e308))(d)], 2,
     "summary.scoring.linear_dynamics_deviation_db: input should be greater than or equal"),
    ("records-training-seed-str", lambda d: [*_LB, d / "lb-2", "--results", _record_folder(
        "seed", _all(_TRAIN, _chg("training.seed", "3")))(d)], 2,
     "training.seed: input should be a valid integer, got '3'"),
    ("records-d_odd-abc", lambda d: [*_LB, d / "lb-3", "--results", _record_folder(
        "dodd", _chg(_SC + "d_odd", "abc"))(d)], 2,
     "summary.scoring.d_odd: input should be a valid number, got 'abc'"),
    ("records-band-14-0", lambda d: [*_LB, d / "lb-4", "--results", _record_folder(
        "band", _chg("protocol.band", [14.0, 0.0]))(d)], 2,
     "protocol.band: a band must satisfy 0 <= low < high"),
    ("records-wall-negative", lambda d: [*_LB, d / "lb-5", "--results", _record_folder(
        "wall", _chg("wall_seconds", -3.0))(d)], 2, "wall_seconds: input should be greater"),
]


@pytest.mark.parametrize(("case", "argv", "status", "fragment"), _params(CLI_CASES_2))
def test_cli_refuses_before_work(case, argv, status, fragment, hostile, no_work, capsys):
    """Exit status 2, one line naming the field, no traceback, no work, no file contents
    of a file that is not the user's (``/proc/self/environ``)."""
    os.environ["FBLIN_GYM_HOSTILE_SECRET"] = "hunter2-do-not-echo"
    try:
        rc, out, err, seconds = _run_cli(argv(hostile), capsys)
    finally:
        del os.environ["FBLIN_GYM_HOSTILE_SECRET"]
    assert rc == status, err
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert "Traceback" not in err and fragment in err, err
    assert "hunter2" not in err and "hunter2" not in out
    assert not re.search(r"evaluating|analysing|collecting|rollout|robustness", out), out
    assert seconds < 10, seconds
    assert not list(hostile.glob("lb-*/*.md"))  # no page of a forged record


@pytest.mark.parametrize(("case", "missing", "argv", "fragment"), [
    pytest.param("rerun-without-rerun-sdk", ("rerun",),
                 _ev_out("--agent", "open-loop", "--quick", "--rerun", _f("x.rrd")),
                 '--rerun needs the \'rerun\' module, which is not installed: pip install '
                 '"fblin-gym[viz]"', id="rerun-without-rerun-sdk"),
    pytest.param("sb3-without-torch", ("torch",),
                 _ev_out("--agent", "sb3", "--quick", "--model", lambda d: _RUN / "model.zip"),
                 'pip install "fblin-gym[rl]"', id="sb3-without-torch"),
    pytest.param("sb3-without-stable-baselines3", ("stable_baselines3",),
                 _ev_out("--agent", "sb3", "--quick", "--model", lambda d: _RUN / "model.zip"),
                 'pip install "fblin-gym[rl]"', id="sb3-without-stable-baselines3"),
])
def test_cli_names_the_extra_of_a_missing_dependency(case, missing, argv, fragment, hostile,
                                                     no_work, capsys, monkeypatch):
    """Findings: without rerun-sdk, ``evaluate --rerun x.rrd`` ran the whole evaluation and
    rewrote the record before failing; without SB3, ``--agent sb3`` said ``No module named
    'stable_baselines3'`` with no install hint.  Both fail first, naming the extra."""
    import sys

    for m in missing:  # `import m` (and of its submodules) now fails
        for name in [n for n in sys.modules if n == m or n.startswith(m + ".")] + [m]:
            monkeypatch.setitem(sys.modules, name, None)
    for name in [n for n in sys.modules if n.startswith("baselines.rl")]:
        monkeypatch.delitem(sys.modules, name)  # imported afresh, without the module
    rc, out, err, _ = _run_cli(argv(hostile), capsys)
    assert rc == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err and fragment in err, err
    assert not re.search(r"evaluating|rollout", out), out


def test_list_shows_the_plant_parameters_of_the_task(capsys):
    """Finding: ``fblin-gym list`` printed ``D=0.0 m/N`` for DuffingFeedthrough-v0 (its plant
    has D = 2e-4 m/N): the family's defaults, not the task's parameters."""
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    i = next(k for k, ln in enumerate(lines) if "fblin_gym/DuffingFeedthrough-v0" in ln)
    assert "D=0.0002 m/N" in lines[i + 1] and "D=0.0 m/N" not in lines[i + 1]
    j = next(k for k, ln in enumerate(lines) if ln.strip().startswith("fblin_gym/Duffing-v0"))
    assert "D=0.0 m/N" in lines[j + 1]
    assert env_spec("fblin_gym/DuffingFeedthrough-v0").plant.D == 2e-4
