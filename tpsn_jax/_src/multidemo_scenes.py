"""Procedural scenes of the trajectory-aware registration experiments ("Learning Manipulation of Deformable Objects from Multiple Demonstrations", H. Lu, §3.4).

Both generators are deterministic in ``seed`` and return float64 NumPy arrays
in metres.  Clouds are padded to a common size with masks.

* :func:`box_pick_task`: an open box holding a bottle (cylinder) and a toy
  hammer (two boxes); every demo grasps the bottle; in the test scenes the
  hammer lies in a corner and the bottle elsewhere.
* :func:`towel_fold_task`: a towel sheet with a strip of tape across it;
  every demo grasps the towel's right edge and puts it down on the tape, whose
  position varies.
"""

from __future__ import annotations

import numpy as np

BOX = (0.50, 0.36, 0.12)  # inner length, width, wall height
BOTTLE_RADIUS, BOTTLE_HEIGHT = 0.035, 0.18
GRASP_HEIGHT = 0.09


def _grid(lo, hi, spacing):
    axes = [np.arange(a, b + 1e-9, spacing) if b > a else np.array([a]) for a, b in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(lo))


def box_cloud(spacing=0.05):
    """Floor and four walls of the open box (its floor centre at the origin)."""
    lx, ly, h = BOX
    floor = _grid((-lx / 2, -ly / 2, 0.0), (lx / 2, ly / 2, 0.0), spacing)
    walls = [_grid((-lx / 2, y, spacing), (lx / 2, y, h), spacing) for y in (-ly / 2, ly / 2)]
    walls += [_grid((x, -ly / 2 + spacing, spacing), (x, ly / 2 - spacing, h), spacing)
              for x in (-lx / 2, lx / 2)]
    return np.concatenate([floor] + walls)


def bottle_cloud(centre_xy, n_around=8, n_up=5):
    ang = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    z = np.linspace(0.02, BOTTLE_HEIGHT, n_up)
    a, zz = np.meshgrid(ang, z)
    pts = np.stack([centre_xy[0] + BOTTLE_RADIUS * np.cos(a.ravel()),
                    centre_xy[1] + BOTTLE_RADIUS * np.sin(a.ravel()), zz.ravel()], 1)
    return np.concatenate([pts, [[centre_xy[0], centre_xy[1], BOTTLE_HEIGHT]]])


def hammer_cloud(centre_xy, yaw):
    handle = _grid((-0.09, -0.0125, 0.0125), (0.05, 0.0125, 0.0125), 0.02)
    head = _grid((0.05, -0.04, 0.0), (0.09, 0.04, 0.04), 0.02)
    pts = np.concatenate([handle, head])
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return pts @ rot.T + [centre_xy[0], centre_xy[1], 0.0]


def _place(rng, taken, margin, min_gap):
    lx, ly, _ = BOX
    for _ in range(1000):
        p = rng.uniform([-lx / 2 + margin, -ly / 2 + margin], [lx / 2 - margin, ly / 2 - margin])
        if all(np.linalg.norm(p - q) > min_gap for q in taken):
            return p
    raise RuntimeError("could not place an object")


def _pad(clouds):
    n = max(len(c) for c in clouds)
    out = np.zeros((len(clouds), n, 3))
    mask = np.zeros((len(clouds), n), bool)
    for i, c in enumerate(clouds):
        out[i, : len(c)] = c
        out[i, len(c):] = c[0]
        mask[i, : len(c)] = True
    return out, mask


def _piecewise(keys, t_len):
    """Piecewise-linear ``(T, 3)`` path through ``[(step, point), ...]``."""
    traj = np.zeros((t_len, 3))
    for (t0, a), (t1, b) in zip(keys, keys[1:]):
        s = np.linspace(0, 1, t1 - t0 + 1)[:, None]
        traj[t0:t1 + 1] = a + s * (b - a)
    return traj


