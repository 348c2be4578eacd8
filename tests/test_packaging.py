"""The wheel: its top-level packages, and the agents' entry points resolving inside it.

The folder ``baselines/`` installs as ``fblin_gym_baselines`` (a top-level ``baselines``
would clash with other packages of that name); from a checkout, ``baselines`` keeps
importing the folder.  The wheel is built from a copy of the sources in a temporary
folder (a build writes ``build/`` and ``*.egg-info`` beside the sources), without network.
"""

import configparser
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "setup.py", "README.md", "fblin_gym", "baselines")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    pytest.importorskip("setuptools")
    src = tmp_path_factory.mktemp("src")
    for name in SOURCES:
        p = ROOT / name
        if p.is_dir():
            shutil.copytree(p, src / name, ignore=shutil.ignore_patterns(
                "__pycache__", "*.pyc", "*.nbi", "*.nbc", "progress.csv"))
        else:
            shutil.copy2(p, src / name)
    out = tmp_path_factory.mktemp("wheel")
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                          "--no-build-isolation", "--no-index", "-q", "-w", str(out), str(src)],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    (whl,) = out.glob("fblin_gym-*.whl")
    return whl


def _entry_points(z: zipfile.ZipFile) -> configparser.ConfigParser:
    (name,) = [n for n in z.namelist() if n.endswith(".dist-info/entry_points.txt")]
    cp = configparser.ConfigParser(delimiters=("=",))
    cp.optionxform = str  # entry-point names are case-sensitive
    cp.read_string(z.read(name).decode())
    return cp


def test_wheel_installs_no_top_level_baselines(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"fblin_gym", "fblin_gym_baselines"}
    # every package of the folder is in the wheel under the new name, with its data
    for init in (ROOT / "baselines").rglob("__init__.py"):
        rel = init.relative_to(ROOT / "baselines").as_posix()
        assert f"fblin_gym_baselines/{rel}" in names
    for init in (ROOT / "fblin_gym").rglob("__init__.py"):
        assert init.relative_to(ROOT).as_posix() in names
    configs = sorted(p.name for p in (ROOT / "baselines" / "configs").glob("*.json"))
    assert configs and all(f"fblin_gym_baselines/configs/{c}" in names for c in configs)
    assert any(n.startswith("fblin_gym_baselines/trained/") and n.endswith("/model.zip")
               for n in names)
    assert "fblin_gym/benchmark/record.schema.json" in names


def test_wheel_entry_points_resolve_to_the_installed_agents(wheel, tmp_path):
    """Every ``fblin_gym.agents`` entry point of the wheel loads from the wheel's own files,
    and its factory too (run from outside the repository, the wheel first on the path)."""
    with zipfile.ZipFile(wheel) as z:
        eps = dict(_entry_points(z)["fblin_gym.agents"])
        z.extractall(tmp_path / "site")
    assert eps and all(v.startswith("fblin_gym_baselines.registry:") for v in eps.values())
    assert {"mpc-ukf", "mpc-oracle", "sb3", "fl-physics", "nmpc"} <= set(eps)
    code = (
        "import importlib, sys\n"
        "site = sys.argv[1]\n"
        "for name, value in zip(sys.argv[2::2], sys.argv[3::2]):\n"
        "    mod, _, attr = value.partition(':')\n"
        "    entry = getattr(importlib.import_module(mod), attr)\n"
        "    assert sys.modules[mod].__file__.startswith(site), sys.modules[mod].__file__\n"
        "    assert entry.name == name, (entry.name, name)\n"
        "    fmod = entry.factory.partition(':')[0]\n"
        "    assert fmod.startswith('fblin_gym_baselines.'), entry.factory\n"
        "    spec = importlib.util.find_spec(fmod)\n"
        "    assert spec.origin.startswith(site), spec.origin\n"
        "print('ok', len(sys.argv[2:]) // 2)\n")
    args = [a for kv in sorted(eps.items()) for a in kv]
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "site")}
    run_dir = tmp_path / "elsewhere"
    run_dir.mkdir()
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path / "site"), *args],
                         cwd=run_dir, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["ok", str(len(eps))]


def test_the_checkout_name_and_the_installed_name_are_the_same_code():
    """From a checkout, ``baselines`` is the folder; its registry names factories in the
    package it was imported as, so an entry point and ``python -m baselines.…`` agree."""
    import importlib.util

    from baselines import registry

    assert Path(registry.__file__).resolve().parent == ROOT / "baselines"
    for entry in registry.ALL:
        mod, _, attr = entry.factory.partition(":")
        assert mod.startswith("baselines.") and attr.startswith("make_"), entry.factory
        assert Path(importlib.util.find_spec(mod).origin).resolve().is_relative_to(ROOT)
