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


def test_fig2_toys_onto_themselves_are_the_identity_for_both_methods():
    """The Fig. 2 grid at the protocol's final temperature (1e-5 m^2: the 2.5 cm spacing resolved)."""
    import itertools

    import jax
    import jax.numpy as jnp

    import tpsn_jax as tj

    grid = list(itertools.product((3e-3, 1e-2, 3e-2), (1e-2, 0.1, 1.0), (1e-3, 1e-1)))
    hyper = {k: jnp.asarray([g[i] for g in grid], jnp.float32)
             for i, k in enumerate(("temp_init", "bend_init", "beta_final"))}
    kw = dict(temp_final=1e-5, bend_final=1e-4, rot_coef=0.0)
    for name in ("vase", "square_circle"):
        src = toys.fig2_scenes()[name][0]
        x, s, u = (a.astype(np.float32) for a in (src.points, src.sites, src.normals))
        cloud = tj.Cloud.create(x, u, sites=s)
        rpm = lambda hp: tj.tps_rpm(x, x, temp_init=hp["temp_init"], bend_init=hp["bend_init"],
                                    **kw).warp
        tpsn = lambda hp: tj.tpsn_rpm(cloud, cloud, beta_init=hp["beta_final"] / 100,
                                      normal_temp_final=0.05, **kw, **hp).warp
        for call in (rpm, tpsn):
            fx, jac = jax.jit(jax.vmap(lambda hp: (lambda f: (f(x), f.jacobian(x)))(call(hp))))(
                hyper)
            assert np.abs(np.asarray(fx) - x[None]).max() < 1e-3
            det = np.linalg.det(np.asarray(jac))
            assert det.min() > 0.9 and det.max() < 1.1
