"""Procedural scenes of the trajectory-aware registration experiments (seed 001 §3.4).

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


def pick_trajectory(target_xy, t_len=60, grasp_step=40):
    """Above the box -> above the bottle -> down to the grasp height -> lift."""
    start = np.array([0.0, 0.0, 0.35])
    above = np.array([target_xy[0], target_xy[1], 0.28])
    grasp = np.array([target_xy[0], target_xy[1], GRASP_HEIGHT])
    lift = np.array([target_xy[0], target_xy[1], 0.35])
    if not 1 < grasp_step < t_len - 1:
        raise ValueError(f"grasp_step must lie inside the trajectory, got {grasp_step} of {t_len}")
    keys = [(0, start), (grasp_step // 2, above), (grasp_step, grasp), (t_len - 1, lift)]
    traj = np.zeros((t_len, 3))
    for (t0, a), (t1, b) in zip(keys, keys[1:]):
        s = np.linspace(0, 1, t1 - t0 + 1)[:, None]
        traj[t0:t1 + 1] = a + s * (b - a)
    return traj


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


def fold_trajectory(tape_x, t_len=50):
    """Grasp the right edge, lift, carry it over and put it down on the tape."""
    lx, _ = TOWEL
    lift, carry = int(round(0.3 * (t_len - 1))), int(round(0.7 * (t_len - 1)))
    keys = [(0, np.array([lx, 0.0, 0.0])), (lift, np.array([lx, 0.0, 0.15])),
            (carry, np.array([tape_x, 0.0, 0.15])), (t_len - 1, np.array([tape_x, 0.0, 0.02]))]
    traj = np.zeros((t_len, 3))
    for (t0, a), (t1, b) in zip(keys, keys[1:]):
        s = np.linspace(0, 1, t1 - t0 + 1)[:, None]
        traj[t0:t1 + 1] = a + s * (b - a)
    return traj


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
