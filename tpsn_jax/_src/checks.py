"""Value checks that work inside a caller's ``jit``: ``checked(fn)`` with ``jax.experimental.checkify``.

Eager calls of the public functions validate values (NaN, signs, empty masks)
before tracing.  Inside a caller's ``jit``/``vmap`` the values are tracers and
cannot raise; :func:`checked` wraps any function so that it returns
``(error, result)`` from inside ``jit``, where ``error`` reports the first
non-finite input or output (``error.throw()`` raises it, ``error.get()`` is
its message or None)::

    err, res = jax.jit(tj.checked(tj.tps_rpm_bij))(x, y)
    err.throw()
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import checkify


def _check_tree(tree, what):
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    for path, leaf in leaves:
        if isinstance(leaf, (jax.Array,)) or hasattr(leaf, "dtype"):
            arr = jnp.asarray(leaf)
            if jnp.issubdtype(arr.dtype, jnp.inexact):
                checkify.check(jnp.all(jnp.isfinite(arr)),
                               f"{what} {jax.tree_util.keystr(path)} contains NaN or inf")


def checked(fn):
    """``fn`` returning ``(checkify.Error, result)``: non-finite inputs and outputs are reported.

    Args:
      fn: any function of arrays (a public entry point, or your own pipeline).

    Returns:
      A function with ``fn``'s signature returning ``(error, result)``; it can
      be jitted and vmapped.
    """
    @functools.wraps(fn)
    def inner(*args, **kwargs):
        _check_tree((args, kwargs), "input")
        out = fn(*args, **kwargs)
        _check_tree(out, "output")
        return out

    return checkify.checkify(inner)
