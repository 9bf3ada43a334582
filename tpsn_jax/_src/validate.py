"""Eager checks at the public boundary.

Every public entry point converts and checks its arguments here, before
anything is traced, and raises ``ValueError`` / ``TypeError`` naming the
argument.  Shapes, ranks and dtypes are always checked.  Values (NaN, sign,
all-False masks) can only be checked when they are concrete: inside a
caller's ``jit``/``vmap``/``grad`` they are tracers and the value checks are
skipped (the traced computation then has to stay finite on its own).

dtype rules: floating inputs keep their dtype (float32, or float64 when
``jax.enable_x64`` is on; without it float64 input is computed in float32 like
every JAX array; float16 and bfloat16 are promoted to float32, too coarse for
the linear solves); integer
and bool coordinates are cast to the default float dtype (float64 under
``jax.enable_x64``, else float32); complex inputs are rejected.  When two
clouds differ in dtype, both are promoted to the wider one.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np


try:  # the public alias moved between jax releases
    _TRACER = jax.core.Tracer
except AttributeError:  # pragma: no cover - newer jax
    from jax._src.core import Tracer as _TRACER


def is_concrete(value) -> bool:
    """True when ``value`` holds data (not a tracer of a caller's transform)."""
    return not isinstance(value, _TRACER)


def float_dtype(array, name: str):
    """The floating dtype ``array`` is computed in (see module docstring)."""
    dt = jnp.asarray(array).dtype if not hasattr(array, "dtype") else array.dtype
    if jnp.issubdtype(dt, jnp.complexfloating):
        raise TypeError(f"{name} must be real, got dtype {dt}")
    if jnp.issubdtype(dt, jnp.floating):
        if jnp.finfo(dt).bits < 32:
            return jnp.dtype(jnp.float32)
        return jnp.dtype(jax.dtypes.canonicalize_dtype(dt))
    if jnp.issubdtype(dt, jnp.integer) or dt == jnp.bool_:
        return jnp.dtype(jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    raise TypeError(f"{name} must be a real array, got dtype {dt}")


def _as_array(value, name: str):
    if isinstance(value, (jax.Array, np.ndarray)):
        return value
    try:
        return np.asarray(value)
    except Exception as err:  # pragma: no cover - message only
        raise TypeError(f"{name} must be an array, got {type(value).__name__}") from err


def _check_finite(arr, name: str) -> None:
    if is_concrete(arr) and not bool(np.all(np.isfinite(np.asarray(arr)))):
        raise ValueError(f"{name} contains NaN or inf")


def cloud(value, name: str, dtype=None, dims=(2, 3), allow_empty: bool = False) -> jax.Array:
    """Checks and converts an ``(n, d)`` point cloud."""
    arr = _as_array(value, name)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be (n, d) with d in {dims}, got shape {tuple(arr.shape)}")
    n, d = arr.shape
    if d not in dims:
        raise ValueError(f"{name} must be (n, d) with d in {dims}, got shape {tuple(arr.shape)}")
    if n == 0 and not allow_empty:
        raise ValueError(f"{name} is empty: got shape {tuple(arr.shape)}")
    dt = float_dtype(arr, name) if dtype is None else dtype
    out = jnp.asarray(arr, dt)
    _check_finite(out, name)
    return out


def cloud_pair(x, x_name: str, y, y_name: str, same_length: bool = False):
    """Checks two clouds of one dimension and casts both to a common dtype."""
    x_arr = cloud(x, x_name)
    y_arr = cloud(y, y_name)
    if x_arr.shape[1] != y_arr.shape[1]:
        raise ValueError(
            f"{x_name} and {y_name} must have the same dimension d, got "
            f"{tuple(x_arr.shape)} and {tuple(y_arr.shape)}")
    if same_length and x_arr.shape[0] != y_arr.shape[0]:
        raise ValueError(
            f"{y_name} must have one row per row of {x_name}: got "
            f"{tuple(y_arr.shape)} for {x_name} of shape {tuple(x_arr.shape)}")
    dt = jnp.promote_types(x_arr.dtype, y_arr.dtype)
    return x_arr.astype(dt), y_arr.astype(dt)


def mask(value, n: int, name: str, allow_all_false: bool = False) -> jax.Array:
    """Checks an ``(n,)`` boolean mask (None means all True)."""
    if value is None:
        return jnp.ones((n,), bool)
    arr = _as_array(value, name)
    if tuple(arr.shape) != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {tuple(arr.shape)}")
    if not (arr.dtype == jnp.bool_ or jnp.issubdtype(arr.dtype, jnp.integer)):
        raise TypeError(f"{name} must be boolean, got dtype {arr.dtype}")
    out = jnp.asarray(arr).astype(bool)
    if (not allow_all_false and n > 0 and is_concrete(out)
            and not bool(np.any(np.asarray(out)))):
        raise ValueError(f"{name} is all False: at least one point must be kept")
    return out


def weights(value, n: int, dtype, name: str, allow_all_zero: bool = False) -> jax.Array:
    """Checks ``(n,)`` non-negative finite weights (None means all ones)."""
    if value is None:
        return jnp.ones((n,), dtype)
    arr = _as_array(value, name)
    if tuple(arr.shape) != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {tuple(arr.shape)}")
    float_dtype(arr, name)
    out = jnp.asarray(arr, dtype)
    if is_concrete(out):
        host = np.asarray(out)
        if not np.all(np.isfinite(host)):
            raise ValueError(f"{name} contains NaN or inf")
        if np.any(host < 0):
            raise ValueError(f"{name} must be >= 0, got min {host.min()}")
        if not allow_all_zero and n > 0 and not np.any(host > 0):
            raise ValueError(f"{name} are all 0: at least one point needs weight")
    return out


def scalar(value, name: str, dtype, *, positive: bool = True, allow_zero: bool = False) -> jax.Array:
    """Checks a real scalar hyper-parameter (``> 0``, or ``>= 0`` with ``allow_zero``)."""
    arr = _as_array(value, name)
    if arr.ndim != 0:
        raise ValueError(f"{name} must be a scalar, got shape {tuple(arr.shape)}")
    float_dtype(arr, name)
    out = jnp.asarray(arr, dtype)
    if is_concrete(out):
        v = float(out)
        if not np.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v}")
        if positive and (v < 0 or (v == 0 and not allow_zero)):
            bound = ">= 0" if allow_zero else "> 0"
            raise ValueError(f"{name} must be {bound}, got {v}")
    return out


def positive_scalar(value, name: str, dtype) -> jax.Array:
    """Checks a scalar ``> 0``."""
    return scalar(value, name, dtype)


def rot_coef(value, d: int, dtype, name: str = "rot_coef") -> jax.Array:
    """Checks rotation coefficients: a scalar or ``(d,)``, all ``>= 0``."""
    arr = _as_array(value, name)
    if arr.ndim == 0:
        arr = jnp.full((d,), jnp.asarray(arr, dtype))
    if tuple(arr.shape) != (d,):
        raise ValueError(f"{name} must be a scalar or have shape ({d},), got {tuple(arr.shape)}")
    float_dtype(arr, name)
    out = jnp.asarray(arr, dtype)
    if is_concrete(out):
        host = np.asarray(out)
        if not np.all(np.isfinite(host)) or np.any(host < 0):
            raise ValueError(f"{name} must be finite and >= 0, got {host.tolist()}")
    return out


def count(value, name: str, minimum: int = 1) -> int:
    """Checks a static integer count (iterations)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be a Python int, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def schedule(init, final, name: str, dtype, *, decreasing: bool = True):
    """Checks the endpoints of an annealing schedule (both ``> 0``)."""
    lo = scalar(init, f"{name}_init", dtype)
    hi = scalar(final, f"{name}_final", dtype)
    if decreasing and is_concrete(lo) and is_concrete(hi) and float(lo) < float(hi):
        raise ValueError(
            f"{name}_init must be >= {name}_final for an annealing schedule, got "
            f"{name}_init={float(lo)} < {name}_final={float(hi)}")
    return lo, hi


def log_prior(value, n: int, m: int, dtype, name: str = "log_prior") -> Optional[jax.Array]:
    """Checks an optional ``(n, m)`` log-prior on correspondences (finite or -inf)."""
    if value is None:
        return None
    arr = _as_array(value, name)
    if tuple(arr.shape) != (n, m):
        raise ValueError(f"{name} must have shape ({n}, {m}), got {tuple(arr.shape)}")
    float_dtype(arr, name)
    out = jnp.asarray(arr, dtype)
    if is_concrete(out):
        host = np.asarray(out)
        if np.any(np.isnan(host)) or np.any(host == np.inf):
            raise ValueError(f"{name} must not contain NaN or +inf")
    return out


def directions(value, shape, dtype, name: str, nonzero: bool = True) -> jax.Array:
    """Checks ``(k, d)`` direction vectors (normals): finite, and non-zero if asked."""
    arr = _as_array(value, name)
    if tuple(arr.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(arr.shape)}")
    float_dtype(arr, name)
    out = jnp.asarray(arr, dtype)
    _check_finite(out, name)
    if nonzero and is_concrete(out) and shape[0] > 0:
        norms = np.linalg.norm(np.asarray(out), axis=-1)
        if np.any(norms == 0):
            raise ValueError(f"{name} has zero-length vectors at rows {np.flatnonzero(norms == 0)[:5].tolist()}")
    return out


def array(value, name: str, *, ndim=None, shape=None, dtype=None, finite=True,
          nonnegative=False) -> jax.Array:
    """Checks a float array's rank / shape / values and casts it (see module dtype rules)."""
    arr = _as_array(value, name)
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {tuple(arr.shape)}")
    if shape is not None and tuple(arr.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(arr.shape)}")
    dt = float_dtype(arr, name) if dtype is None else dtype
    out = jnp.asarray(arr, dt)
    if finite:
        _check_finite(out, name)
    if nonnegative and is_concrete(out) and bool(np.any(np.asarray(out) < 0)):
        raise ValueError(f"{name} must be >= 0, got min {float(np.min(np.asarray(out)))}")
    return out


def length(value, maximum: int, name: str):
    """Checks a valid length ``1 <= value <= maximum`` (None means ``maximum``)."""
    if value is None:
        return maximum
    arr = _as_array(value, name)
    if arr.ndim != 0:
        raise ValueError(f"{name} must be a scalar, got shape {tuple(arr.shape)}")
    if not (jnp.issubdtype(arr.dtype, jnp.integer)):
        raise TypeError(f"{name} must be an integer, got dtype {arr.dtype}")
    if is_concrete(arr) and not 1 <= int(arr) <= maximum:
        raise ValueError(f"{name} must be in [1, {maximum}], got {int(arr)}")
    return value


def band(value, name: str = "band"):
    """Checks a Sakoe-Chiba band: None or a Python float in (0, 1]."""
    if value is None:
        return None
    if not isinstance(value, (int, float, np.floating)) or isinstance(value, bool):
        raise TypeError(f"{name} must be None or a float in (0, 1], got {type(value).__name__}")
    if not 0 < float(value) <= 1:
        raise ValueError(f"{name} must be in (0, 1], got {value}")
    return float(value)


def enough_points(mask_n, d: int, rot_d, name: str, extra: int = 0) -> None:
    """Raises if fewer than ``d + 1`` points (plus ``extra`` constraints) fix an unregularised affine map."""
    if not (is_concrete(mask_n) and is_concrete(rot_d)):
        return
    count = int(np.sum(np.asarray(mask_n))) + extra
    if count < d + 1 and not bool(np.all(np.asarray(rot_d) > 0)):
        raise ValueError(
            f"{name} has {count} usable points: an affine fit in {d}-D needs at least {d + 1} "
            f"(or a positive rot_coef on every axis)")
