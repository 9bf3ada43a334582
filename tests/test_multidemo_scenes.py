"""The procedural scenes of the trajectory-aware registration experiments."""

import numpy as np
import pytest

from tpsn_jax._src import multidemo_scenes as scenes


@pytest.fixture(scope="module")
def box():
    return scenes.box_pick_varied_task(n_demos=6, n_tests=6, seed=3)


@pytest.fixture(scope="module")
def towel():
    return scenes.towel_fold_varied_task(n_demos=5, n_tests=5, seed=3)


def test_generators_are_deterministic_and_padded(box):
    again = scenes.box_pick_varied_task(n_demos=6, n_tests=6, seed=3)
    for key in ("demo_clouds", "test_clouds", "demo_trajectories", "test_hammers"):
        np.testing.assert_array_equal(again[key], box[key])
    other = scenes.box_pick_varied_task(n_demos=6, n_tests=6, seed=4)
    assert not np.allclose(other["test_boxes"], box["test_boxes"])
    n = box["demo_clouds"].shape[1]
    assert box["demo_masks"].shape == (6, n) and box["demo_masks"].sum(1).max() == n
    assert np.all(box["demo_masks"].sum(1) > 100) and np.all(box["test_masks"].sum(1) > 100)
    padded = scenes.box_pick_varied_task(n_demos=2, n_tests=1, seed=3, capacity=400)
    assert padded["demo_clouds"].shape == (2, 400, 3) and padded["test_clouds"].shape == (1, 400, 3)
    with pytest.raises(ValueError, match="capacity"):
        scenes.box_pick_varied_task(n_demos=2, n_tests=1, seed=3, capacity=50)


def test_box_tests_are_the_documents_test(box):
    """Bottle axis at the box centre, hammer in a corner, inside the box."""
    for s in range(len(box["test_clouds"])):
        pts = box["test_clouds"][s][box["test_masks"][s]]
        length, width, height, radius, _ = box["test_boxes"][s]
        centre = box["test_bottles"][s]
        # only the bottle rises above the walls: those points surround the bottle axis
        tall = pts[pts[:, 2] > height + 0.01]
        assert len(tall) >= 3
        assert np.all(np.linalg.norm(tall[:, :2] - centre, axis=1) < radius + 0.01)
        # the box centre is the bottle: the box shift is at most BOX_SHIFT
        assert np.all(np.abs(centre) <= scenes.BOX_SHIFT + 1e-12)
        # the hammer sits in a corner quadrant, far from the bottle, within the box
        off = box["test_hammers"][s] - centre
        assert np.linalg.norm(off) > 0.08
        assert np.all(np.abs(off) < np.array([length, width]) / 2 + 0.01)


def test_box_scenes_vary_in_geometry_and_distractors():
    task = scenes.box_pick_varied_task(n_demos=12, n_tests=8, seed=5)
    geom = task["test_boxes"]
    lo = np.array([r[0] for r in (scenes.BOX_LENGTH_RANGE, scenes.BOX_WIDTH_RANGE,
                                  scenes.BOX_HEIGHT_RANGE, scenes.BOTTLE_RADIUS_RANGE,
                                  scenes.BOTTLE_HEIGHT_RANGE)])
    hi = np.array([r[1] for r in (scenes.BOX_LENGTH_RANGE, scenes.BOX_WIDTH_RANGE,
                                  scenes.BOX_HEIGHT_RANGE, scenes.BOTTLE_RADIUS_RANGE,
                                  scenes.BOTTLE_HEIGHT_RANGE)])
    assert np.all((geom >= lo) & (geom <= hi)) and np.all(geom.std(0) > 0)
    # some demos hold the hammer, some do not; demo bottles spread over the box
    assert 0 < task["demo_has_hammer"].sum() < 12
    assert np.ptp(task["demo_bottles"][:, 0]) > 0.15
    # every hammer corner occurs
    quad = {tuple(np.sign(h - b)) for h, b in zip(task["test_hammers"], task["test_bottles"])}
    assert len(quad) >= 3


