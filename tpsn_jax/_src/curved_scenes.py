r"""Curved-table scenes of the TPSN-RPM paper (Lee, Goldstein, Barratt, Abbeel, ICRA 2015) §V-C: a rope and a towel on a flat or sinusoidal table.

Pure NumPy geometry (no simulator): the table surface, object layouts that
lie on it, the observation a camera and the paper's preprocessing would give,
and the demonstrated grasp trajectories.  The protocol that fixes every
number here is in :mod:`tpsn_jax.sim.curved_table`.

Frame: the PR2's ``base_footprint`` (x forward, y left, z up, metres), as in
the insertion scene.  The table top is

.. math:: z(y) = z_0 + A \cos(\pi (y - y_c) / P),

the top of a sinusoid of amplitude ``A`` and half period ``P`` whose crest
runs along x at ``y = y_c``; ``A = 0`` is the flat demonstration table.  The
surface is developable (it is curved in y only), so an object is laid out in
*developed* coordinates ``(x, s)``, ``s`` the arc length along the surface
from the crest, and mapped onto the table without stretching: a rope keeps
its length and a towel its shape, and both conform to the table exactly.

Objects:

* rope: a chain of ``ROPE_SEGMENTS`` straight segments of ``ROPE_SEGMENT``
  (``ROPE_RADIUS`` thick), its axis ``ROPE_RADIUS`` above the surface;
  layouts are smooth random planar curves (:func:`rope_layout`);
* towel: a rectangle in one of three states of the folding task (flat,
  folded in half, folded in thirds: :data:`TOWEL_STAGES`), its top
  ``layers * TOWEL_LAYER`` above the surface.

Observations (:func:`observe`): the object's visible surface sampled densely
(the colour-filtered object cloud), the table's visible surface (points under
the object are occluded), PCA normals of the table points oriented towards
the camera, normal sites = table points within ``site_radius`` of any object
point, then voxel downsampling of the object points and of the sites with
their normals.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple, Optional

import numpy as np

from tpsn_jax._src import clouds

TABLE_TOP = 0.77  # flat table height (m), the insertion scene's
CREST_Y = -0.15  # the crest line y = y_c (in front of the right arm)
WORK_X = 0.57  # centre of the workspace along x (m): top grasps up to x = 0.75 are in reach
CAMERA = (0.05, 0.0, 1.55)  # the PR2 head camera, for the normals' orientation

ROPE_RADIUS = 0.006
ROPE_SEGMENT = 0.025
ROPE_SEGMENTS = 24  # a 60 cm rope
ROPE_GRASP_FRACTION = 0.2  # the demonstrated grasp, a fifth of the rope from an end

TOWEL_LAYER = 0.003  # thickness of one towel layer (m)
# (width along x, depth along s, layers, grasped corner in the towel frame) per task stage:
# flat (fold in half), folded in half (fold one third), folded in thirds (fold the last third)
TOWEL_STAGES = ((0.30, 0.42, 1, (1.0, 1.0)), (0.30, 0.21, 2, (-1.0, 1.0)),
                (0.20, 0.21, 3, (1.0, -1.0)))
TOWEL_CORNER_INSET = 0.015  # the grasp point lies this far inside the corner, on its bisector

# gripper geometry shared with the simulator (tool frame: z = approach, x = closing axis)
FINGER_HALF = (0.004, 0.008, 0.015)  # closing, width, length (m)
FINGER_GAP = 0.040  # inner faces apart when open
TIP_AHEAD = 0.005  # the fingertips lie this far beyond the tool point along the approach
TIP_CLEARANCE = 0.001  # demonstrated fingertip height above the table at the grasp
APPROACH = 0.10  # the pre-grasp pose is this far back along the approach
LIFT = 0.10  # the lift after closing (m)
CONTROL_DT = 0.05  # waypoint period of the demonstrations (20 Hz)
# demonstration timing in waypoints: descend, hold, close, lift, hold
PHASES = (10, 2, 6, 10, 4)


@dataclasses.dataclass(frozen=True)
class Table:
    """The table top ``z = top + A cos(pi (y - crest_y) / P)`` (hashable).

    Attributes:
      amplitude: ``A`` (m); 0 is the flat demonstration table.
      half_period: ``P`` (m).
      crest_y: ``y_c`` (m).
      top: ``z_0`` (m).
    """

    amplitude: float = 0.0
    half_period: float = 0.3144
    crest_y: float = CREST_Y
    top: float = TABLE_TOP

    def height(self, y):
        """Surface height ``(...)`` at ``y`` ``(...)`` (m)."""
        u = np.pi * (np.asarray(y, float) - self.crest_y) / self.half_period
        return self.top + self.amplitude * np.cos(u)

    def slope(self, y):
        """``dz/dy`` ``(...)``."""
        u = np.pi * (np.asarray(y, float) - self.crest_y) / self.half_period
        return -self.amplitude * np.pi / self.half_period * np.sin(u)

    def normal(self, y):
        """Unit upward surface normals ``(..., 3)`` at ``y``."""
        g = self.slope(y)
        n = np.stack([np.zeros_like(g), -g, np.ones_like(g)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def tilt_deg(self, y):
        """Angle ``(...)`` between the surface normal and the vertical (degrees)."""
        return np.degrees(np.arctan(np.abs(self.slope(y))))

    def y_of_arc(self, s):
        """``y`` ``(...)`` at arc length ``s`` from the crest (m, signed)."""
        ys, arc = _arc_table(self)
        return np.interp(np.asarray(s, float), arc, ys)

    def arc_of_y(self, y):
        """Arc length ``(...)`` from the crest to ``y`` (m, signed)."""
        ys, arc = _arc_table(self)
        return np.interp(np.asarray(y, float), ys, arc)

    def developed_to_world(self, xs, height=0.0):
        """Maps developed ``(..., 2)`` coordinates ``(x, s)`` onto the table.

        Args:
          xs: ``(..., 2)`` developed coordinates (m).
          height: distance above the surface along its normal (m), scalar or ``(...)``.

        Returns:
          ``(..., 3)`` world points.
        """
        xs = np.asarray(xs, float)
        y = self.y_of_arc(xs[..., 1])
        base = np.stack([xs[..., 0], y, self.height(y)], axis=-1)
        return base + np.asarray(height, float)[..., None] * self.normal(y)


@functools.lru_cache(maxsize=256)
def _arc_table(table: Table):
    ys = table.crest_y + np.linspace(-0.8, 0.8, 16001)
    g = table.slope(ys)
    ds = np.sqrt(1.0 + g * g)
    arc = np.concatenate([[0.0], np.cumsum(0.5 * (ds[1:] + ds[:-1]) * np.diff(ys))])
    arc -= np.interp(table.crest_y, ys, arc)
    return ys, arc


# ---- objects ----------------------------------------------------------------------------------
class Scene(NamedTuple):
    """One scene: a table and an object lying on it.

    Attributes:
      task: ``"rope"`` or ``"towel"``.
      table: the :class:`Table`.
      layout: rope: ``(ROPE_SEGMENTS + 1, 2)`` developed node coordinates;
        towel: ``(5,)`` = centre x, centre s, yaw (rad), width, depth.
      stage: towel stage index into :data:`TOWEL_STAGES` (rope: 0).
    """

    task: str
    table: Table
    layout: np.ndarray
    stage: int = 0


def _segments_clear(nodes, min_gap):
    """True if no two non-adjacent rope nodes come closer than ``min_gap``."""
    d = np.linalg.norm(nodes[:, None] - nodes[None, :], axis=-1)
    idx = np.arange(len(nodes))
    far = np.abs(idx[:, None] - idx[None, :]) >= 3
    return bool(np.all(d[far] >= min_gap))


def rope_layout(rng: np.random.Generator, *, centre=(WORK_X, 0.0), spread=0.04,
                half_box=(0.18, 0.26)) -> np.ndarray:
    """A random smooth rope layout in developed coordinates.

    The heading along the rope is ``phi_0 + sum_j a_j sin(j pi t + psi_j)``
    (``t`` in [0, 1], three modes of decreasing amplitude: a gentle arc, an S,
    a wiggle), ``phi_0`` uniform; the centroid is placed uniformly within
    ``spread`` of ``centre``.  Layouts that come closer to themselves than
    three rope radii or leave the box ``centre +- half_box`` (x, s) are redrawn.

    Returns:
      ``(ROPE_SEGMENTS + 1, 2)`` node coordinates ``(x, s)`` (m).
    """
    amps = np.array([1.8, 0.9, 0.4])
    for _ in range(1000):
        phi0 = rng.uniform(0.0, 2 * np.pi)
        a = rng.uniform(-1.0, 1.0, 3) * amps
        psi = rng.uniform(0.0, 2 * np.pi, 3)
        t = (np.arange(ROPE_SEGMENTS) + 0.5) / ROPE_SEGMENTS
        phi = phi0 + np.sum(a[:, None] * np.sin(np.pi * np.arange(1, 4)[:, None] * t + psi[:, None]),
                            axis=0)
        steps = ROPE_SEGMENT * np.stack([np.cos(phi), np.sin(phi)], axis=1)
        nodes = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
        nodes += np.asarray(centre, float) + rng.uniform(-spread, spread, 2) - nodes.mean(axis=0)
        if (np.all(np.abs(nodes - np.asarray(centre, float)) <= np.asarray(half_box, float))
                and _segments_clear(nodes, 3 * ROPE_RADIUS)):
            return nodes
    raise RuntimeError("no rope layout found")  # pragma: no cover


def drape_rope(table: Table, layout: np.ndarray) -> np.ndarray:
    """Re-spaces a rope layout's nodes so that its segments are ``ROPE_SEGMENT`` long on ``table``.

    On a curved table a segment straight in developed coordinates has a 3-D
    chord shorter than its developed length; the rope's links are rigid, so
    the nodes are walked along the developed curve (extended straight beyond
    its end) until each 3-D chord is ``ROPE_SEGMENT``.  Flat table: unchanged.

    Returns:
      ``(ROPE_SEGMENTS + 1, 2)`` developed node coordinates.
    """
    layout = np.asarray(layout, float)
    if table.amplitude == 0.0:
        return layout
    ext = layout[-1] + (layout[-1] - layout[-2]) * np.arange(1, 5)[:, None]
    path = np.concatenate([layout, ext])
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    ts = np.arange(0.0, cum[-1], 2e-4)
    dense = np.stack([np.interp(ts, cum, path[:, 0]), np.interp(ts, cum, path[:, 1])], axis=1)
    world = table.developed_to_world(dense, ROPE_RADIUS)
    out, i, node = [0.0], 0, world[0]
    for _ in range(ROPE_SEGMENTS):
        dist = np.linalg.norm(world[i:] - node, axis=1)
        j = i + int(np.argmax(dist >= ROPE_SEGMENT))
        # the chord length is monotone along the sample interval: bisect it for an exact chord
        lo, hi = 0.0, 1.0
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            p = world[j - 1] + mid * (world[j] - world[j - 1])
            lo, hi = (mid, hi) if np.linalg.norm(p - node) < ROPE_SEGMENT else (lo, mid)
        out.append(j - 1 + lo)
        node = world[j - 1] + lo * (world[j] - world[j - 1])
        i = j
    idx = np.asarray(out)
    return np.stack([np.interp(idx, np.arange(len(ts)), dense[:, 0]),
                     np.interp(idx, np.arange(len(ts)), dense[:, 1])], axis=1)


def towel_layout(rng: Optional[np.random.Generator], stage: int, *, centre=(WORK_X, 0.0),
                 shift=0.04, yaw_deg=20.0, scale=0.05) -> np.ndarray:
    """A towel pose and size in developed coordinates: ``(5,)`` = x, s, yaw, width, depth.

    ``rng=None`` gives the nominal towel of the stage (the demonstration):
    centred, axis-aligned.  Otherwise the centre moves uniformly within
    ``shift``, the yaw within ``yaw_deg`` and both sides scale by up to
    ``scale`` (relative).
    """
    w, h, _, _ = TOWEL_STAGES[stage]
    if rng is None:
        return np.array([centre[0], centre[1], 0.0, w, h])
    dx, ds = rng.uniform(-shift, shift, 2)
    yaw = np.radians(rng.uniform(-yaw_deg, yaw_deg))
    sw, sh = 1.0 + rng.uniform(-scale, scale, 2)
    return np.array([centre[0] + dx, centre[1] + ds, yaw, w * sw, h * sh])


def _towel_frame(layout):
    x, s, yaw = layout[:3]
    c, sn = np.cos(yaw), np.sin(yaw)
    return np.array([x, s]), np.array([[c, -sn], [sn, c]])


def _towel_local_to_developed(layout, uv):
    centre, rot = _towel_frame(layout)
    return centre + np.asarray(uv, float) @ rot.T


def object_height(scene: Scene) -> float:
    """Height of the object's top surface above the table (m)."""
    if scene.task == "rope":
        return 2 * ROPE_RADIUS
    return TOWEL_STAGES[scene.stage][2] * TOWEL_LAYER


