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

Range rule (``docs/RELIABILITY.md``, section 1): every concrete value given to
a public entry point (coordinates, normals, weights, poses, forces, features,
costs, priors and scalar hyper-parameters) must satisfy ``|v| <= limit`` and
every non-zero scalar hyper-parameter ``|v| >= floor``, with
``limit = 10 ** floor(log10(finfo.max) / 4 - 1.5)`` and
``floor = 10 ** ceil(log10(finfo.tiny) / 2)`` of the working dtype
(:func:`safe_range`; float32: ``1e8`` and ``1e-18``, float64: ``1e75`` and
``1e-153``).  Squares of values, their products with and quotients by
hyper-parameters then stay between the smallest normal number and the largest
finite one, so valid input cannot overflow to inf/NaN or be flushed to zero
(XLA's CPU flushes subnormals).
"""

from __future__ import annotations

from typing import Optional

import difflib
import operator
import os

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


def safe_range(dtype):
    """``(limit, floor)`` of the range rule (module docstring) for a float dtype."""
    info = jnp.finfo(dtype)
    limit = 10.0 ** np.floor(np.log10(float(info.max)) / 4 - 1.5)
    floor = 10.0 ** np.ceil(np.log10(float(info.tiny)) / 2)
    return float(limit), float(floor)


def _as_array(value, name: str):
    if isinstance(value, jax.Array):
        return value
    if not isinstance(value, np.ndarray):
        if value is None or isinstance(value, (str, bytes, dict)) or callable(value):
            raise TypeError(f"{name} must be an array, got {type(value).__name__}")
        try:
            value = np.asarray(value)
        except Exception as err:  # ragged lists, objects
            raise TypeError(f"{name} must be an array, got {type(value).__name__}") from err
    if value.dtype.kind in "OUSV":
        raise TypeError(f"{name} must be a real array, got dtype {value.dtype}")
    if value.dtype.byteorder not in ("=", "|") and value.dtype.byteorder != (
            "<" if np.little_endian else ">"):
        value = value.astype(value.dtype.newbyteorder("="))  # big-endian files
    return value


def _check_finite(arr, name: str, dtype=None) -> None:
    """NaN/inf and the range rule's ``|v| <= limit`` of ``dtype`` (default: the array's)."""
    if not is_concrete(arr):
        return
    host = np.asarray(arr)
    if host.size == 0:
        return
    if not bool(np.all(np.isfinite(host))):
        raise ValueError(f"{name} contains NaN or inf")
    dtype = host.dtype if dtype is None else jnp.dtype(dtype)
    if jnp.issubdtype(dtype, jnp.floating):
        limit, _ = safe_range(dtype)
        big = float(np.max(np.abs(host)))
        if big > limit:
            raise ValueError(
                f"{name} has a value of magnitude {big:.3g}, outside the safe range |v| <= "
                f"{limit:.0e} of {jnp.dtype(dtype).name} (squares would overflow); rescale the input "
                f"(e.g. to metres) or use float64 (jax.enable_x64)")


def log_domain_range(dtype):
    """``(limit, floor)`` for scalars the computation only uses through their logarithm or
    compares (outlier priors and fractions, gates): ``floor`` the smallest normal number
    (below it XLA's CPU flushes to 0 and the log is ``-inf``), ``limit`` ``max / 2^24`` (a sum
    over 16 million points stays finite)."""
    info = jnp.finfo(dtype)
    return float(info.max) / 2.0 ** 24, float(info.tiny)


def _check_scalar_range(v: float, name: str, dtype, log_domain: bool = False) -> None:
    limit, floor = log_domain_range(dtype) if log_domain else safe_range(dtype)
    if abs(v) > limit:
        raise ValueError(f"{name}={v:.3g} is outside the safe range |v| <= {limit:.0e} of "
                         f"{jnp.dtype(dtype).name}")
    if v != 0 and abs(v) < floor:
        raise ValueError(f"{name}={v:.3g} is below the floor {floor:.0e} of "
                         f"{jnp.dtype(dtype).name} (smaller values underflow or are flushed "
                         f"to zero); use a value >= {floor:.0e} or float64")


def concrete_finite_output(value, what: str) -> None:
    """Raises if any concrete array leaf of ``value`` is NaN/inf (a boundary post-check)."""
    for leaf in jax.tree_util.tree_leaves(value):
        if is_concrete(leaf) and jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.inexact):
            if not bool(np.all(np.isfinite(np.asarray(leaf)))):
                raise ValueError(f"{what} is not finite for these inputs")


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
    dt = float_dtype(arr, name)  # complex and non-numeric input are refused even with a dtype
    dt = dt if dtype is None else dtype
    _check_finite(arr, name, dt)
    return jnp.asarray(arr, dt)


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
        _check_finite(host, name)
        if np.any(host < 0):
            raise ValueError(f"{name} must be >= 0, got min {host.min()}")
        if not allow_all_zero and n > 0 and not np.any(host > 0):
            raise ValueError(f"{name} are all 0: at least one point needs weight")
    return out


def scalar(value, name: str, dtype, *, positive: bool = True, allow_zero: bool = False,
           log_domain: bool = False) -> jax.Array:
    """Checks a real scalar hyper-parameter (``> 0``, or ``>= 0`` with ``allow_zero``);
    ``log_domain``: one used only through its logarithm or in comparisons
    (:func:`log_domain_range` instead of the range rule's :func:`safe_range`)."""
    arr = _as_array(value, name)
    if arr.ndim != 0:
        raise ValueError(f"{name} must be a scalar, got shape {tuple(arr.shape)}")
    float_dtype(arr, name)
    out = jnp.asarray(arr, dtype)
    if is_concrete(out):
        v = float(np.asarray(arr, np.float64))  # before the cast: 1e-40 must not read as 0
        if not np.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v}")
        if positive and (v < 0 or (v == 0 and not allow_zero)):
            bound = ">= 0" if allow_zero else "> 0"
            raise ValueError(f"{name} must be {bound}, got {v}")
        _check_scalar_range(v, name, dtype, log_domain)
    return out


