"""Calling a numba kernel without per-call type dispatch.

A dispatcher types every argument on each call.  Named tuples (the kernels' argument
bundles, e.g. :class:`fblin_gym.envs._kernels.EnvState`) it types in Python: 4 of them
holding 35 fields took 6.6 µs per call against 2.7 µs for the same 35 arrays and scalars
passed one by one (measured, numba 0.68).  :func:`bound_call` resolves the compiled
overload once, for arguments whose types never change (the same bundle objects on every
call), and returns it; calling it skips the typing (a 1-env ``BatchSim.step`` went from
4.0–4.9 µs with the flat arguments to 3.2–3.3 µs).
"""

from __future__ import annotations

from numba import typeof

__all__ = ["bound_call"]


def bound_call(kernel, *args):
    """The compiled overload of ``kernel`` for the types of ``args``, callable directly.

    Compiles (or loads from numba's cache) the overload for exactly these argument types.
    The caller must pass arguments of the same numba types on every call (in practice the
    same bundle objects, updated in place): the returned function does not check them.
    """
    return kernel.compile(tuple(typeof(a) for a in args))