def rope_nodes(scene: Scene) -> np.ndarray:
    """``(ROPE_SEGMENTS + 1, 3)`` world positions of the rope axis' nodes."""
    return scene.table.developed_to_world(scene.layout, ROPE_RADIUS)


def _polyline_at(nodes, fraction):
    """Point and unit tangent at an arc-length fraction of a polyline."""
    seg = np.linalg.norm(np.diff(nodes, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    target = fraction * cum[-1]
    i = int(np.clip(np.searchsorted(cum, target) - 1, 0, len(seg) - 1))
    frac = (target - cum[i]) / seg[i]
    tangent = (nodes[i + 1] - nodes[i]) / seg[i]
    return nodes[i] + frac * (nodes[i + 1] - nodes[i]), tangent


def grasp_targets(scene: Scene):
    """The object points a grasp is meant for, with their developed coordinates.

    Rope: the axis points a fifth of the rope from either end (the rope's
    ends cannot be told apart, so either is the intended grasp); towel: the
    stage's grasped corner, ``TOWEL_CORNER_INSET`` inside it on the bisector.

    Returns:
      ``(points (g, 3), developed (g, 2), closing (g, 2))``: world points at
      the tool point's demonstrated height (``TIP_AHEAD + TIP_CLEARANCE``
      above the surface), their developed coordinates, and the closing axis
      in developed coordinates (perpendicular to the rope, or across the
      corner's bisector).
    """
    height = TIP_AHEAD + TIP_CLEARANCE
    if scene.task == "rope":
        dev, closing = [], []
        for frac in (ROPE_GRASP_FRACTION, 1.0 - ROPE_GRASP_FRACTION):
            p, t = _polyline_at(scene.layout, frac)
            dev.append(p)
            closing.append(np.array([-t[1], t[0]]))
        dev = np.array(dev)
        return scene.table.developed_to_world(dev, height), dev, np.array(closing)
    corner = TOWEL_STAGES[scene.stage][3]
    width, depth = scene.layout[3], scene.layout[4]
    sign = np.asarray(corner, float)
    bisector = -sign / np.sqrt(2.0)  # pointing into the towel
    uv = sign * np.array([width / 2, depth / 2]) + TOWEL_CORNER_INSET * bisector
    _, rot = _towel_frame(scene.layout)
    dev = _towel_local_to_developed(scene.layout, uv[None])
    across = rot @ np.array([-bisector[1], bisector[0]])
    return scene.table.developed_to_world(dev, height), dev, across[None]


def developed_frame(table: Table, dev, closing_dev):
    """Tool rotation ``(3, 3)`` for a top grasp at developed point ``dev``.

    Columns: x = the closing axis (``closing_dev`` mapped into the surface's
    tangent plane), y = z cross x, z = the approach, ``-normal`` (into the
    table).  On the flat table the approach is straight down.
    """
    y = table.y_of_arc(dev[1])
    n = table.normal(y)
    # a developed direction (dx, ds) is the world tangent (dx, ds cos, ds sin) of the surface
    t_s = np.array([0.0, n[2], -n[1]])  # unit tangent along increasing s
    c = closing_dev[0] * np.array([1.0, 0.0, 0.0]) + closing_dev[1] * t_s
    c /= np.linalg.norm(c)
    z = -n
    return np.stack([c, np.cross(z, c), z], axis=1)


# ---- demonstrations ---------------------------------------------------------------------------
class Demonstration(NamedTuple):
    """A demonstrated grasp on the flat table.

    Attributes:
      scene: the demonstration :class:`Scene`.
      poses: ``(W, 4, 4)`` tool poses at ``CONTROL_DT`` (z axis = approach).
      grasp_index: waypoint of the grasp pose (fingers close after it).
      close_index: waypoint where the fingers start closing.
      lift_index: waypoint where the lift starts.
    """

    scene: Scene
    poses: np.ndarray
    grasp_index: int
    close_index: int
    lift_index: int


def grasp_trajectory(grasp_44: np.ndarray, lift_dir=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Waypoints of a grasp: descend along the approach, hold, close, lift, hold.

    Args:
      grasp_44: the grasp pose (tool point at the grasp, z = approach).
      lift_dir: lift direction (world; the demonstrations lift straight up).

    Returns:
      ``(W, 4, 4)`` poses, ``W = sum(PHASES) + 1``.
    """
    descend, hold, close, lift, rest = PHASES
    a = grasp_44[:3, 2]
    g = grasp_44[:3, 3]
    pos = [g - APPROACH * (1 - i / descend) * a for i in range(descend)]
    pos += [g] * (hold + close + 1)
    up = np.asarray(lift_dir, float) / np.linalg.norm(lift_dir)
    pos += [g + LIFT * (i + 1) / lift * up for i in range(lift)]
    pos += [pos[-1]] * rest
    out = np.tile(grasp_44, (len(pos), 1, 1))
    out[:, :3, 3] = np.asarray(pos)
    return out


def demonstration(scene: Scene, target: int = 0) -> Demonstration:
    """The demonstrated grasp of ``scene`` (flat table): top grasp of grasp target ``target``."""
    pts, dev, closing = grasp_targets(scene)
    rot = developed_frame(scene.table, dev[target], closing[target])
    grasp = np.eye(4)
    grasp[:3, :3] = rot
    grasp[:3, 3] = pts[target]
    poses = grasp_trajectory(grasp)
    descend, hold, close, lift, _ = PHASES
    return Demonstration(scene, poses, descend, descend + hold, descend + hold + close)


def rope_library(count: int, seed: int = 0):
    """``count`` rope demonstrations on the flat table (seeded, distinct layouts)."""
    rng = np.random.default_rng(seed)
    flat = Table(0.0)
    return [demonstration(Scene("rope", flat, rope_layout(rng))) for _ in range(count)]


def towel_demos():
    """The three towel demonstrations on the flat table, one per stage of the folding task."""
    flat = Table(0.0)
    return [demonstration(Scene("towel", flat, towel_layout(None, k), k))
            for k in range(len(TOWEL_STAGES))]


# ---- observation ------------------------------------------------------------------------------
class Observation(NamedTuple):
    """What the registration sees of a scene.

    Attributes:
      points: ``(n, 3)`` object points after voxel downsampling.
      sites: ``(k, 3)`` normal sites (table points near the object), downsampled.
      normals: ``(k, 3)`` unit PCA normals of the table at the sites (towards the camera).
      ambiguous: number of site normals whose sign the camera rule does not decide.
      dense_points: ``(N, 3)`` the object cloud before downsampling.
    """

    points: np.ndarray
    sites: np.ndarray
    normals: np.ndarray
    ambiguous: int
    dense_points: np.ndarray


def object_cloud(scene: Scene, spacing: Optional[float] = None) -> np.ndarray:
    """The object's surface as a camera above sees it, sampled every ``spacing`` (m;
    default 5 mm along the rope, 1 cm over the towel: a third of its voxel or less)."""
    if spacing is None:
        spacing = 0.005 if scene.task == "rope" else 0.01
    table = scene.table
    if scene.task == "rope":
        nodes2 = scene.layout
        seg = np.linalg.norm(np.diff(nodes2, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        ts = np.arange(0.0, cum[-1] + 1e-9, spacing)
        dev = np.stack([np.interp(ts, cum, nodes2[:, 0]), np.interp(ts, cum, nodes2[:, 1])], 1)
        tang = np.gradient(dev, axis=0)
        tang /= np.linalg.norm(tang, axis=1, keepdims=True)
        side = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
        pts = []
        for ang in np.radians([-60.0, -30.0, 0.0, 30.0, 60.0]):
            # a ring point of the rope's cross-section: sideways in the surface, up along the normal
            d = dev + ROPE_RADIUS * np.sin(ang) * side
            pts.append(table.developed_to_world(d, ROPE_RADIUS * (1.0 + np.cos(ang))))
        return np.concatenate(pts)
    width, depth = scene.layout[3], scene.layout[4]
    u = np.arange(-width / 2, width / 2 + 1e-9, spacing)
    v = np.arange(-depth / 2, depth / 2 + 1e-9, spacing)
    uv = np.stack(np.meshgrid(u, v, indexing="ij"), axis=-1).reshape(-1, 2)
    return table.developed_to_world(_towel_local_to_developed(scene.layout, uv),
                                    object_height(scene))


def _occluded(scene: Scene, dev):
    """``(m,)`` True where developed points lie under the object."""
    if scene.task == "rope":
        nodes = scene.layout
        a, b = nodes[:-1], nodes[1:]
        ab = b - a
        t = np.clip(np.einsum("mkd,kd->mk", dev[:, None] - a[None], ab) / np.sum(ab * ab, 1), 0, 1)
        near = a[None] + t[..., None] * ab[None]
        return np.min(np.linalg.norm(dev[:, None] - near, axis=-1), axis=1) < ROPE_RADIUS
    centre, rot = _towel_frame(scene.layout)
    uv = (dev - centre) @ rot
    return (np.abs(uv[:, 0]) <= scene.layout[3] / 2) & (np.abs(uv[:, 1]) <= scene.layout[4] / 2)


def table_cloud(scene: Scene, spacing: float = 0.01, margin: float = 0.12) -> np.ndarray:
    """The visible table around the object: a ``spacing`` grid (developed coordinates)
    over the object's bounding box grown by ``margin``, minus the points under the object."""
    obj_dev = _object_developed(scene)
    lo, hi = obj_dev.min(axis=0) - margin, obj_dev.max(axis=0) + margin
    x = np.arange(lo[0], hi[0] + 1e-9, spacing)
    s = np.arange(lo[1], hi[1] + 1e-9, spacing)
    dev = np.stack(np.meshgrid(x, s, indexing="ij"), axis=-1).reshape(-1, 2)
    dev = dev[~_occluded(scene, dev)]
    return scene.table.developed_to_world(dev, 0.0)


def _object_developed(scene: Scene):
    if scene.task == "rope":
        return scene.layout
    width, depth = scene.layout[3], scene.layout[4]
    corners = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]) * np.array([width, depth]) / 2
    return _towel_local_to_developed(scene.layout, corners)