def pick_trajectory(target_xy, t_len=60, grasp_step=40, offsets=None):
    """Above the box -> above the bottle -> down to the grasp height -> lift.

    ``offsets`` (``(4, 3)``, optional) displaces the four key points (a demonstrator's
    variability); the path between them stays piecewise linear.
    """
    start = np.array([0.0, 0.0, 0.35])
    above = np.array([target_xy[0], target_xy[1], 0.28])
    grasp = np.array([target_xy[0], target_xy[1], GRASP_HEIGHT])
    lift = np.array([target_xy[0], target_xy[1], 0.35])
    if not 1 < grasp_step < t_len - 1:
        raise ValueError(f"grasp_step must lie inside the trajectory, got {grasp_step} of {t_len}")
    pts = np.stack([start, above, grasp, lift])
    if offsets is not None:
        pts = pts + np.asarray(offsets)
    return _piecewise(list(zip((0, grasp_step // 2, grasp_step, t_len - 1), pts)), t_len)


def box_pick_task(n_demos=5, n_tests=50, seed=0, t_len=60, grasp_step=40):
    """Demonstrations and test scenes of picking a bottle out of a box with a distractor.

    Returns:
      dict with ``demo_clouds (K, n, 3)``, ``demo_masks (K, n)``,
      ``demo_trajectories (K, T, 3)``, ``test_clouds (S, m, 3)``,
      ``test_masks (S, m)``, ``test_bottles (S, 2)`` (bottle axes),
      ``test_hammers (S, 2)``, ``grasp_step``, ``demo_bottles (K, 2)``.
    """
    rng = np.random.default_rng(seed)
    box = box_cloud()
    demo_clouds, trajs, demo_bottles = [], [], []
    for _ in range(n_demos):
        bottle = _place(rng, [], 0.07, 0.0)
        hammer = _place(rng, [bottle], 0.08, 0.15)
        demo_clouds.append(np.concatenate([box, bottle_cloud(bottle),
                                           hammer_cloud(hammer, rng.uniform(0, np.pi))]))
        trajs.append(pick_trajectory(bottle, t_len, grasp_step))
        demo_bottles.append(bottle)
    lx, ly, _ = BOX
    tests, bottles, hammers = [], [], []
    for _ in range(n_tests):
        corner = np.array([rng.choice([-1, 1]) * (lx / 2 - 0.08), rng.choice([-1, 1]) * (ly / 2 - 0.07)])
        bottle = _place(rng, [corner], 0.07, 0.18)
        tests.append(np.concatenate([box, bottle_cloud(bottle),
                                     hammer_cloud(corner, rng.uniform(0, np.pi))]))
        bottles.append(bottle)
        hammers.append(corner)
    dc, dm = _pad(demo_clouds)
    tc, tm = _pad(tests)
    return dict(demo_clouds=dc, demo_masks=dm, demo_trajectories=np.asarray(trajs),
                test_clouds=tc, test_masks=tm, test_bottles=np.asarray(bottles),
                test_hammers=np.asarray(hammers), grasp_step=grasp_step,
                demo_bottles=np.asarray(demo_bottles))


TOWEL = (0.68, 0.42)


def towel_cloud(tape_x, spacing=0.05, tape_points=9):
    """A towel on the table (its left edge at x = 0) and a tape strip across it at ``tape_x``."""
    lx, ly = TOWEL
    towel = _grid((0.0, -ly / 2, 0.0), (lx, ly / 2, 0.0), spacing)
    tape = np.stack([np.full(tape_points, tape_x), np.linspace(-ly / 2, ly / 2, tape_points),
                     np.full(tape_points, 0.01)], 1)
    return np.concatenate([towel, tape])


def fold_trajectory(tape_x, t_len=50, *, start=None, offsets=None):
    """Grasp the right edge, lift, carry it over and put it down on the tape.

    ``start`` (default ``(TOWEL[0], 0, 0)``) is the grasp point on the right edge; the fold
    ends at ``(tape_x, start_y)``.  ``offsets`` (``(4, 3)``, optional) displaces the key points.
    """
    lx, _ = TOWEL
    start = np.array([lx, 0.0, 0.0]) if start is None else np.asarray(start, float)
    lift, carry = int(round(0.3 * (t_len - 1))), int(round(0.7 * (t_len - 1)))
    pts = np.stack([start, [start[0], start[1], 0.15], [tape_x, start[1], 0.15],
                    [tape_x, start[1], 0.02]])
    if offsets is not None:
        pts = pts + np.asarray(offsets)
    return _piecewise(list(zip((0, lift, carry, t_len - 1), pts)), t_len)


def towel_fold_task(n_demos=5, n_tests=50, seed=0, t_len=50, tape_range=(0.2, 0.5)):
    """Demonstrations and test scenes of folding a towel's edge onto a tape mark.

    Returns:
      dict with ``demo_clouds``, ``demo_masks``, ``demo_trajectories``,
      ``test_clouds``, ``test_masks``, ``test_tapes (S,)`` (tape x positions)
      and ``demo_tapes (K,)``.
    """
    rng = np.random.default_rng(seed)
    tapes = rng.uniform(*tape_range, size=n_demos)
    demo_clouds = [towel_cloud(x) + rng.normal(scale=0.002, size=(1, 3)) * [1, 1, 0]
                   for x in tapes]
    trajs = [fold_trajectory(x, t_len) for x in tapes]
    test_tapes = rng.uniform(*tape_range, size=n_tests)
    tests = [towel_cloud(x) for x in test_tapes]
    dc, dm = _pad(demo_clouds)
    tc, tm = _pad(tests)
    return dict(demo_clouds=dc, demo_masks=dm, demo_trajectories=np.asarray(trajs),
                test_clouds=tc, test_masks=tm, test_tapes=test_tapes, demo_tapes=tapes)


# --------------------------------------------------------------------------------------------
# The "varied" row: the test distribution of the multiple-demonstrations document (H. Lu) §3.4, fixed before any run.
#
# Every choice below is written next to the sentence of that document it comes from (quoted), or
# marked "physical sense" where the document is silent.
#
# Observation (physical sense; "real-world scenes exhibit high variation in shape and color",
# §3 introduction): a depth camera on the robot's head, 0.6 m in front of the scene's long side
# and 0.8 m above the table, looking at the scene's centre.  Every surface is sampled densely
# (``_DENSE`` points per m^2), hidden points are removed with a z-buffer (angular pixels of
# ``_PIXEL`` rad; a point is seen if it is within ``_DEPTH_TOL`` of the nearest point of its
# pixel, so walls seen at grazing angles get sparser and objects cast shadows), the visible
# points are thinned at random to ``DENSITY`` points per m^2 and get isotropic Gaussian noise of
# ``NOISE`` (a structured-light sensor at about 1 m).
# --------------------------------------------------------------------------------------------

DENSITY = 700.0
NOISE = 0.002
_DENSE = 1.5e5
_PIXEL = 1.0 / 200.0
_DEPTH_TOL = 0.01
CAMERA_OFFSET = np.array([0.0, -0.6, 0.8])

# Box task ("pick and place from a box", §3.4.1).
#   "In every scene, there is a bottle or a toy hammer or both inside a box": every demo holds
#     the bottle (the demos pick it), and the hammer with probability 1/2; every test holds both.
#   "The demonstrations ... consisted of picking up a bottle from various locations inside the
#     box": demo bottles uniform over the floor, ``BOTTLE_CLEARANCE`` from the walls.
#   "when we placed the hammer in a corner and the bottle in the center of the box": in every
#     test the bottle axis is at the box centre and the hammer in one of the four corners
#     (chosen uniformly, any yaw, pushed into the corner with 1 cm to both walls).
#   "effective for handling irrelevant variations in the object geometry" (chapter 1) and "two
#     point clouds almost never correspond to the exact same objects" (§3.3): every scene
#     (demo or test) draws its own box size, box pose on the table, and bottle size from the
#     ranges below; the hammer's position and yaw are free in the demos.
#   "the demonstration scenes are very similar and the main difference is the trajectory": the
#     ranges are small (about +-10 % of the size, 3 cm, 5 deg).
#   "points on the trajectories that are far away from objects exhibit great random
#     variability during demonstrations" (§3.3.2): demo start points vary by 4 cm, the approach
#     point above the bottle by 1.5 cm, the grasp point by 3 mm.
BOX_LENGTH_RANGE = (0.44, 0.56)
BOX_WIDTH_RANGE = (0.30, 0.42)
BOX_HEIGHT_RANGE = (0.10, 0.15)
BOX_SHIFT = 0.03
BOX_YAW = np.deg2rad(5.0)
BOTTLE_RADIUS_RANGE = (0.030, 0.040)
BOTTLE_HEIGHT_RANGE = (0.16, 0.22)
BOTTLE_CLEARANCE = 0.03
HAMMER_IN_DEMO = 0.5
HAMMER_GAP = 0.03

# Towel task (§3.4.2).
#   "The towel starts flat and open along the length of the table": a flat rectangle along x
#     (yaw within 3 deg), the robot in front of its long side.
#   "grasp the right edge of the towel and fold it such that the edge is aligned with the red
#     tape on the table" / "the tape indicates how far the fold must extend": two tape marks on
#     the table, one beside each long side of the towel (``TAPE_SIZE``, starting 2 cm from the
#     towel), at the same position along the towel; the fold ends on the tape line.
#   "Demonstrations consisted of placing the red tape along various lengths of the towel": the
#     tape lies at a fraction of the towel's length drawn from ``TAPE_FRACTION`` in every scene.
#   "irrelevant variations in the object geometry": every scene draws its own towel size and
#     pose from the ranges below.
#   Demo variability as in the box task: lift and carry points vary by 2 cm, the put-down point
#     by 3 mm.
TOWEL_LENGTH_RANGE = (0.60, 0.76)
TOWEL_WIDTH_RANGE = (0.36, 0.48)
TOWEL_SHIFT = 0.02
TOWEL_YAW = np.deg2rad(3.0)
TOWEL_THICKNESS = 0.004
TAPE_SIZE = (0.03, 0.15)  # across, along the side of the towel
TAPE_GAP = 0.02
TAPE_FRACTION = (0.30, 0.70)


def _rect(origin, a, b, rng):
    """Uniform dense samples of the parallelogram ``origin + s a + t b``."""
    area = np.linalg.norm(np.cross(a, b))
    k = max(int(round(area * _DENSE)), 1)
    st = rng.uniform(size=(k, 2))
    return origin + st[:, :1] * a + st[:, 1:] * b


def _cuboid(lo, hi, rng):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    e = np.diag(hi - lo)
    faces = []
    for ax in range(3):
        a, b = e[(ax + 1) % 3], e[(ax + 2) % 3]
        faces += [_rect(lo, a, b, rng), _rect(lo + e[ax], a, b, rng)]
    return np.concatenate(faces)


def _cylinder(radius, height, rng):
    """Side and top disc of an upright cylinder on the origin."""
    k = max(int(round(2 * np.pi * radius * height * _DENSE)), 1)
    ang, z = rng.uniform(0, 2 * np.pi, k), rng.uniform(0, height, k)
    side = np.stack([radius * np.cos(ang), radius * np.sin(ang), z], 1)
    k = max(int(round(np.pi * radius * radius * _DENSE)), 1)
    r, ang = radius * np.sqrt(rng.uniform(size=k)), rng.uniform(0, 2 * np.pi, k)
    top = np.stack([r * np.cos(ang), r * np.sin(ang), np.full(k, height)], 1)
    return np.concatenate([side, top])


def _yaw(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def observe(points_nd, camera_d, target_d, rng):
    """What the head camera sees of densely sampled surfaces: ``(k, 3)`` noisy visible points.

    Args:
      points_nd: dense surface samples (``_DENSE`` per m^2), metres.
      camera_d: camera position; target_d: the point it looks at.
      rng: ``numpy.random.Generator`` (thinning and noise).
    """
    fwd = target_d - camera_d
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    rel = points_nd - camera_d
    ahead = rel @ fwd
    pix = np.floor(np.stack([rel @ right, rel @ up], 1) / ahead[:, None] / _PIXEL).astype(np.int64)
    _, inv = np.unique(pix, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    dist = np.linalg.norm(rel, axis=1)
    nearest = np.full(inv.max() + 1, np.inf)
    np.minimum.at(nearest, inv, dist)
    seen = (dist <= nearest[inv] + _DEPTH_TOL) & (ahead > 0)
    keep = seen & (rng.uniform(size=len(dist)) < DENSITY / _DENSE)
    pts = points_nd[keep]
    return pts + rng.normal(scale=NOISE, size=pts.shape)


def _pad_to(clouds, capacity):
    n = max(len(c) for c in clouds)
    if capacity is None:
        capacity = n
    if n > capacity:
        raise ValueError(f"capacity must be at least the largest cloud ({n} points), got {capacity}")
    out = np.zeros((len(clouds), capacity, 3))
    mask = np.zeros((len(clouds), capacity), bool)
    for i, c in enumerate(clouds):
        out[i, : len(c)] = c
        out[i, len(c):] = c[0]
        mask[i, : len(c)] = True
    return out, mask


def _hammer_parts():
    """Toy hammer in its own frame (handle along +x, head at +x), lying on the floor."""
    return [((-0.09, -0.0125, 0.0), (0.05, 0.0125, 0.025)), ((0.05, -0.04, 0.0), (0.09, 0.04, 0.04))]


def _hammer_half_extent(yaw):
    """Half extents in x and y of the hammer's footprint (about its origin) at ``yaw``."""
    corners = np.array([[x, y] for lo, hi in _hammer_parts() for x in (lo[0], hi[0])
                        for y in (lo[1], hi[1])])
    rot = _yaw(yaw)[:2, :2]
    c = corners @ rot.T
    return np.max(np.abs(c), axis=0)


def _box_scene(rng, bottle_xy, hammer, geom):
    """Dense samples of one box scene, in box coordinates (floor centre at the origin).

    ``hammer`` is ``None`` or ``(xy, yaw)``; ``geom`` is ``(length, width, height, radius,
    bottle_height)``.
    """
    lx, ly, h, radius, bh = geom
    parts = [_rect(np.array([-lx / 2, -ly / 2, 0.0]), np.array([lx, 0, 0.0]),
                   np.array([0, ly, 0.0]), rng)]
    for y in (-ly / 2, ly / 2):
        parts.append(_rect(np.array([-lx / 2, y, 0.0]), np.array([lx, 0, 0.0]),
                           np.array([0, 0, h]), rng))
    for x in (-lx / 2, lx / 2):
        parts.append(_rect(np.array([x, -ly / 2, 0.0]), np.array([0, ly, 0.0]),
                           np.array([0, 0, h]), rng))
    parts.append(_cylinder(radius, bh, rng) + [bottle_xy[0], bottle_xy[1], 0.0])
    if hammer is not None:
        xy, yaw = hammer
        ham = np.concatenate([_cuboid(lo, hi, rng) for lo, hi in _hammer_parts()])
        parts.append(ham @ _yaw(yaw).T + [xy[0], xy[1], 0.0])
    return np.concatenate(parts)


def _to_world(p_nd, shift, yaw):
    return p_nd @ _yaw(yaw).T + [shift[0], shift[1], 0.0]


def _box_geometry(rng):
    return (rng.uniform(*BOX_LENGTH_RANGE), rng.uniform(*BOX_WIDTH_RANGE),
            rng.uniform(*BOX_HEIGHT_RANGE), rng.uniform(*BOTTLE_RADIUS_RANGE),
            rng.uniform(*BOTTLE_HEIGHT_RANGE))


def _box_pose(rng):
    return rng.uniform(-BOX_SHIFT, BOX_SHIFT, 2), rng.uniform(-BOX_YAW, BOX_YAW)


def _footprint_distance(local_xy):
    """Horizontal distance from a point (hammer frame) to the hammer's footprint."""
    return min(np.linalg.norm(np.maximum(np.maximum(np.asarray(lo[:2]) - local_xy,
                                                    local_xy - np.asarray(hi[:2])), 0.0))
               for lo, hi in _hammer_parts())


def _demo_hammer(rng, bottle_xy, geom):
    lx, ly, _, radius, _ = geom
    for _ in range(1000):
        yaw = rng.uniform(0, np.pi)
        lim = np.array([lx / 2, ly / 2]) - _hammer_half_extent(yaw) - 0.01
        xy = rng.uniform(-lim, lim)
        if _footprint_distance((bottle_xy - xy) @ _yaw(yaw)[:2, :2]) > radius + HAMMER_GAP:
            return xy, yaw
    raise RuntimeError("could not place the hammer")


def box_pick_varied_task(n_demos=5, n_tests=5, seed=0, t_len=60, grasp_step=40, capacity=None):
    """Box task of the "varied" row: seed 001's test (bottle at the centre, hammer in a corner)
    with box and bottle geometry, box pose and the hammer varying between scenes, seen by a head
    camera (see the comments above :data:`BOX_LENGTH_RANGE` for the seed sentence of each choice).

    Returns:
      dict with ``demo_clouds (K, n, 3)``, ``demo_masks (K, n)``, ``demo_trajectories (K, T, 3)``,
      ``test_clouds (S, n, 3)``, ``test_masks (S, n)``, ``test_bottles (S, 2)`` (bottle axes,
      world), ``test_hammers (S, 2)``, ``test_boxes (S, 5)`` (length, width, height, bottle radius
      and height), ``demo_bottles (K, 2)``, ``demo_has_hammer (K,)``, ``grasp_step``.  Clouds are
      padded to ``capacity`` (default: the largest cloud).
    """
    rng = np.random.default_rng(seed)
    demo_clouds, trajs, demo_bottles, has_hammer = [], [], [], []
    for _ in range(n_demos):
        geom = _box_geometry(rng)
        lx, ly, _, radius, _ = geom
        lim = np.array([lx / 2, ly / 2]) - radius - BOTTLE_CLEARANCE
        bottle = rng.uniform(-lim, lim)
        hammer = _demo_hammer(rng, bottle, geom) if rng.uniform() < HAMMER_IN_DEMO else None
        shift, yaw = _box_pose(rng)
        dense = _to_world(_box_scene(rng, bottle, hammer, geom), shift, yaw)
        centre = np.array([shift[0], shift[1], 0.0])
        demo_clouds.append(observe(dense, centre + CAMERA_OFFSET, centre, rng))
        bottle_w = _to_world(np.array([[bottle[0], bottle[1], 0.0]]), shift, yaw)[0, :2]
        offsets = rng.normal(size=(4, 3)) * np.array([[0.04], [0.015], [0.003], [0.0]])
        trajs.append(pick_trajectory(bottle_w, t_len, grasp_step, offsets=offsets))
        demo_bottles.append(bottle_w)
        has_hammer.append(hammer is not None)
    tests, bottles, hammers, boxes = [], [], [], []
    for _ in range(n_tests):
        geom = _box_geometry(rng)
        lx, ly = geom[:2]
        corner = np.array([rng.choice([-1, 1]), rng.choice([-1, 1])])
        yaw_h = rng.uniform(0, np.pi)
        hxy = corner * (np.array([lx / 2, ly / 2]) - _hammer_half_extent(yaw_h) - 0.01)
        shift, yaw = _box_pose(rng)
        dense = _to_world(_box_scene(rng, np.zeros(2), (hxy, yaw_h), geom), shift, yaw)
        centre = np.array([shift[0], shift[1], 0.0])
        tests.append(observe(dense, centre + CAMERA_OFFSET, centre, rng))
        bottles.append(shift)
        hammers.append(_to_world(np.array([[hxy[0], hxy[1], 0.0]]), shift, yaw)[0, :2])
        boxes.append(geom)
    dc, dm = _pad_to(demo_clouds, capacity)
    tc, tm = _pad_to(tests, capacity)
    return dict(demo_clouds=dc, demo_masks=dm, demo_trajectories=np.asarray(trajs),
                test_clouds=tc, test_masks=tm, test_bottles=np.asarray(bottles),
                test_hammers=np.asarray(hammers), test_boxes=np.asarray(boxes),
                demo_bottles=np.asarray(demo_bottles), demo_has_hammer=np.asarray(has_hammer),
                grasp_step=grasp_step)


def _towel_scene(rng, length, width, tape_u):
    """Dense samples of the towel (left edge at x = 0, centred on y = 0) and its two tape marks."""
    parts = [_rect(np.array([0.0, -width / 2, TOWEL_THICKNESS]), np.array([length, 0, 0.0]),
                   np.array([0, width, 0.0]), rng)]
    across, along = TAPE_SIZE
    x0 = tape_u * length - across / 2
    for y0 in (width / 2 + TAPE_GAP, -width / 2 - TAPE_GAP - along):
        parts.append(_rect(np.array([x0, y0, 0.0]), np.array([across, 0, 0.0]),
                           np.array([0, along, 0.0]), rng))
    return np.concatenate(parts)


def _towel_draw(rng):
    length, width = rng.uniform(*TOWEL_LENGTH_RANGE), rng.uniform(*TOWEL_WIDTH_RANGE)
    tape_u = rng.uniform(*TAPE_FRACTION)
    shift, yaw = rng.uniform(-TOWEL_SHIFT, TOWEL_SHIFT, 2), rng.uniform(-TOWEL_YAW, TOWEL_YAW)
    dense = _to_world(_towel_scene(rng, length, width, tape_u), shift, yaw)
    centre = _to_world(np.array([[length / 2, 0.0, 0.0]]), shift, yaw)[0]
    return length, width, tape_u, shift, yaw, dense, centre


def towel_fold_varied_task(n_demos=5, n_tests=5, seed=0, t_len=50, capacity=None):
    """Towel task of the "varied" row: tape marks on the table beside the towel at a position
    that varies across demos, towel size and pose varying between scenes, seen by a head camera
    (see the comments above :data:`TOWEL_LENGTH_RANGE` for the seed sentence of each choice).

    Returns:
      dict with ``demo_clouds``, ``demo_masks``, ``demo_trajectories``, ``test_clouds``,
      ``test_masks``; ``test_tapes (S,)`` the tape line's coordinate along the test towel's
      axis, ``test_frames (S, 3)`` each test towel's ``(x0, y0, yaw)`` (left-edge centre and
      yaw), ``test_towels (S, 2)`` (length, width), and the same of the demos:
      ``demo_tapes (K,)`` (along each demo towel), ``demo_frames (K, 3)``,
      ``demo_towels (K, 2)``.
    """
    rng = np.random.default_rng(seed)
    demo_clouds, trajs, demo_tapes, demo_frames, demo_towels = [], [], [], [], []
    for _ in range(n_demos):
        length, width, tape_u, shift, yaw, dense, centre = _towel_draw(rng)
        demo_frames.append((shift[0], shift[1], yaw))
        demo_towels.append((length, width))
        demo_clouds.append(observe(dense, centre + CAMERA_OFFSET, centre, rng))
        offsets = rng.normal(size=(4, 3)) * np.array([[0.0], [0.02], [0.02], [0.003]])
        local = fold_trajectory(tape_u * length, t_len, start=(length, 0.0, TOWEL_THICKNESS),
                                offsets=offsets)
        trajs.append(_to_world(local, shift, yaw))
        demo_tapes.append(tape_u * length)
    tests, tapes, frames, towels = [], [], [], []
    for _ in range(n_tests):
        length, width, tape_u, shift, yaw, dense, centre = _towel_draw(rng)
        tests.append(observe(dense, centre + CAMERA_OFFSET, centre, rng))
        tapes.append(tape_u * length)
        frames.append((shift[0], shift[1], yaw))
        towels.append((length, width))
    dc, dm = _pad_to(demo_clouds, capacity)
    tc, tm = _pad_to(tests, capacity)
    return dict(demo_clouds=dc, demo_masks=dm, demo_trajectories=np.asarray(trajs),
                test_clouds=tc, test_masks=tm, test_tapes=np.asarray(tapes),
                test_frames=np.asarray(frames), test_towels=np.asarray(towels),
                demo_tapes=np.asarray(demo_tapes), demo_frames=np.asarray(demo_frames),
                demo_towels=np.asarray(demo_towels))


def along_towel(points_nd, frame):
    """Coordinate of points along a towel's axis, from its left edge (``frame = (x0, y0, yaw)``)."""
    x0, y0, yaw = frame
    return (points_nd[..., 0] - x0) * np.cos(yaw) + (points_nd[..., 1] - y0) * np.sin(yaw)