def positive_scalar(value, name: str, dtype, *, log_domain: bool = False) -> jax.Array:
    """Checks a scalar ``> 0``."""
    return scalar(value, name, dtype, log_domain=log_domain)


def rot_coef(value, d: int, dtype, name: str = "rot_coef") -> jax.Array:
    """Checks rotation coefficients: a scalar or ``(d,)``, all ``>= 0``."""
    arr = _as_array(value, name)
    float_dtype(arr, name)  # complex is rejected before any cast
    if arr.ndim == 0:
        arr = jnp.full((d,), jnp.asarray(arr, dtype))
    if tuple(arr.shape) != (d,):
        raise ValueError(f"{name} must be a scalar or have shape ({d},), got {tuple(arr.shape)}")
    out = jnp.asarray(arr, dtype)
    if is_concrete(arr):
        host = np.asarray(arr, np.float64)
        if not np.all(np.isfinite(host)) or np.any(host < 0):
            raise ValueError(f"{name} must be finite and >= 0, got {host.tolist()}")
        for v in host:
            _check_scalar_range(float(v), name, dtype)
    return out


def count(value, name: str, minimum: int = 1) -> int:
    """Checks a static integer count (iterations, sizes) and returns it as a Python ``int``.

    Every integral scalar is accepted (``int``, NumPy integers, 0-d integer
    arrays: anything ``operator.index`` takes); floats, bools, strings and
    arrays of more than one value are a ``TypeError`` with one message.
    """
    if isinstance(value, (bool, np.bool_)) or (
            getattr(value, "dtype", None) is not None and np.dtype(value.dtype) == np.bool_):
        value_ok = None
    else:
        try:
            value_ok = operator.index(value)
        except TypeError:
            value_ok = None
    if value_ok is None:
        got = type(value).__name__
        if getattr(value, "dtype", None) is not None:
            got += f" of dtype {value.dtype}"
        raise TypeError(f"{name} must be an integer (int or NumPy integer), got {got}")
    if value_ok < minimum:
        bound = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise ValueError(f"{name} must be {bound}, got {value_ok}")
    return int(value_ok)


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
        log_upper(host, name)
    return out


def log_upper(host, name: str) -> None:
    """Log-domain inputs (log-probabilities, logits): any finite value of magnitude at most
    ``max / 16`` of the dtype (the log-domain Sinkhorn adds a few such terms), and ``-inf``."""
    limit = float(jnp.finfo(host.dtype).max) / 16.0
    finite = host[np.isfinite(host)]
    if finite.size and float(np.max(np.abs(finite))) > limit:
        raise ValueError(f"{name} has a value of magnitude {float(np.max(np.abs(finite))):.3g}, "
                         f"above {limit:.3g} (max / 16 of {host.dtype}): sums of such "
                         "log-probabilities would overflow")