def voxel_size(task: str) -> float:
    """The object cloud's voxel size (m): rope 2.5 cm, towel 3.5 cm (see the protocol)."""
    return {"rope": 0.025, "towel": 0.035}[task]


def observe(scene: Scene, *, object_voxel: Optional[float] = None, normal_radius: float = 0.05,
            site_radius: float = 0.05, site_voxel: float = 0.06) -> Observation:
    """The paper's observation of a scene (object points, normal sites, PCA normals).

    Args:
      scene: the :class:`Scene`.
      object_voxel: voxel size of the object points (default :func:`voxel_size`).
      normal_radius: PCA window radius of the table normals (m).
      site_radius: normal sites are table points within this distance of any
        object point (m).
      site_voxel: voxel size of the sites and their normals (m).

    Returns:
      :class:`Observation` (float64).
    """
    dense = object_cloud(scene)
    table = table_cloud(scene, margin=site_radius + normal_radius + 0.01)
    # only points within site_radius + normal_radius of the object enter a site's PCA window
    table = table[clouds.select_normal_sites(table, dense, site_radius + normal_radius)]
    est = clouds.estimate_normals(table, normal_radius, orient="viewpoint",
                                  viewpoint=np.asarray(CAMERA, float))
    near = clouds.select_normal_sites(table, dense, site_radius)
    sites = clouds.voxel_downsample(table[near], site_voxel, normals=est.normals[near])
    pts = clouds.voxel_downsample(dense, voxel_size(scene.task) if object_voxel is None
                                  else object_voxel)
    return Observation(pts, sites.points, sites.normals, int(np.sum(est.ambiguous[near])), dense)