def test_box_demos_grasp_their_bottle(box):
    g = box["grasp_step"]
    grasp = box["demo_trajectories"][:, g]
    assert np.all(np.linalg.norm(grasp[:, :2] - box["demo_bottles"], axis=1) < 0.015)
    np.testing.assert_allclose(grasp[:, 2], scenes.GRASP_HEIGHT, atol=0.015)
    # far from the objects the demonstrations differ (the start points)
    assert np.ptp(box["demo_trajectories"][:, 0, 0]) > 0.02


def test_towel_scenes(towel):
    assert np.ptp(towel["demo_tapes"]) > 0.05
    frames = towel["test_frames"]
    for s in range(len(towel["test_clouds"])):
        pts = towel["test_clouds"][s][towel["test_masks"][s]]
        length, width = towel["test_towels"][s]
        x0, y0, yaw = frames[s]
        across = -(pts[:, 0] - x0) * np.sin(yaw) + (pts[:, 1] - y0) * np.cos(yaw)
        along = scenes.along_towel(pts, frames[s])
        beside = np.abs(across) > width / 2 + scenes.TAPE_GAP / 2
        # tape points on both sides, all at the tape line
        assert np.any(beside & (across > 0)) and np.any(beside & (across < 0))
        np.testing.assert_array_less(np.abs(along[beside] - towel["test_tapes"][s]),
                                     scenes.TAPE_SIZE[0] / 2 + 0.01)
        assert np.all((along > -0.01) & (along < length + 0.01))
    ends = towel["demo_trajectories"][:, -1]
    # each demo's fold ends on its own tape line (demo frames are not returned: use the grasp)
    starts = towel["demo_trajectories"][:, 0]
    dist = np.linalg.norm((starts - ends)[:, :2], axis=1)
    lengths = dist + towel["demo_tapes"]
    assert np.all((lengths > scenes.TOWEL_LENGTH_RANGE[0] - 0.03)
                  & (lengths < scenes.TOWEL_LENGTH_RANGE[1] + 0.03))


def test_observe_removes_what_a_wall_hides():
    """Independent check of the z-buffer: a floor behind a wall, rays traced analytically."""
    rng = np.random.default_rng(0)
    area_floor = 0.6 * 0.6
    k = int(area_floor * scenes._DENSE)
    floor = np.stack([rng.uniform(-0.3, 0.3, k), rng.uniform(-0.3, 0.3, k), np.zeros(k)], 1)
    kw = int(0.6 * 0.2 * scenes._DENSE)
    wall = np.stack([rng.uniform(-0.3, 0.3, kw), np.full(kw, -0.1), rng.uniform(0, 0.2, kw)], 1)
    cam = np.array([0.0, -0.6, 0.8])
    seen = scenes.observe(np.concatenate([floor, wall]), cam, np.zeros(3),
                          np.random.default_rng(1))
    flo = seen[np.abs(seen[:, 2]) < 4 * scenes.NOISE]
    flo = flo[np.abs(flo[:, 1] + 0.1) > 0.01]  # away from the wall's foot
    # ray from the camera to a floor point (x, y, 0) crosses y = -0.1 at height
    # 0.8 * (y + 0.1) / (y + 0.6); the floor point is hidden when that height is below 0.2
    y = flo[:, 1]
    behind = y > -0.1
    height = 0.8 * (y + 0.1) / (y + 0.6)
    hidden = behind & (height < 0.2 - 0.01)
    assert hidden.sum() == 0
    # seen again from height 0.21 on: y > 0.046 / 0.59
    visible_region = (y < -0.12) | (y > 0.046 / 0.59)
    # visible floor keeps about DENSITY points per m^2
    expected_area = 0.6 * ((0.3 - 0.12) + (0.3 - 0.046 / 0.59))
    got = visible_region.sum() / expected_area
    assert 0.7 * scenes.DENSITY < got < 1.3 * scenes.DENSITY, got
