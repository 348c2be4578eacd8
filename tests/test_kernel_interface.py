"""The compiled kernels' interface: few arguments, no private kernels across modules.

Every numba dispatcher that is public or that another fblin_gym module imports takes at
most :data:`MAX_ARGS` parameters (argument bundles, see docs/developer_notes.md), and no
module imports another module's private (``_name``) kernel.
"""

import importlib
import inspect
import pkgutil

from numba.core.registry import CPUDispatcher

import fblin_gym

MAX_ARGS = 8


def _modules():
    mods = {}
    for info in pkgutil.walk_packages(fblin_gym.__path__, "fblin_gym."):
        mods[info.name] = importlib.import_module(info.name)
    return mods


def _kernels(mods):
    """``(defined, imported)``: ``{(module, name): dispatcher}`` and ``{(module, name): users}``.

    A dispatcher is defined where its Python function lives; it is imported by every other
    module that holds it as a global.
    """
    defined, imported = {}, {}
    for modname, mod in mods.items():
        for obj in vars(mod).values():
            if not isinstance(obj, CPUDispatcher):
                continue
            home = (obj.py_func.__module__, obj.py_func.__name__)
            if home[0] == modname:
                defined[home] = obj
            elif home[0].startswith("fblin_gym."):
                imported.setdefault(home, set()).add(modname)
    return defined, imported


def test_scan_finds_the_kernels():
    """The walk sees the kernels it must check (a broken scan would pass vacuously)."""
    defined, imported = _kernels(_modules())
    for home in [("fblin_gym.envs.beam", "step_beam"),
                 ("fblin_gym.control.closed_loop", "closed_loop_kernel"),
                 ("fblin_gym.systems.simulate", "rk4_hold_soa_rows"),
                 ("fblin_gym.control.ukf", "ukf_step_batch")]:
        assert home in defined
    assert "fblin_gym.envs.fused" in imported[("fblin_gym.control.closed_loop",
                                                "closed_loop_kernel")]
    assert len(defined) > 40


def test_shared_kernels_take_few_arguments():
    defined, imported = _kernels(_modules())
    too_many = {}
    for (modname, name), disp in defined.items():
        if name.startswith("_") and (modname, name) not in imported:
            continue  # private to its module
        n = len(inspect.signature(disp.py_func).parameters)
        if n > MAX_ARGS:
            too_many[f"{modname}.{name}"] = n
    assert not too_many, f"kernels with more than {MAX_ARGS} parameters: {too_many}"


def test_no_private_kernel_is_imported_by_another_module():
    _, imported = _kernels(_modules())
    private = {f"{m}.{n}": sorted(users) for (m, n), users in imported.items()
               if n.startswith("_")}
    assert not private, f"private kernels used outside their module: {private}"
