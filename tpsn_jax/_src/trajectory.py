r"""Warping demonstrations: positions, orientations, poses, forces and torques.

A *warp* is any object with ``__call__((m, d)) -> (m, d)``; if it also has
``.jacobian((m, d)) -> (m, d, d)`` that is used, otherwise the Jacobian comes
from ``jax.jacfwd`` of the call (so plain functions work too).  Splines
(:class:`~tpsn_jax.ThinPlateSpline`, :class:`~tpsn_jax.TPSNSpline`),
:class:`AffineMap` and :class:`Composition` are warps.

* Positions map as ``f(p_t)``.
* Orientations map as ``J_f(p_t) R_t`` followed by orthonormalisation:
  ``"cross"`` (the reference's default: the third column keeps its direction
  exactly, ``y' = z' x (M e_x)``, ``x' = y' x z'``), ``"svd"`` (the nearest
  rotation ``U diag(1, 1, det(U V^T)) V^T``: never a reflection) or ``None``
  (the raw ``J R``).
* Forces and torques map as tangent vectors, ``J_f(p_t) u_t`` at the original
  gripper positions (seed 001 eq. 2.4).

Every function takes leading batch/time axes: ``(..., m, d)`` points,
``(..., d + 1, d + 1)`` poses.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional, Sequence

import jax
import jax.numpy as jnp

from tpsn_jax._src.linalg import einsum, mm


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AffineMap:
    """The warp ``x -> B x + c``.

    Attributes:
      linear_dd: ``(d, d)`` matrix ``B``.
      translation_d: ``(d,)`` vector ``c``.
    """

    linear_dd: jax.Array
    translation_d: jax.Array

    def __call__(self, p_md):
        p_md = jnp.asarray(p_md)
        return einsum("ga,...a->...g", self.linear_dd, p_md) + self.translation_d

    def jacobian(self, p_md):
        p_md = jnp.asarray(p_md)
        return jnp.broadcast_to(self.linear_dd, p_md.shape + (p_md.shape[-1],))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Composition:
    """Warps applied in order: ``Composition((f, g))(p) = g(f(p))``.

    The Jacobian is the chain rule ``J_g(f(p)) J_f(p)`` of the parts' Jacobians.
    """

    warps: Sequence[Any]

    def __call__(self, p_md):
        out = jnp.asarray(p_md)
        for warp in self.warps:
            out = warp(out)
        return out

    def jacobian(self, p_md):
        p = jnp.asarray(p_md)
        jac = None
        for warp in self.warps:
            j = warp_jacobian(warp, p)
            jac = j if jac is None else einsum("...ga,...ab->...gb", j, jac)
            p = warp(p)
        return jac


def compose(*warps) -> Composition:
    """``compose(f, g)`` is the warp ``p -> g(f(p))`` (apply ``f`` first)."""
    if not warps:
        raise ValueError("compose needs at least one warp")
    return Composition(tuple(warps))


def _points(points, name="points", *, warp):
    """Checks ``(..., d)`` points and that ``warp`` is a ``d``-D warp."""
    from tpsn_jax._src import validate

    points = validate.array(points, name)
    if points.ndim < 1 or points.shape[-1] not in (2, 3):
        raise ValueError(f"{name} must be (..., d) with d in (2, 3), got {tuple(points.shape)}")
    validate.warp(warp, points.shape[-1], points.dtype)
    return points


def warp_jacobian(warp, points) -> jax.Array:
    """Jacobian of any warp at ``(..., d)`` points: ``(..., d, d)``, ``J[g, a] = df_g/dx_a``.

    Uses ``warp.jacobian`` when it exists, else ``jax.jacfwd`` of the call.
    """
    points = _points(points, warp=warp)
    if hasattr(warp, "jacobian"):
        return warp.jacobian(points)
    flat = points.reshape(-1, points.shape[-1])
    jac = jax.vmap(jax.jacfwd(lambda q: warp(q[None])[0]))(flat)
    return jac.reshape(points.shape + (points.shape[-1],))


def warp_points(warp, points) -> jax.Array:
    """``f(p)`` for ``(..., d)`` points (leading axes flattened for the warp)."""
    points = _points(points, warp=warp)
    flat = points.reshape(-1, points.shape[-1])
    return warp(flat).reshape(points.shape)


def warp_vectors(warp, points, vectors) -> jax.Array:
    """Tangent vectors (forces, torques, normals) pushed forward: ``J_f(p) u``.

    Args:
      warp: a warp (see module docstring).
      points: ``(..., d)`` application points *before* warping (the original
        gripper positions for demonstration forces).
      vectors: ``(..., d)`` vectors at those points.

    Returns:
      ``(..., d)`` warped vectors (not normalised).
    """
    return push_forward(warp, points, vectors, "vectors")


def push_forward(warp, points, vectors, name: str = "vectors") -> jax.Array:
    """:func:`warp_vectors` with the vectors' argument called ``name`` in its messages
    (``Registration.transform_normals`` calls them ``normals``)."""
    from tpsn_jax._src import validate

    points = _points(points, warp=warp)
    vectors = validate.array(vectors, name, dtype=points.dtype)
    if points.shape != vectors.shape:
        raise ValueError(f"{name} must have the same shape as points {points.shape}, got "
                         f"{vectors.shape}")
    flat = points.reshape(-1, points.shape[-1])
    jac = warp_jacobian(warp, flat)
    out = einsum("mga,ma->mg", jac, vectors.reshape(flat.shape))
    return out.reshape(vectors.shape)


def _normalize_or(v, scale, fallback):
    """``v / |v|``, or ``fallback`` where ``|v|`` is below rounding level relative to ``scale``."""
    dt = v.dtype
    norm2 = jnp.sum(v * v, axis=-1, keepdims=True)
    tol = float(jnp.finfo(dt).eps) ** 0.5
    floor = jnp.maximum((tol * scale) ** 2, jnp.finfo(dt).tiny)
    ok = norm2 > floor
    safe = jnp.where(ok, norm2, jnp.ones_like(norm2))
    return jnp.where(ok, v / jnp.sqrt(safe), fallback)


def orthonormalize_cross(m_dd, fallback_dd=None):
    """The reference's ``cross`` method: keep the direction of the last column exactly.

    3-D: ``z' = M e_z / |.|``, ``y' = z' x (M e_x) / |.|``, ``x' = y' x z'``.
    2-D: the second column keeps its direction, the first is its clockwise
    perpendicular.  Where a column is degenerate (zero, or parallel to the
    approach axis, up to rounding) the corresponding column of ``fallback_dd``
    (default identity; :func:`warp_poses` passes the demo's rotation) is used
    instead, so the result is always a rotation.
    """
    d = m_dd.shape[-1]
    eye = jnp.broadcast_to(jnp.eye(d, dtype=m_dd.dtype), m_dd.shape)
    fb = eye if fallback_dd is None else jnp.broadcast_to(fallback_dd, m_dd.shape)
    scale = jnp.sqrt(jnp.sum(m_dd * m_dd, axis=(-2, -1)))[..., None]
    one = jnp.ones_like(scale)
    if d == 2:
        y = _normalize_or(m_dd[..., :, 1], scale, fb[..., :, 1])
        x = jnp.stack([y[..., 1], -y[..., 0]], axis=-1)
        return jnp.stack([x, y], axis=-1)
    if d != 3:
        raise ValueError(f"orthonormalize_cross needs 2x2 or 3x3 matrices, got {m_dd.shape}")
    z = _normalize_or(m_dd[..., :, 2], scale, _normalize_or(fb[..., :, 2], one, eye[..., :, 2]))
    candidates = (m_dd[..., :, 0], fb[..., :, 0], fb[..., :, 1], eye[..., :, 0], eye[..., :, 1])
    y = jnp.cross(z, candidates[-1])
    for cand in reversed(candidates[:-1]):
        cand_scale = jnp.sqrt(jnp.sum(cand * cand, axis=-1, keepdims=True))
        y = _normalize_or(jnp.cross(z, cand), cand_scale, y)
    y = y - jnp.sum(y * z, axis=-1, keepdims=True) * z  # exact orthogonality after rounding
    y = y / jnp.sqrt(jnp.sum(y * y, axis=-1, keepdims=True))
    x = jnp.cross(y, z)
    return jnp.stack([x, y, z], axis=-1)


def nearest_rotation(m_dd):
    """Nearest rotation (Frobenius) by SVD, determinant fixed to +1: ``U diag(1, .., det) V^T``.

    Its derivative is undefined where singular values repeat (e.g. at any
    rotation); use ``"cross"`` when differentiating through pose warps.
    ``m_dd``: ``(..., d, d)`` finite matrices (checked when concrete).
    """
    from tpsn_jax._src import validate

    m_dd = validate.array(m_dd, "m_dd")
    if m_dd.ndim < 2 or m_dd.shape[-1] != m_dd.shape[-2]:
        raise ValueError(f"m_dd must be (..., d, d) square matrices, got {tuple(m_dd.shape)}")
    u, _, vt = jnp.linalg.svd(m_dd)
    det = jnp.linalg.det(mm(u, vt))
    d = m_dd.shape[-1]
    fix = jnp.concatenate([jnp.ones(m_dd.shape[:-2] + (d - 1,), m_dd.dtype),
                           jnp.sign(det)[..., None]], axis=-1)
    return mm(u * fix[..., None, :], vt)


ORTHOGONALIZE = ("cross", "svd", None)


def warp_poses(warp, poses, *, orthogonalize: Optional[str] = "cross") -> jax.Array:
    """Warps homogeneous poses: positions by ``f``, rotations by ``J_f R`` (orthonormalised).

    Args:
      warp: a warp (see module docstring).
      poses: ``(..., d + 1, d + 1)`` homogeneous transforms (gripper poses in
        the demonstration scene), ``d`` in {2, 3}.
      orthogonalize: ``"cross"`` (default, keeps the approach axis = last
        rotation column), ``"svd"`` (nearest rotation, det +1) or ``None``
        (raw ``J_f(p) R``, not a rotation).

    Returns:
      ``(..., d + 1, d + 1)`` warped poses.

    >>> import numpy as np
    >>> shift = AffineMap(jnp.eye(3), jnp.array([0.1, 0.0, 0.0]))
    >>> float(warp_poses(shift, jnp.eye(4))[0, 3])
    0.1
    """
    if orthogonalize not in ORTHOGONALIZE:
        raise ValueError(f"orthogonalize must be one of {ORTHOGONALIZE}, got {orthogonalize!r}")
    from tpsn_jax._src import validate

    poses = validate.array(poses, "poses")
    if poses.ndim < 2 or poses.shape[-1] != poses.shape[-2] or poses.shape[-1] not in (3, 4):
        raise ValueError(f"poses must be (..., 4, 4) or (..., 3, 3), got {poses.shape}")
    d = poses.shape[-1] - 1
    try:
        validate.warp(warp, d, poses.dtype)
    except ValueError as err:  # the poses' size is what disagrees with the warp: name them
        raise ValueError(f"poses of shape {tuple(poses.shape)} are {d}-D poses "
                         f"({d + 1} x {d + 1} homogeneous), which do not fit the warp: {err}"
                         ) from None
    rot = poses[..., :d, :d]
    pos = poses[..., :d, d]
    new_pos = warp_points(warp, pos)
    jac = warp_jacobian(warp, pos.reshape(-1, d)).reshape(pos.shape + (d,))
    m = einsum("...ga,...ab->...gb", jac, rot)
    if orthogonalize == "cross":
        m = orthonormalize_cross(m, rot)
    elif orthogonalize == "svd":
        m = nearest_rotation(m)
    top = jnp.concatenate([m, new_pos[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.eye(d + 1, dtype=poses.dtype)[d], poses.shape[:-2] + (d + 1,))
    return jnp.concatenate([top, bottom[..., None, :]], axis=-2)
