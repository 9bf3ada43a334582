import numpy as np

from tpsn_jax._src import toys


def test_outline_sampling_follows_the_paper_construction():
    square = np.array([[0, 0], [20, 0], [20, 20], [0, 20]], float)
    o = toys.sample_polygon(square, spacing=2.5)
    assert len(o.points) == 32 and len(o.sites) == 32 and len(o.corners) == 4
    gaps = np.linalg.norm(np.roll(o.points, -1, axis=0) - o.points, axis=1)
    np.testing.assert_allclose(gaps, 2.5)
    np.testing.assert_allclose(o.sites, 0.5 * (o.points + np.roll(o.points, -1, axis=0)))
    np.testing.assert_allclose(np.linalg.norm(o.normals, axis=1), 1.0)
    tangents = np.roll(o.points, -1, axis=0) - o.points
    np.testing.assert_allclose(np.sum(tangents * o.normals, axis=1), 0.0, atol=1e-12)
    # outward: normals point away from the centre
    assert np.all(np.sum((o.sites - 10.0) * o.normals, axis=1) > 0)
    assert len(np.unique(o.points, axis=0)) == len(o.points)  # no duplicated corners


def test_fig2_scenes_have_different_sizes_and_matching_corners():
    scenes = toys.fig2_scenes()
    src, tgt = scenes["vase"]
    assert len(src.points) != len(tgt.points)
    assert len(src.corners) == len(tgt.corners) == 12
    src, tgt = scenes["square_circle"]
    assert len(src.corners) == len(tgt.corners) == 4
    np.testing.assert_allclose(src.points[src.corner_index], src.corners)
