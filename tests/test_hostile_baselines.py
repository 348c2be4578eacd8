"""Hostile-input corpus of the ``python -m baselines…`` scripts (and ``fblin-gym compile``).

Each case ``(id, module, argv, fragment)`` runs the module as ``python -m MODULE ARGV`` does
(:func:`runpy.run_module` with ``run_name="__main__"``, in this process) and checks what a
user sees: exit status 2, exactly one line on stderr naming the argument, no traceback, no
environment variable echoed, and no work started (training, the tuning study, the training
tasks, the leaderboard entries and the kernel compilation all raise if reached).
``docs/developer_notes.md`` ("Hostile-input corpus") lists the categories.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import runpy
import sys
import warnings
from importlib.util import find_spec
from pathlib import Path

import pytest
from _pytest.mark.structures import ParameterSet

HAS_SB3 = find_spec("stable_baselines3") is not None and find_spec("torch") is not None
HAS_OPTUNA = find_spec("optuna") is not None
_NEEDS_PROC = pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs /proc")
_SECRET = "hunter2-do-not-echo"

PPO, SAC, TD3, RPPO = (f"baselines.rl.train_{a}" for a in ("ppo", "sac", "td3", "rppo"))
TUNE, MANY = "baselines.rl.tune", "baselines.rl.train_many"
RUN_ALL, README, STUDIES = "baselines.run_all", "baselines.readme", "baselines.studies"
FBLIN = "fblin_gym.cli"


class _WorkStarted(Exception):
    """Raised by every patched entry point of real work."""


_IMPORTERS = ("fblin_gym.benchmark.sweep", "baselines.run_all", "baselines.rl.train_many",
              "baselines.rl.tune", "baselines.rl.train_ppo", "baselines.rl.train_sac",
              "baselines.rl.train_td3", "baselines.rl.train_rppo")
"""Modules that bind a patched entry point by name at import (``from … import run_tasks``)."""


@pytest.fixture
def no_work(monkeypatch):
    """Training, the tuning study, the executor, the entries and compilation raise.

    Each entry point is patched where it is defined and in every module that imported it by
    name.  Those modules are imported first: one imported while only the definition was
    patched would bind the raising stub for the rest of the session.
    """
    import importlib

    import fblin_gym.benchmark.entries as entries_mod
    import fblin_gym.benchmark.executor as executor_mod
    import fblin_gym.benchmark.warmup as warmup_mod

    def started(*args, **kwargs):
        raise _WorkStarted("work started before the inputs were validated")

    for name in _IMPORTERS:
        try:
            importlib.import_module(name)
        except ImportError:  # an optional extra (sb3, sb3-contrib, optuna) is missing
            pass
    targets = [(entries_mod, "run_entries"), (executor_mod, "run_tasks"),
               (warmup_mod, "compile_all")]
    if HAS_SB3:
        import baselines.rl.training as training_mod

        targets.append((training_mod, "train"))
    for mod, name in targets:
        real = getattr(mod, name)
        for m in list(sys.modules.values()):
            if (getattr(m, "__name__", "").startswith(("fblin_gym", "baselines"))
                    and getattr(m, name, None) is real):
                monkeypatch.setattr(m, name, started)
    if HAS_OPTUNA:
        import optuna

        monkeypatch.setattr(optuna, "create_study", started)


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> Path:
    """A folder of hostile input files."""
    d = tmp_path_factory.mktemp("hostile-baselines")
    (d / "deep.json").write_text("[" * 20_000 + "]" * 20_000)
    (d / "deep-args.json").write_text('{"args": ' + "[" * 20_000 + "]" * 20_000 + "}")
    (d / "list.json").write_text("[1, 2]")
    (d / "args-list.json").write_text('{"args": [1, 2]}')
    (d / "passwd.json").write_text("root:x:0:0:root:/root:/bin/bash\n")
    (d / "latin1.json").write_bytes(b'{"tag": "\xe9"}')
    (d / "dup.json").write_text('{"seed": 1, "seed": 2}')
    (d / "dir.json").mkdir()
    (d / "zero.json").symlink_to("/dev/zero")
    if os.path.isdir("/proc/self"):
        (d / "environ.json").symlink_to("/proc/self/environ")
    with open(d / "big.json", "wb") as fh:
        fh.truncate(2 << 20)
    for name, fields in {
        "unknown": {"bogus": 1},
        "seed-str": {"seed": "3"},
        "seed-float": {"seed": 2.5},
        "seed-bool": {"seed": True},
        "gamma-nan": {"gamma": float("nan")},
        "lr-inf": {"learning_rate": float("inf")},
        "lr-string": {"learning_rate": "1e-3"},
        "budget": {"total_timesteps": 1e30},
        "budget-int": {"total_timesteps": 10**20},
        "net-huge": {"net_arch": [4096] * 8},
        "net-string": {"net_arch": "64,64"},
        "net-zero": {"net_arch": [64, 0]},
        "net-empty": {"net_arch": []},
        "n-envs": {"n_envs": 10**7},
        "bool-as-int": {"norm_reward": 1},
        "env-id-int": {"env_id": 5},
        "tag-path": {"tag": "../../x"},
        "base-agent-path": {"base_agent": "../../x"},
        "base-config-deep": {"base_agent": "fl-physics",
                             "base_config": "[" * 20_000 + "]" * 20_000},
        "observer-model-missing": {"observer": "ukf", "observer_model": "/nonexistent.json"},
        "ok": {"n_points": 20, "total_timesteps": 64},
    }.items():
        (d / f"{name}.json").write_text(json.dumps({"args": fields}))
    for name, label in (("label-path", "../../x"), ("label-slash", "a/b")):
        (d / f"entries-{name}.json").write_text(json.dumps(
            {"format": "fblin_gym.entries", "version": 1, "entries": [
                {"env_id": "fblin_gym/Duffing-v0", "agent": "open-loop", "label": label}]}))
    return d


def _f(name):
    return lambda d: str(d / name)


def _cfg(name, *more):
    return ["--config", _f(f"{name}.json"), *more]


_TINY = ["--progress", "false", "--final-eval", "false", "--eval-freq", "0"]
_RANGE = "must be an integer in"


def _tune(*args):
    return ["--algo", "ppo", "--out", lambda d: str(d / "tune-out" / "rl_x.json"), *args]


def _many(*args):
    return ["--algo", "ppo", "--out-root", lambda d: str(d / "many"), *args]


def _marked(case, mark):
    """``case`` (a tuple or a ``pytest.param``) as a param with ``mark`` added."""
    if isinstance(case, ParameterSet):
        return pytest.param(*case.values, id=case.id, marks=[*case.marks, mark])
    return pytest.param(*case, id=case[0], marks=mark)


def _sb3(case):
    return _marked(case, pytest.mark.skipif(not HAS_SB3, reason="needs stable-baselines3"))


def _optuna(case):
    return _marked(case, pytest.mark.skipif(not (HAS_SB3 and HAS_OPTUNA),
                                            reason="needs optuna and stable-baselines3"))


TRAIN_CASES = [_sb3(c) for c in [
    # --config files: special files, size, encoding, JSON shape and nesting
    ("config-20000-deep", PPO, _cfg("deep"), "nested too deeply"),
    ("config-args-20000-deep", PPO, _cfg("deep-args"), "nested too deeply"),
    ("config-missing", PPO, ["--config", "/nonexistent.json"],
     "--config /nonexistent.json: the file does not exist"),
    ("config-directory", PPO, _cfg("dir"), "is a directory"),
    ("config-link-to-dev-zero", PPO, _cfg("zero"), "is a device"),
    ("config-over-the-cap", PPO, _cfg("big"), "more than the limit of 1048576 bytes"),
    ("config-not-json", PPO, _cfg("passwd"), "not valid JSON"),
    ("config-not-utf8", PPO, _cfg("latin1"), "not a UTF-8 text file"),
    ("config-duplicate-key", PPO, _cfg("dup"), "duplicate key 'seed'"),
    ("config-a-list", PPO, _cfg("list"), "must be a JSON object of training fields"),
    ("config-args-a-list", PPO, _cfg("args-list"), "must be a JSON object of training fields"),
    ("config-unknown-key", PPO, _cfg("unknown"), "unknown field(s) ['bogus'] for Args"),
    # --config field values: types, NaN/inf, ranges, budgets, paths
    ("config-seed-string", PPO, _cfg("seed-str"), "seed must be an integer"),
    ("config-seed-fraction", PPO, _cfg("seed-float"), "seed must be an integer"),
    ("config-seed-bool", PPO, _cfg("seed-bool"), "seed must be an integer"),
    ("config-gamma-nan", PPO, _cfg("gamma-nan"), "gamma must be finite (in (0, 1])"),
    ("config-lr-inf", PPO, _cfg("lr-inf"), "learning_rate must be finite"),
    ("config-lr-string", PPO, _cfg("lr-string"), "learning_rate must be a real number"),
    ("config-budget-1e30", PPO, _cfg("budget"), "total_timesteps must be an integer in [1, 1e+10]"),
    ("config-budget-1e20", PPO, _cfg("budget-int"), "total_timesteps must be an integer in"),
    ("config-net-arch-budget", PPO, _cfg("net-huge"), "more than the budget of 4000000"),
    ("config-net-arch-string", PPO, _cfg("net-string"), "net_arch must be a list of 1 to 8"),
    ("config-net-arch-zero", PPO, _cfg("net-zero"), "net_arch[1] must be an integer in [1, 4096]"),
    ("config-net-arch-empty", PPO, _cfg("net-empty"), "net_arch must be a list of 1 to 8"),
    ("config-n-envs-huge", PPO, _cfg("n-envs"), "n_envs must be an integer in [1, 1024]"),
    ("config-bool-as-int", PPO, _cfg("bool-as-int"), "norm_reward must be True or False"),
    ("config-env-id-int", PPO, _cfg("env-id-int"), "env_id must be a string"),
    ("config-tag-path", PPO, _cfg("tag-path"), "tag must be lower-case letters"),
    ("config-base-agent-path", PPO, _cfg("base-agent-path"), "unknown agent '../../x'"),
    ("config-base-config-deep", PPO, _cfg("base-config-deep"), "base_config: not valid JSON"),
    ("config-observer-model-missing", PPO, _cfg("observer-model-missing"),
     "observer_model /nonexistent.json does not exist"),
    # command-line options
    ("cli-seed-negative", PPO, ["--seed", "-1"], "--seed must be an integer in [0, 1e+09]"),
    ("cli-seed-not-an-int", PPO, ["--seed", "abc"], "argument --seed: must be an integer"),
    ("cli-budget-1e30", PPO, ["--total-timesteps", "1e30"], "argument --total-timesteps"),
    ("cli-budget-huge", PPO, ["--total-timesteps", str(10**11)], "--total-timesteps " + _RANGE),
    ("cli-gamma-nan", PPO, ["--gamma", "nan"], "--gamma must be finite"),
    ("cli-gamma-above-one", PPO, ["--gamma", "1.5"], "gamma must be in (0, 1]"),
    ("cli-learning-rate-negative", PPO, ["--learning-rate", "-1"], "--learning-rate must be"),
    ("cli-n-envs-huge", PPO, ["--n-envs", str(10**7)], "--n-envs must be an integer in [1, 1024]"),
    ("cli-n-points-huge", PPO, ["--n-points", str(10**9)], "--n-points " + _RANGE),
    ("cli-task-too-long", PPO, ["--n-points", "1000", "--n-periods", str(10**6)],
     "n_points × n_periods must be <="),
    ("cli-rms-huge", PPO, ["--rms", "1e9"], "rms must be <= 20000"),
    ("cli-history-zero", PPO, ["--observer", "history", "--history", "0"], "--history " + _RANGE),
    ("cli-eval-realisations-huge", PPO, ["--eval-realisations", "100000"],
     "--eval-realisations " + _RANGE),
    ("cli-smooth-penalty-inf", PPO, ["--smooth-penalty", "inf"], "--smooth-penalty must be fin"),
    ("cli-verbose-huge", PPO, ["--verbose", "9"], "--verbose must be an integer in [0, 2]"),
    ("cli-net-arch-budget", PPO, ["--net-arch", "4096,4096,4096"], "more than the budget"),
    ("cli-unknown-option", PPO, ["--bogus", "1"], "unrecognized arguments: --bogus"),
    ("cli-base-agent-unknown", PPO, ["--base-agent", "nope"], "unknown agent 'nope'"),
    ("cli-base-config-unknown-key", PPO, ["--base-agent", "fl-physics", "--base-config",
                                          '{"bogus": 1}'], "does not accept configuration"),
    ("cli-base-model-missing", PPO, ["--base-agent", "mpc-ukf", "--base-model",
                                     "/nonexistent.json"], "base_model /nonexistent.json"),
    ("cli-observer-model-device", PPO, ["--observer", "ukf", "--observer-model", "/dev/zero"],
     "observer_model /dev/zero is a device"),
    ("cli-env-id-unknown", PPO, ["--env-id", "bogus/Env-v0"], "unknown environment id"),
    # the other algorithms' own fields
    ("sac-ent-coef-text", SAC, ["--ent-coef", "abc"], "ent_coef (a number, 'auto' or 'auto_X')"),
    ("sac-ent-coef-auto-text", SAC, ["--ent-coef", "auto_x"], "ent_coef's initial value"),
    ("sac-target-entropy-text", SAC, ["--target-entropy", "x"], "target_entropy ('auto' or"),
    ("sac-buffer-huge", SAC, ["--buffer-size", str(10**9)], "--buffer-size " + _RANGE),
    ("sac-tau-zero", SAC, ["--tau", "0"], "--tau must be in (0, 1]"),
    ("td3-buffer-huge", TD3, ["--buffer-size", str(10**12)], "--buffer-size " + _RANGE),
    ("td3-action-noise-nan", TD3, ["--action-noise", "nan"], "--action-noise must be finite"),
    ("td3-policy-delay-zero", TD3, ["--policy-delay", "0"], "--policy-delay " + _RANGE),
    ("ppo-batch-size-zero", PPO, ["--batch-size", "0"], "--batch-size " + _RANGE),
    ("ppo-log-std-init-huge", PPO, ["--log-std-init", "1e300"], "--log-std-init must be in"),
    ("rppo-use-sde", RPPO, ["--use-sde", "true"], "use_sde is not supported with rppo"),
    ("rppo-lstm-zero", RPPO, ["--lstm-hidden-size", "0"], "--lstm-hidden-size " + _RANGE),
]]

TUNE_CASES = [_optuna(c) for c in [
    ("tune-n-trials-zero", TUNE, _tune("--n-trials", "0"), "--n-trials " + _RANGE),
    ("tune-trial-timesteps-huge", TUNE, _tune("--trial-timesteps", str(10**11)),
     "--trial-timesteps " + _RANGE),
    ("tune-eval-freq-negative", TUNE, _tune("--eval-freq", "-1"), "--eval-freq " + _RANGE),
    ("tune-seed-negative", TUNE, _tune("--seed", "-1"), "--seed " + _RANGE),
    ("tune-heartbeat-huge", TUNE, _tune("--heartbeat", str(10**9)), "--heartbeat " + _RANGE),
    ("tune-scale-centre-nan", TUNE, _tune("--scale-centre", "nan"), "--scale-centre must be"),
    ("tune-workers-huge", TUNE, _tune("--workers", str(10**6)), "--workers " + _RANGE),
    ("tune-only-unknown", TUNE, _tune("--only", "bogus"), "--only: ['bogus'] not in the search"),
    ("tune-config-20000-deep", TUNE, _tune(*_cfg("deep")), "not a JSON training configuration"),
    ("tune-unknown-option", TUNE, _tune("--bogus"), "unrecognized arguments: --bogus"),
    ("tune-training-option-not-a-number", TUNE, _tune("--", "--gamma", "x"),
     "argument --gamma: must be a real number"),
    ("tune-address-bad", TUNE, _tune("--ray", "--address", "x"), "--address must be 'auto'"),
]]

MANY_CASES = [_sb3(c) for c in [
    ("many-config-20000-deep", MANY, _many(*_cfg("deep")), "nested too deeply"),
    pytest.param("many-config-proc-environ", MANY, _many(*_cfg("environ")), "pseudo-filesystem",
                 marks=_NEEDS_PROC, id="many-config-proc-environ"),
    ("many-seeds-negative", MANY, _many(*_cfg("ok"), "--seeds", "-1"), "--seeds " + _RANGE),
    ("many-max-parallel-zero", MANY, _many(*_cfg("ok"), "--ray", "--max-parallel", "0"),
     "--max-parallel " + _RANGE),
    ("many-retries-huge", MANY, _many(*_cfg("ok"), "--retries", "1000"), "--retries " + _RANGE),
    ("many-address-bad", MANY, _many(*_cfg("ok"), "--ray", "--address", "x"),
     "--address must be 'auto'"),
    ("many-unknown-option", MANY, _many(*_cfg("ok"), "--bogus"), "unrecognized arguments"),
    ("many-no-config", MANY, _many(), "the following arguments are required: --config"),
]]

OTHER_CASES = [
    ("run-all-entries-missing", RUN_ALL, ["--entries", "/nonexistent.json"], "does not exist"),
    ("run-all-label-escapes", RUN_ALL, ["--entries", _f("entries-label-path.json"), "--results",
                                        lambda d: str(d / "results")],
     "label must be letters, digits"),
    ("run-all-label-slash", RUN_ALL, ["--entries", _f("entries-label-slash.json"), "--results",
                                      lambda d: str(d / "results")], "it names the record file"),
    ("run-all-seed-not-int", RUN_ALL, ["--seed", "1e99"], "argument --seed: invalid int value"),
    ("run-all-unknown-option", RUN_ALL, ["--bogus"], "unrecognized arguments: --bogus"),
    ("run-all-address-bad", RUN_ALL, ["--ray", "--address", "x", "--list"],
     "--address must be 'auto'"),
    ("readme-unknown-option", README, ["--bogus"], "unrecognized arguments: --bogus"),
    ("readme-update-and-check", README, ["--update", "--check"], "not allowed with argument"),
    ("studies-only-unknown", STUDIES, ["--only", "x"], "argument --only: invalid choice: 'x'"),
    ("studies-unknown-option", STUDIES, ["--bogus"], "unrecognized arguments: --bogus"),
    ("compile-workers-zero", FBLIN, ["compile", "--workers", "0"],
     "--workers must be an integer in [1, 1024]"),
    ("compile-workers-negative", FBLIN, ["compile", "--workers", "-3"], "--workers must be"),
    ("compile-workers-huge", FBLIN, ["compile", "--workers", "100000"], "--workers must be"),
    ("leaderboard-rerun-label-escapes", FBLIN, [
        "leaderboard", "--rerun", "--entries", _f("entries-label-path.json"), "--results",
        lambda d: str(d / "lb-results"), "--out", lambda d: str(d / "lb")],
     "label must be letters, digits"),
]

if os.path.isdir("/proc/self"):
    TRAIN_CASES.append(_sb3(("config-link-to-proc-environ", PPO, _cfg("environ"),
                             "pseudo-filesystem")))
    TRAIN_CASES.append(_sb3(("config-proc-environ", PPO, ["--config", "/proc/self/environ"],
                             "pseudo-filesystem")))


def _run_module(module: str, argv: list[str]) -> tuple[int, str, str]:
    """``python -m module argv`` in this process: ``(status, stdout, stderr)``."""
    out, err = io.StringIO(), io.StringIO()
    old_argv = sys.argv
    sys.argv = [module, *argv]
    status = 0
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
                warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # (runpy: already imported)
            try:
                runpy.run_module(module, run_name="__main__", alter_sys=False)
            except SystemExit as e:
                status = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
                if not isinstance(e.code, int | None):
                    print(e.code, file=sys.stderr)
            except BaseException as e:  # (a traceback, as the user would see it)
                import traceback

                traceback.print_exception(e, file=sys.stderr)
                status = 1
    finally:
        sys.argv = old_argv
    return status, out.getvalue(), err.getvalue()


@pytest.mark.parametrize(("case", "module", "argv", "fragment"),
                         [*TRAIN_CASES, *TUNE_CASES, *MANY_CASES,
                          *[pytest.param(*c, id=c[0]) for c in OTHER_CASES]])
def test_entry_point_refuses_before_work(case, module, argv, fragment, files, no_work,
                                         monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # (relative run folders: runs/rl/…)
    monkeypatch.setenv("FBLIN_GYM_HOSTILE_SECRET", _SECRET)
    monkeypatch.delenv("FBLIN_GYM_DEBUG", raising=False)
    args = [a(files) if callable(a) else a for a in argv]
    if module in (PPO, SAC, TD3, RPPO):
        args += _TINY
    status, out, err = _run_module(module, args)
    assert status == 2, err[-2000:]
    assert err.count("\n") == 1 and err.endswith("\n"), err[-2000:]  # exactly one line
    assert "Traceback" not in err and "error" in err, err[-2000:]
    assert fragment in err, err
    assert _SECRET not in err and _SECRET not in out
    assert "root:x:0:0" not in err
    assert not (tmp_path / "runs").exists()  # no run folder, no study
    assert not list(files.glob("**/x.json")) and not (tmp_path.parent / "x.json").exists()


@pytest.mark.parametrize(("case", "module", "argv", "missing", "fragment"), [
    pytest.param("ppo-without-sb3", PPO, [], "stable_baselines3", 'pip install "fblin-gym[rl]"',
                 id="ppo-without-sb3"),
    pytest.param("sac-without-torch", SAC, [], "torch", 'pip install "fblin-gym[rl]"',
                 id="sac-without-torch"),
    pytest.param("rppo-without-sb3-contrib", RPPO, [], "sb3_contrib",
                 'pip install "fblin-gym[rl]"', id="rppo-without-sb3-contrib"),
    pytest.param("tune-without-optuna", TUNE, _tune(), "optuna", 'pip install "fblin-gym[rl]"',
                 id="tune-without-optuna"),
    pytest.param("tune-ray-without-ray", TUNE, _tune("--ray"), "ray",
                 'pip install "fblin-gym[scale]"', id="tune-ray-without-ray"),
    pytest.param("many-without-sb3", MANY, _many(*_cfg("ok")), "stable_baselines3",
                 'pip install "fblin-gym[rl]"', id="many-without-sb3"),
    pytest.param("many-ray-without-ray", MANY, _many(*_cfg("ok"), "--ray"), "ray",
                 'pip install "fblin-gym[scale]"', id="many-ray-without-ray"),
])
def test_entry_point_names_the_extra_of_a_missing_dependency(case, module, argv, missing,
                                                             fragment, files, no_work,
                                                             monkeypatch, tmp_path):
    """A missing optional dependency is refused first, naming the extra that installs it."""
    if not HAS_SB3:
        pytest.skip("needs stable-baselines3 (the scripts import it once past the checks)")
    monkeypatch.chdir(tmp_path)
    for name in [n for n in sys.modules if n == missing or n.startswith(missing + ".")]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, missing, None)  # `import missing` now fails
    args = [a(files) if callable(a) else a for a in argv]
    if module in (PPO, SAC, TD3, RPPO):
        args += _TINY
    status, _, err = _run_module(module, args)
    assert status == 2, err[-2000:]
    assert err.count("\n") == 1 and "Traceback" not in err, err[-2000:]
    assert f"needs the {missing!r} module" in err and fragment in err, err
    assert not (tmp_path / "runs").exists()


def test_valid_configurations_are_unchanged_by_the_checks():
    """Every committed configuration and trained run's fields pass the checks unchanged
    (same values, same types: the run names and configuration hashes stay)."""
    pytest.importorskip("stable_baselines3")
    import dataclasses

    from baselines.rl import train_ppo, train_rppo, train_sac, train_td3
    from baselines.rl.config import TRAINED_DIR, check_fields, parse_args

    scripts = {"ppo": train_ppo, "sac": train_sac, "td3": train_td3, "rppo": train_rppo}
    n = 0
    for path in sorted((TRAINED_DIR.parent / "configs").glob("rl_*.json")):
        data = json.loads(path.read_text())["args"]
        args = parse_args(scripts[path.stem.split("_")[1]].Args, ["--config", str(path)])
        assert {k: getattr(args, k) for k in data} == data, path
        n += 1
    for path in sorted(TRAINED_DIR.glob("*/config.json")):
        cfg = json.loads(path.read_text())
        cls = scripts[cfg["algo"]].Args
        names = {f.name for f in dataclasses.fields(cls)}
        given = {k: v for k, v in cfg["args"].items() if k in names}
        args = cls(**given)
        check_fields(args)
        args.validate()
        got = {k: getattr(args, k) for k in given}
        assert got == given and all(type(got[k]) is type(given[k]) for k in given), path
        n += 1
    assert n > 20


def test_script_errors_are_one_line_from_a_real_process(files, tmp_path):
    """The same refusal through a real ``python -m`` process (the ``__main__`` block)."""
    pytest.importorskip("stable_baselines3")
    import subprocess

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(root), os.environ.get("PYTHONPATH", "")])}
    env.pop("FBLIN_GYM_DEBUG", None)
    r = subprocess.run([sys.executable, "-m", PPO, "--config", str(files / "deep.json")],
                       capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    assert r.stderr.count("\n") == 1 and "nested too deeply" in r.stderr, r.stderr
    assert r.stderr.startswith("python -m baselines.rl.train_ppo: error: --config ")