def directions(value, shape, dtype, name: str, nonzero: bool = True) -> jax.Array:
    """Checks ``(k, d)`` direction vectors (normals): finite, and non-zero if asked."""
    arr = _as_array(value, name)
    if tuple(arr.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(arr.shape)}")
    float_dtype(arr, name)
    _check_finite(arr, name, dtype)
    out = jnp.asarray(arr, dtype)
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
    dt = float_dtype(arr, name)
    dt = dt if dtype is None else dtype
    if finite:
        _check_finite(arr, name, dt)
    out = jnp.asarray(arr, dt)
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


def unknown_names(names, known, owner: str, extra: str = "") -> None:
    """Raises ``TypeError`` for names not in ``known``: ``owner`` (e.g. ``"register()"``)
    and the closest known name (``difflib``) are in the message."""
    bad = [n for n in names if n not in set(known)]
    if not bad:
        return
    parts = []
    for name in bad:
        close = difflib.get_close_matches(str(name), [str(k) for k in known], n=1, cutoff=0.6)
        parts.append(f"{name!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
    noun = "an unknown argument" if len(bad) == 1 else "unknown arguments"
    raise TypeError(f"{owner} got {noun} {', '.join(parts)}{extra}")


def choice(value, options, name: str):
    """Checks that ``value`` is one of ``options`` (names of methods, solvers, modes)."""
    try:
        ok = value in tuple(options)
    except TypeError:  # unhashable
        ok = False
    if not ok:
        raise ValueError(f"{name} must be one of {tuple(options)}, got {value!r}")
    return value


def pair(value, name: str, *, decreasing: bool = True):
    """Checks a ``(start, end)`` schedule of two real scalars ``> 0`` (``start >= end`` if
    ``decreasing``); a bad element is named ``name[0]`` (start) or ``name[1]`` (end)."""
    if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__len__") or len(value) != 2:
        raise TypeError(f"{name} must be a pair (start, end), got {value!r}")
    start, end = tuple(value)
    host = []
    for i, v in enumerate((start, end)):
        label = f"{name}[{i}] ({'start' if i == 0 else 'end'})"
        arr = _as_array(v, label)
        if arr.ndim != 0:
            raise ValueError(f"{label} must be a scalar, got shape {tuple(arr.shape)}")
        float_dtype(arr, label)
        if is_concrete(arr):
            x = float(np.asarray(arr, np.float64))
            if not np.isfinite(x) or x <= 0:
                raise ValueError(f"{label} must be finite and > 0, got {x}")
            host.append(x)
    if decreasing and len(host) == 2 and host[0] < host[1]:
        raise ValueError(f"{name} is an annealing schedule (start, end): start must be >= end, "
                         f"got {name}=({host[0]}, {host[1]})")
    return (start, end)


def lengths(value, count_k: int, maximum: int, name: str) -> jax.Array:
    """Checks ``(K,)`` integer lengths in ``[1, maximum]`` (None: all ``maximum``)."""
    if value is None:
        return jnp.full((count_k,), maximum, jnp.int32)
    arr = _as_array(value, name)
    if tuple(arr.shape) != (count_k,):
        raise ValueError(f"{name} must have shape ({count_k},), got {tuple(arr.shape)}")
    if not jnp.issubdtype(arr.dtype, jnp.integer) or arr.dtype == jnp.bool_:
        raise TypeError(f"{name} must be integers, got dtype {arr.dtype}")
    if is_concrete(arr):
        host = np.asarray(arr)
        if count_k and (host.min() < 1 or host.max() > maximum):
            raise ValueError(f"{name} must be in [1, {maximum}], got {host.tolist()}")
    return jnp.asarray(arr, jnp.int32)


def bool_masks(value, shape, name: str) -> jax.Array:
    """Checks a boolean mask array of ``shape`` (None: all True); no row may be all False."""
    if value is None:
        return jnp.ones(tuple(shape), bool)
    arr = _as_array(value, name)
    if tuple(arr.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(arr.shape)}")
    if not (arr.dtype == jnp.bool_ or jnp.issubdtype(arr.dtype, jnp.integer)):
        raise TypeError(f"{name} must be boolean, got dtype {arr.dtype}")
    arr = jnp.asarray(arr).astype(bool)
    if is_concrete(arr) and arr.size:
        host = np.asarray(arr).reshape(-1, shape[-1])
        empty = np.flatnonzero(~host.any(axis=-1))
        if empty.size:
            raise ValueError(f"{name} is all False in rows {empty[:5].tolist()}: every cloud "
                             f"needs at least one point")
    return jnp.asarray(arr)


def warp(value, d: int, dtype, name: str = "warp") -> None:
    """Checks that ``value`` is a warp of ``(m, d)`` points (shape-only, nothing is run).

    The warp is traced abstractly on a ``(1, d)`` input (``jax.eval_shape``); a
    warp of another dimension or a non-callable raises here, naming ``name``.
    """
    if value is None or not callable(value):
        raise TypeError(f"{name} must be a warp (a spline or a callable on (m, d) points), got "
                        f"{type(value).__name__}")
    for leaf in jax.tree_util.tree_leaves(value):
        if hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jnp.complexfloating):
            raise TypeError(f"{name} must be real: it has {leaf.dtype} coefficients")
    parts = getattr(value, "warps", None)
    if parts is not None and isinstance(parts, (tuple, list)):  # a Composition
        for i, part in enumerate(parts):
            warp(part, d, dtype, f"{name}.warps[{i}]")
        return
    known = getattr(value, "ctrl_nd", getattr(value, "linear_dd", None))
    if known is not None and hasattr(known, "shape"):  # splines and affine maps
        if known.shape[-1] != d:
            raise ValueError(f"{name} is a {known.shape[-1]}-D warp, the points are {d}-D")
        return
    probe = jax.ShapeDtypeStruct((1, d), dtype)
    try:
        out = jax.eval_shape(value, probe)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError,
            jax.errors.TracerBoolConversionError, jax.errors.TracerIntegerConversionError):
        return  # a NumPy (non-traceable) warp: it cannot be checked abstractly; it is just called
    except Exception as err:  # noqa: BLE001 - any other failure means a mismatched warp
        raise ValueError(f"{name} cannot be applied to {d}-D points: {str(err).splitlines()[0]}"
                         ) from err
    if getattr(out, "shape", None) != (1, d):
        raise ValueError(f"{name} maps (m, {d}) points to {getattr(out, 'shape', out)}, "
                         f"not (m, {d}): the warp and the points differ in dimension")


