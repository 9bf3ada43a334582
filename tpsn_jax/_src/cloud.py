"""A point cloud with optional normal sites, as one pytree (numpy in, JAX inside)."""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Cloud:
    """Points, their validity mask and optional oriented normal sites (a pytree).

    A batch of clouds is a ``Cloud`` whose arrays have leading batch axes
    (padded to one size, the masks False on padding).

    Attributes:
      points: ``(n, d)`` coordinates, ``d`` in {2, 3}, any length unit.
      mask: ``(n,)`` bool, False on padded rows.
      sites: ``(k, d)`` points where a normal is known (often the points), or None.
      normals: ``(k, d)`` unit normals at ``sites``, or None.
      normal_mask: ``(k,)`` bool, False on padded normals, or None.
      weights: ``(n,)`` non-negative per-point weights ``omega_i`` of the
        known-correspondence fits (``"tps"``, ``"tpsn"``: the data term is
        ``sum_i omega_i |f(x_i) - y_i|^2``, a pair's weight is its source
        point's times its target point's), or None (all 1).  Weight 0 is the
        same as removing the point.  The RPM methods refuse weights: their
        objectives weight each point by its correspondence mass.
    """

    points: jax.Array
    mask: jax.Array
    sites: Optional[jax.Array] = None
    normals: Optional[jax.Array] = None
    normal_mask: Optional[jax.Array] = None
    weights: Optional[jax.Array] = None

    @classmethod
    def create(cls, points, normals=None, *, sites=None, mask=None, normal_mask=None,
               weights=None) -> "Cloud":
        """A cloud from arrays; ``normals`` without ``sites`` are one per point.

        Host inputs stay NumPy arrays with their dtypes (``tpsn_jax.register``
        validates and converts them once); JAX inputs (also traced ones)
        stay JAX.  Only the default masks (all True) and ``sites`` (the
        points) are filled in.  Shapes are checked here, batched or not:
        ``mask`` (and ``weights``) must be ``points.shape[:-1]``, ``sites`` ``(*b, k, d)`` with
        the points' batch axes ``b`` and ``d``, ``normals`` the shape of
        ``sites`` and ``normal_mask`` ``sites.shape[:-1]``; a mismatch is a
        ``ValueError`` naming the field and both shapes.
        """
        xp = jnp if any(isinstance(a, jax.Array) for a in (points, normals, sites, mask,
                                                            normal_mask, weights)) else np
        points = _array(xp, points, "points")
        if points.ndim < 2:
            raise ValueError(f"points must be (n, d) (or batched (..., n, d)), got shape "
                             f"{tuple(points.shape)}")
        mask = xp.ones(points.shape[:-1], bool) if mask is None else _array(xp, mask, "mask")
        weights = None if weights is None else _array(xp, weights, "weights")
        if normals is None:
            if sites is not None or normal_mask is not None:
                raise ValueError("sites and normal_mask need normals")
            check_fields(points, mask, weights=weights)
            return cls(points, mask, weights=weights)
        normals = _array(xp, normals, "normals")
        if sites is None:
            if normals.shape[-2:] != points.shape[-2:]:
                raise ValueError(f"normals without sites must be one per point, shape "
                                 f"{tuple(points.shape)}, got {tuple(normals.shape)}")
            sites = points
        sites = _array(xp, sites, "sites")
        normal_mask = (xp.ones(sites.shape[:-1], bool) if normal_mask is None
                       else _array(xp, normal_mask, "normal_mask"))
        check_fields(points, mask, sites, normals, normal_mask, weights=weights)
        return cls(points, mask, sites, normals, normal_mask, weights)

    @property
    def dim(self) -> int:
        """Spatial dimension ``d``."""
        return int(self.points.shape[-1])

    @property
    def has_normals(self) -> bool:
        """True when the cloud carries normal sites."""
        return self.normals is not None


def check_fields(points, mask, sites=None, normals=None, normal_mask=None, prefix: str = "",
                 lead=None, weights=None) -> None:
    """Raises ``ValueError`` unless every field has the shape the points imply.

    ``points`` is ``(*b, n, d)``: ``mask`` must be ``(*b, n)``, ``sites``
    ``(*b, k, d)``, ``normals`` the shape of ``sites`` and ``normal_mask``
    ``(*b, k)`` (``weights``, if any, ``(*b, n)``).  ``lead`` (optional) is the number of
    batch axes ``b`` the points must have.  Messages name the field (with ``prefix``, e.g.
    ``"source."``) and both shapes.
    """
    pts = tuple(np.shape(points))
    if len(pts) < 2 or (lead is not None and len(pts) != lead + 2):
        want = "(n, d)" if not lead else "(" + "b, " * lead + "n, d)"
        raise ValueError(f"{prefix}points must be {want}, got shape {pts}")
    batch, d = pts[:-2], pts[-1]

    def need(field, value, shape, ref_name, ref):
        got = tuple(np.shape(value))
        if got != tuple(shape):
            raise ValueError(f"{prefix}{field} must have shape {tuple(shape)} to match "
                             f"{prefix}{ref_name} of shape {tuple(ref)}, got {got}")

    need("mask", mask, pts[:-1], "points", pts)
    if weights is not None:
        need("weights", weights, pts[:-1], "points", pts)
    if normals is None:
        return
    site_shape = tuple(np.shape(sites))
    if len(site_shape) != len(pts) or site_shape[:-2] != batch or site_shape[-1] != d:
        raise ValueError(f"{prefix}sites must have shape ({''.join(f'{b}, ' for b in batch)}k, "
                         f"{d}) to match {prefix}points of shape {pts}, got {site_shape}")
    need("normals", normals, site_shape, "sites", site_shape)
    need("normal_mask", normal_mask, site_shape[:-1], "sites", site_shape)


def _array(xp, value, name: str):
    try:
        return xp.asarray(value)
    except Exception as err:  # ragged lists, objects, strings for JAX
        raise TypeError(f"{name} must be an array, got {type(value).__name__}") from err
