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
    """

    points: jax.Array
    mask: jax.Array
    sites: Optional[jax.Array] = None
    normals: Optional[jax.Array] = None
    normal_mask: Optional[jax.Array] = None

    @classmethod
    def create(cls, points, normals=None, *, sites=None, mask=None, normal_mask=None) -> "Cloud":
        """A cloud from arrays; ``normals`` without ``sites`` are one per point.

        Host inputs stay NumPy arrays with their dtypes (``tpsn_jax.register``
        validates and converts them once); JAX inputs (also traced ones)
        stay JAX.  Only the default masks (all True) and ``sites`` (the
        points) are filled in.
        """
        xp = jnp if any(isinstance(a, jax.Array) for a in (points, normals, sites, mask,
                                                            normal_mask)) else np
        points = _array(xp, points, "points")
        if points.ndim < 2:
            raise ValueError(f"points must be (n, d) (or batched (..., n, d)), got shape "
                             f"{tuple(points.shape)}")
        n = points.shape[-2]
        mask = xp.ones(points.shape[:-1], bool) if mask is None else _array(xp, mask, "mask")
        if normals is None:
            if sites is not None or normal_mask is not None:
                raise ValueError("sites and normal_mask need normals")
            return cls(points, mask)
        normals = _array(xp, normals, "normals")
        if sites is None:
            if normals.shape[-2:] != points.shape[-2:]:
                raise ValueError(f"normals without sites must be one per point, shape "
                                 f"{tuple(points.shape)}, got {tuple(normals.shape)}")
            sites = points
        sites = _array(xp, sites, "sites")
        normal_mask = (xp.ones(sites.shape[:-1], bool) if normal_mask is None
                       else _array(xp, normal_mask, "normal_mask"))
        return cls(points, mask, sites, normals, normal_mask)

    @property
    def dim(self) -> int:
        """Spatial dimension ``d``."""
        return int(self.points.shape[-1])

    @property
    def has_normals(self) -> bool:
        """True when the cloud carries normal sites."""
        return self.normals is not None


def _array(xp, value, name: str):
    try:
        return xp.asarray(value)
    except Exception as err:  # ragged lists, objects, strings for JAX
        raise TypeError(f"{name} must be an array, got {type(value).__name__}") from err