def memory_limit() -> int:
    """Bytes one dense request may use: ``TPSN_JAX_MEMORY_LIMIT`` if set, else the device's
    memory (accelerators: XLA's ``bytes_limit``; CPU: the host's physical memory, lowered to
    the process's address-space / data limits (``ulimit -v`` / ``-d``) and the cgroup's
    memory limit (containers) where those are smaller)."""
    env = os.environ.get("TPSN_JAX_MEMORY_LIMIT")
    if env:
        try:
            return int(float(env))
        except ValueError:
            raise ValueError(f"TPSN_JAX_MEMORY_LIMIT must be a number of bytes, got {env!r}")
    try:
        stats = jax.devices()[0].memory_stats() or {}
        if stats.get("bytes_limit"):
            return int(stats["bytes_limit"])
    except Exception:  # noqa: BLE001 - CPU devices have no stats
        pass
    try:
        limit = int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        limit = 1 << 62
    return min([limit] + _process_caps())


_CGROUP_FILES = ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes")


def _process_caps() -> list:
    """The soft address-space and data rlimits and the cgroup memory limit, where set."""
    caps = []
    try:
        import resource  # noqa: PLC0415 (POSIX only)

        for which in ("RLIMIT_AS", "RLIMIT_DATA"):
            soft = resource.getrlimit(getattr(resource, which))[0]
            if soft not in (resource.RLIM_INFINITY, -1) and soft > 0:
                caps.append(int(soft))
    except (ImportError, AttributeError, ValueError, OSError):  # pragma: no cover
        pass
    for path in _CGROUP_FILES:
        try:
            with open(path) as fh:
                text = fh.read().strip()
        except OSError:
            continue
        if text.isdigit() and 0 < int(text) < (1 << 60):
            caps.append(int(text))
    return caps


def dense_memory(nbytes: float, what: str, hint: str) -> None:
    """Raises ``MemoryError`` before allocating when a dense request exceeds :func:`memory_limit`."""
    limit = memory_limit()
    if nbytes > limit:
        raise MemoryError(f"{what} needs about {nbytes / 2**30:.3g} GiB of dense arrays, more "
                          f"than the {limit / 2**30:.3g} GiB available; {hint}")
