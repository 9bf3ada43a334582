"""2-D toy shapes of the paper's Fig. 2: outlines sampled with points and normals.

Points lie on the outline's straight segments, evenly spaced with (about)
``spacing`` between neighbours and a point at every vertex (no duplicates);
normal sites lie midway between adjacent points with the outward normal of
their segment (the paper's construction).  Coordinates are in the paper's
"units"; :func:`fig2_scenes` returns them scaled by ``unit`` (default 0.01, so
the 2.5-unit spacing becomes 2.5 cm and the reference's metre-scale defaults
apply).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Outline(NamedTuple):
    """A sampled outline.

    Attributes:
      points: ``(n, 2)`` points on the outline.
      sites: ``(k, 2)`` normal sites (midpoints of adjacent points).
      normals: ``(k, 2)`` unit outward normals at the sites.
      corners: ``(c, 2)`` the polygon vertices flagged as corners.
      corner_index: ``(c,)`` index of each corner in ``points``.
    """

    points: np.ndarray
    sites: np.ndarray
    normals: np.ndarray
    corners: np.ndarray
    corner_index: np.ndarray


def sample_polygon(vertices, spacing=2.5, corner_angle_deg=20.0) -> Outline:
    """Samples a closed polygon (vertices in counter-clockwise order).

    Args:
      vertices: ``(v, 2)`` polygon vertices, counter-clockwise.
      spacing: target distance between neighbouring points along a segment.
      corner_angle_deg: a vertex whose direction change exceeds this is a corner.
    """
    verts = np.asarray(vertices, float)
    pts, sites, nrms, corner_idx = [], [], [], []
    count = len(verts)
    for i in range(count):
        a, b = verts[i], verts[(i + 1) % count]
        prev = verts[i - 1]
        t_in, t_out = a - prev, b - a
        turn = np.degrees(np.arccos(np.clip(np.dot(t_in, t_out) /
                                            (np.linalg.norm(t_in) * np.linalg.norm(t_out)), -1, 1)))
        if turn > corner_angle_deg:
            corner_idx.append(len(pts))
        length = np.linalg.norm(b - a)
        steps = max(1, int(round(length / spacing)))
        seg = a + np.linspace(0.0, 1.0, steps + 1)[:-1, None] * (b - a)
        tangent = (b - a) / length
        normal = np.array([tangent[1], -tangent[0]])  # outward for counter-clockwise order
        for j in range(steps):
            pts.append(seg[j])
            nxt = seg[j + 1] if j + 1 < steps else b
            sites.append(0.5 * (seg[j] + nxt))
            nrms.append(normal)
    points = np.asarray(pts)
    corner_index = np.asarray(corner_idx, int)
    return Outline(points, np.asarray(sites), np.asarray(nrms), points[corner_index], corner_index)


def circle_polygon(centre, radius, spacing=2.5):
    """Counter-clockwise polygon approximating a circle with edges about ``spacing`` long."""
    count = max(8, int(round(2 * np.pi * radius / spacing)))
    ang = np.linspace(0.0, 2 * np.pi, count, endpoint=False)
    return np.stack([centre[0] + radius * np.cos(ang), centre[1] + radius * np.sin(ang)], 1)


def merge(*outlines: Outline) -> Outline:
    """Concatenates outlines into one scene (corner indices shifted)."""
    offset, idx = 0, []
    for o in outlines:
        idx.append(o.corner_index + offset)
        offset += len(o.points)
    return Outline(*(np.concatenate([getattr(o, f) for o in outlines]) for f in
                     ("points", "sites", "normals", "corners")), np.concatenate(idx))


def vase(width=1.0, neck=1.0, height=1.0):
    """A vase outline (counter-clockwise), deformable by body width, neck width and height."""
    right = np.array([[10, 0], [18 * width, 14 * height], [18 * width, 26 * height],
                      [6 * neck, 40 * height], [6 * neck, 46 * height], [11 * neck, 52 * height]],
                     float)
    left = right[::-1] * [-1.0, 1.0]
    return np.concatenate([right, left])


def fig2_scenes(unit=0.01, spacing=2.5):
    """The two scenes of Fig. 2 as ``dict(name=(source Outline, target Outline))``.

    * ``"vase"``: a vase and a deformed vase (wider body, narrower and taller
      neck): different numbers of points and normals, corners correspond.
    * ``"square_circle"``: a square and a circle above it; in the target the
      circle has moved sideways relative to the square.
    """
    scale = lambda o: Outline(o.points * unit, o.sites * unit, o.normals, o.corners * unit,
                              o.corner_index)
    square = np.array([[0, 0], [20, 0], [20, 20], [0, 20]], float)
    src_sc = merge(sample_polygon(square, spacing), sample_polygon(circle_polygon((10, 36), 8), spacing))
    tgt_sc = merge(sample_polygon(square + [5, -2], spacing),
                   sample_polygon(circle_polygon((21, 33), 8), spacing))
    src_vase = sample_polygon(vase(), spacing)
    tgt_vase = sample_polygon(vase(width=1.3, neck=0.7, height=1.15), spacing)
    return {"vase": (scale(src_vase), scale(tgt_vase)),
            "square_circle": (scale(src_sc), scale(tgt_sc))}
