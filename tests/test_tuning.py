"""The insertion surrogate and the optax tuning loop (no MJX: only warps and poses)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tpsn_jax.sim import insertion, surrogate, tuning
from tpsn_jax.sim import model as scene


@pytest.fixture(scope="module")
def demo():
    return insertion.demonstration()


def _terms(demo, poses, offset=0.0):
    pts = insertion.scene_observation(offset)[0].astype(np.float32)
    gi, ii = surrogate.demo_indices(demo)
    return surrogate.insertion_surrogate(jnp.asarray(poses, jnp.float32), jnp.asarray(pts),
                                         grasp_index=gi, insert_index=ii)


# The float32 floors of the terms of a transfer that is exact in real arithmetic (u = eps / 2,
# float32's unit roundoff), from the operations, not from one machine's results:
# * angle = (1 - c^2) / sin^2(15 deg) with c = (needle axis) . (hole axis): the needle axis is
#   normalised in float32 (its norm is 1 within 3u: sum of squares, sqrt, division), the hole
#   axis is an eigenvector from eigh (unit within about 4u) and the 3-term dot adds 3u, so
#   |c| >= 1 - 10u and 1 - c^2 <= 20u = 10 eps (direction errors of a few u change c only in
#   the second order); allowed: 16 eps.  One ulp below 1 (c = 1 - u) already gives 1.8e-6.
# * lateral = mean over waypoints of |offset / clearance|^2 (2 components): the offset is a
#   difference of positions of magnitude M (metres) after two 4x4 products, an inverse pose and
#   the mid-plane intersection, each component within 16 u M; allowed: 2 (16 u M / clearance)^2.
# * depth: exactly 0 when the needle is deeper than 2 MIN_DEPTH (a relu).
U32 = float(np.finfo(np.float32).eps) / 2
ANGLE_FLOOR = 32 * U32 / np.sin(np.radians(insertion.MAX_ANGLE_DEG)) ** 2


def _lateral_floor(poses, offset=0.0):
    pts = insertion.scene_observation(offset)[0]
    magnitude = max(np.abs(np.asarray(poses)[:, :3, 3]).max(), np.abs(pts).max())
    return 2 * (16 * U32 * magnitude / scene.HOLE_CLEARANCE) ** 2


def test_surrogate_of_the_demonstration_in_its_own_scene_is_zero(demo):
    t = _terms(demo, demo.poses)
    assert float(t.depth) == 0.0 and float(t.angle) <= ANGLE_FLOOR
    assert float(t.loss) <= ANGLE_FLOOR + _lateral_floor(demo.poses) and bool(t.success)
    # the demo inserts the needle's lower end 6 cm below the pad top: 4 cm below its bottom
    np.testing.assert_allclose(float(t.depth_m), 0.06 - 2 * scene.PAD_THICK_HALF, atol=1e-5)


def test_surrogate_terms_match_closed_forms(demo):
    gi, ii = surrogate.demo_indices(demo)
    # (a) the insertion phase shifted sideways by 4 mm: lateral = (4 / clearance)^2 per waypoint
    poses = demo.poses.copy()
    poses[ii:, 1, 3] += 0.004
    t = _terms(demo, poses)
    np.testing.assert_allclose(float(t.lateral), (0.004 / scene.HOLE_CLEARANCE) ** 2, rtol=1e-4)
    assert not bool(t.success) and float(t.angle) <= ANGLE_FLOOR
    # (b) the whole path translated with the hole (pad offset 10 cm): still zero
    poses = demo.poses.copy()
    poses[gi:, 0, 3] -= 0.1 * np.clip((np.arange(len(poses))[gi:] - gi) / (ii - gi), 0, 1)
    poses[ii:, 0, 3] = demo.poses[ii:, 0, 3] - 0.1
    t = _terms(demo, poses, offset=0.1)
    assert float(t.lateral) <= _lateral_floor(poses, offset=0.1) and bool(t.success)
    # (c) final pose tilted by 10 degrees about the hole's x axis, about the needle centre
    ang = np.radians(10.0)
    rx = np.array([[1, 0, 0], [0, np.cos(ang), -np.sin(ang)], [0, np.sin(ang), np.cos(ang)]])
    poses = demo.poses.copy()
    poses[-1, :3, :3] = rx @ poses[-1, :3, :3]
    t = _terms(demo, poses)
    np.testing.assert_allclose(float(t.angle), np.sin(ang) ** 2 / np.sin(np.radians(15)) ** 2,
                               rtol=1e-4)
    np.testing.assert_allclose(float(t.angle_rad), ang, rtol=1e-3)
    # (d) a shallow insertion: depth term relu(2 cm - depth)^2 / (1 cm)^2
    poses = demo.poses.copy()
    poses[-1, 2, 3] += 0.035  # final depth 4 cm -> 0.5 cm
    t = _terms(demo, poses)
    np.testing.assert_allclose(float(t.depth_m), 0.005, atol=1e-5)
    np.testing.assert_allclose(float(t.depth), (0.02 - 0.005) ** 2 / 0.01 ** 2, rtol=1e-3)
    assert not bool(t.success)


def test_surrogate_gradient_is_finite_and_matches_finite_differences(demo):
    gi, ii = surrogate.demo_indices(demo)
    pts = jnp.asarray(insertion.scene_observation(0.05)[0], jnp.float32)
    def loss(dx):
        poses = jnp.asarray(demo.poses, jnp.float32).at[ii:, 1, 3].add(dx)
        return surrogate.insertion_surrogate(poses, pts, grasp_index=gi, insert_index=ii).loss
    g = float(jax.grad(loss)(jnp.float32(0.002)))
    fd = (float(loss(jnp.float32(0.0021))) - float(loss(jnp.float32(0.0019)))) / 2e-4
    np.testing.assert_allclose(g, fd, rtol=2e-2)
    np.testing.assert_allclose(g, 2 * 0.002 / scene.HOLE_CLEARANCE ** 2, rtol=2e-2)


def test_five_step_optax_loop_decreases_the_surrogate_on_a_toy_scene():
    problem = tuning.tuning_problem([0.12])
    res = tuning.tune("tps-rpm", problem, n_steps=5, learning_rate=0.1,
                      init=dict(bend_final=1e-2, temp_init=0.02), fixed=dict(n_iter=4))
    assert len(res.history) == 6 and np.all(np.isfinite(res.history))
    assert res.history[-1] < 0.9 * res.history[0]
    assert res.best_step > 0 and res.registrations == 6
    for k, (lo, hi) in tuning.BOUNDS["tps-rpm"].items():
        assert lo * (1 - 1e-5) <= res.hyper[k] <= hi * (1 + 1e-5)
    assert res.hyper["n_iter"] == 4


def test_normal_weighting_is_uniform_at_zero():
    problem = tuning.tuning_problem([0.1])
    feats = problem.features
    assert feats.shape == (68, tuning.N_FEATURES)
    np.testing.assert_array_equal(tuning.normal_weights(jnp.zeros(tuning.N_FEATURES), feats),
                                  np.ones(68))
    onehot = np.asarray(feats[:, 4:])
    np.testing.assert_array_equal(onehot.sum(axis=1), np.ones(68))
    # no needle normals; left pad 4 top corners x 3 + 4 table corners x 2; pad and hole 8 x 3
    np.testing.assert_array_equal(onehot.sum(axis=0), [0, 20, 24, 24])
    with_needle = insertion.Task(observe_needle=True)
    demo = insertion.demonstration(with_needle)
    feats = tuning.normal_features(demo.sites, demo.normals, with_needle)
    np.testing.assert_array_equal(np.asarray(feats[:, 4:]).sum(axis=0), [24, 20, 24, 24])


@pytest.mark.slow
def test_normal_weighting_gets_a_gradient_through_tpsn_rpm():
    problem = tuning.tuning_problem([0.1])
    log_hp = {k: jnp.log(jnp.float32(v)) for k, v in
              dict(temp_init=0.01, bend_init=0.1, bend_final=1e-3, outlier_prior=0.1,
                   beta_final=1e-2, normal_temp_init=0.5).items()}
    grad = jax.jit(jax.grad(lambda th: tuning.surrogate_loss(
        "tpsn-rpm", log_hp, problem, th, dict(n_iter=4))))(jnp.zeros(tuning.N_FEATURES))
    assert np.all(np.isfinite(np.asarray(grad))) and float(jnp.max(jnp.abs(grad))) > 0


def test_tune_rejects_bad_arguments():
    problem = tuning.tuning_problem([0.1])
    with pytest.raises(ValueError, match="method"):
        tuning.tune("icp", problem)
    with pytest.raises(ValueError, match="learn_normal_weights"):
        tuning.tune("tps-rpm", problem, learn_normal_weights=True)
    with pytest.raises(ValueError, match="n_steps"):
        tuning.tune("tps-rpm", problem, n_steps=-1)
