"""A point cloud with optional normal sites, as one pytree (numpy in, JAX inside)."""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp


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

        No value checks happen here (``tpsn_jax.register`` validates); the
        arrays are converted with ``jnp.asarray`` and default masks filled in.
        """
        points = jnp.asarray(points)
        if not jnp.issubdtype(points.dtype, jnp.floating):
            points = points.astype(jnp.zeros(()).dtype)
        n = points.shape[-2]
        mask = (jnp.ones(points.shape[:-1], bool) if mask is None
                else jnp.asarray(mask, bool))
        if normals is None:
            if sites is not None or normal_mask is not None:
                raise ValueError("sites and normal_mask need normals")
            return cls(points, mask)
        normals = jnp.asarray(normals, points.dtype)
        if sites is None:
            if normals.shape[-2] != n:
                raise ValueError(f"normals without sites must be one per point ({n}), got "
                                 f"shape {tuple(normals.shape)}")
            sites = points
        sites = jnp.asarray(sites, points.dtype)
        normal_mask = (jnp.ones(sites.shape[:-1], bool) if normal_mask is None
                       else jnp.asarray(normal_mask, bool))
        return cls(points, mask, sites, normals, normal_mask)

    @property
    def dim(self) -> int:
        """Spatial dimension ``d``."""
        return int(self.points.shape[-1])

    @property
    def has_normals(self) -> bool:
        """True when the cloud carries normal sites."""
        return self.normals is not None
