"""Synthetic scenes with a known ground-truth warp (demo data, tests, benchmarks).

All functions are deterministic given ``seed`` and return float64 NumPy arrays
in metres.
"""

from __future__ import annotations

import numpy as np


def smooth_warp(points, *, amplitude=0.03, length=0.15, seed=0, centre=None):
    """A smooth non-rigid warp: a small rotation plus Gaussian-RBF displacements.

    Args:
      points: ``(n, d)`` points (metres).
      amplitude: displacement size of each RBF bump (metres).
      length: RBF length scale (metres).
      seed: random seed of the bump centres and directions.
      centre: ``(d,)`` rotation centre (default: the points' mean).

    Returns:
      ``(n, d)`` warped points.
    """
    pts = np.asarray(points, float)
    n, d = pts.shape
    rng = np.random.default_rng(seed)
    c = pts.mean(axis=0) if centre is None else np.asarray(centre, float)
    angle = rng.uniform(-0.15, 0.15)
    rot = np.eye(d)
    rot[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    out = (pts - c) @ rot.T + c + rng.uniform(-0.02, 0.02, size=d)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    for _ in range(4):
        bump = rng.uniform(lo, hi)
        direction = rng.normal(size=d)
        direction *= amplitude / np.linalg.norm(direction)
        out += np.exp(-np.sum((pts - bump) ** 2, axis=1) / (2 * length**2))[:, None] * direction
    return out


def rope_on_table(n_rope=90, n_table=60, seed=0):
    """A rope-like curve lying on a rectangular table patch (3-D, metres).

    Returns:
      ``(n_rope + n_table, 3)`` points: an S-shaped tube centreline 2 cm above
      the table, and table points on a jittered grid around it.
    """
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, n_rope)
    rope = np.stack([0.5 + 0.3 * (s - 0.5), 0.12 * np.sin(2 * np.pi * s), 0.02 + 0 * s], axis=1)
    rope += rng.normal(scale=0.002, size=rope.shape)
    side = int(np.ceil(np.sqrt(n_table)))
    gx, gy = np.meshgrid(np.linspace(0.3, 0.7, side), np.linspace(-0.2, 0.2, side))
    table = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)[:n_table]
    table[:, :2] += rng.uniform(-0.01, 0.01, size=(len(table), 2))
    return np.concatenate([rope, table], axis=0)


def perturbed_copy(points, *, warp_seed=1, noise=0.002, outlier_frac=0.1, missing_frac=0.1,
                   seed=0):
    """A test scene: warp ``points``, add noise, drop some points, add outliers.

    Args:
      points: ``(n, d)`` source points (metres).
      warp_seed: seed of the :func:`smooth_warp` (bumps of 3 cm over 15 cm).
      noise: standard deviation of the Gaussian noise on the kept points (metres).
      outlier_frac: outliers added, as a fraction of the kept points; drawn
        uniformly in the warped cloud's bounding box.
      missing_frac: fraction of the source points dropped.
      seed: seed of the noise, the dropped points, the outliers and the order.

    Returns:
      ``(target, kept_index, warped)``: the ``(m, d)`` target cloud (kept warped
      points in a shuffled order, with the outliers), the ``(m,)`` source index
      of each target point (``-1`` for outliers), and the ``(n, d)`` noiseless
      warp of every source point (the ground truth).

    >>> source = rope_on_table(n_rope=20, n_table=16, seed=0)    # (36, 3), metres
    >>> target, index, truth = perturbed_copy(source, outlier_frac=0.1, missing_frac=0.25)
    >>> target.shape, index.shape, truth.shape, int((index == -1).sum())
    ((30, 3), (30,), (36, 3), 3)
    >>> kept = index >= 0
    >>> bool(abs(target[kept] - truth[index[kept]]).max() < 5 * 0.002)   # noise only
    True
    """
    rng = np.random.default_rng(seed)
    pts = np.asarray(points, float)
    warped = smooth_warp(pts, seed=warp_seed)
    n = len(pts)
    kept = np.sort(rng.permutation(n)[: n - int(round(missing_frac * n))])
    target = warped[kept] + rng.normal(scale=noise, size=(len(kept), pts.shape[1]))
    n_out = int(round(outlier_frac * len(kept)))
    lo, hi = warped.min(axis=0), warped.max(axis=0)
    outliers = rng.uniform(lo, hi, size=(n_out, pts.shape[1]))
    order = rng.permutation(len(kept) + n_out)
    cloud = np.concatenate([target, outliers])[order]
    index = np.concatenate([kept, -np.ones(n_out, int)])[order]
    return cloud, index, warped


def _rot_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def demo_set(n_demos=5, t_len=1000, dt=0.01, n_points=150, seed=0):
    """Demonstrations of a wiping motion over a table scene, with natural variation.

    Each demo: the scene (a rope on a table) slightly warped, a gripper that
    descends, wipes along the rope pressing down and rises again (speed and
    timing vary), pointing down (tool z axis = -world z), and the force the
    gripper exerts (pressing during the wipe).

    Returns:
      dict with ``clouds (K, n, 3)``, ``poses (K, T, 4, 4)``, ``forces (K, T, 3)``,
      ``torques (K, T, 3)``, ``test_cloud (m, 3)``, ``dt``.
    """
    rng = np.random.default_rng(seed)
    base = rope_on_table(n_rope=n_points * 3 // 5, n_table=n_points - n_points * 3 // 5, seed=seed)
    clouds, poses, forces = [], [], []
    down = np.diag([1.0, -1.0, -1.0])
    for k in range(n_demos):
        cloud = smooth_warp(base, amplitude=0.01, seed=100 + k)
        speed = rng.uniform(0.85, 1.15)
        s = np.clip(np.linspace(0.0, 1.0, t_len) * speed, 0.0, 1.0)
        phase = np.clip((s - 0.2) / 0.6, 0.0, 1.0)  # wipe between 20 % and 80 %
        height = 0.02 + 0.1 * (np.abs(s - 0.5) > 0.3) * np.minimum(np.abs(np.abs(s - 0.5) - 0.3) * 5, 1)
        x = 0.35 + 0.3 * phase + rng.normal(scale=0.003)
        y = 0.12 * np.sin(2 * np.pi * phase) + rng.normal(scale=0.003)
        pos = np.stack([x, y, height], axis=1)
        yaw = 0.2 * np.sin(2 * np.pi * phase) + rng.normal(scale=0.02)
        rot = np.stack([_rot_z(a) @ down for a in yaw])
        pose = np.tile(np.eye(4), (t_len, 1, 1))
        pose[:, :3, :3] = rot
        pose[:, :3, 3] = pos
        press = (np.abs(s - 0.5) <= 0.3) * rng.uniform(4.0, 6.0)
        force = np.stack([0.5 * press * rng.normal(scale=0.1, size=t_len), 0.0 * s, -press], 1)
        clouds.append(cloud)
        poses.append(pose)
        forces.append(force)
    test_cloud, _, _ = perturbed_copy(base, warp_seed=7, outlier_frac=0.0, missing_frac=0.05,
                                      seed=seed + 1)
    forces = np.asarray(forces)
    return dict(clouds=np.asarray(clouds), poses=np.asarray(poses), forces=forces,
                torques=np.zeros_like(forces), test_cloud=test_cloud, dt=dt)
