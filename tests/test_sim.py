"""The MJX insertion task: model, demo, IK, rollouts (small batches, one physics compile)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tpsn_jax.sim import episodes, insertion, methods, model

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def demo():
    return insertion.demonstration()


@pytest.fixture(scope="module")
def scene():
    return insertion.build_model()


@pytest.fixture(scope="module")
def rollout(demo, scene):
    """One compiled batch of 3 episodes, reused by every physics test."""
    def run(poses_b, offsets_b):
        out, _, ik_err = insertion.execute_jit(scene.mjx, scene.chain,
                                               jnp.asarray(poses_b, jnp.float32),
                                               jnp.asarray(offsets_b, jnp.float32),
                                               grasp_step=demo.grasp_step)
        return jax.tree.map(np.asarray, out), np.asarray(ik_err)
    return run


def test_shipped_model_matches_the_generator_and_compiles_for_mjx():
    from mujoco import mjx

    assert model.model_path().read_text() == model.build_mjcf()
    m = model.load_model()
    assert (m.nq, m.nv, m.nu, m.neq) == (14, 13, 7, 1)
    mjx.put_model(m)


def test_observations_follow_fig4(demo):
    obs = insertion.scene_observation(0.1)
    points, sites, normals, hole = obs.points, obs.sites, obs.normals, obs.hole_centre
    assert points.shape == (24, 3) and sites.shape == normals.shape == (68, 3)
    assert obs.groups == {"left_pad": (0, 8), "right_pad": (8, 16), "hole": (16, 24)}
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)
    # every site is a point and carries two or three orthogonal normals (Fig. 4)
    counts = []
    for p in points:
        at = np.all(np.isclose(sites, p), axis=1)
        counts.append(at.sum())
        n = normals[at]
        np.testing.assert_allclose(n @ n.T, np.eye(len(n)), atol=1e-12)
    assert sorted(set(counts)) == [2, 3] and counts.count(2) == 4  # left-pad corners on the table
    np.testing.assert_allclose(hole, np.asarray(model.RIGHT_PAD_CENTRE) - [0.1, 0, 0])
    moved = points[:, 1] < -0.2  # right pad points shift by the offset, the rest do not
    np.testing.assert_allclose(points[moved], demo.points[moved] - [0.1, 0, 0])
    np.testing.assert_allclose(points[~moved], demo.points[~moved])
    # hole-wall normals point into the opening, pad-face normals away from the pad
    lo, hi = obs.groups["hole"]
    wall = np.isin(np.arange(len(sites)), [i for i in range(len(sites))
                                            if np.any(np.all(np.isclose(points[lo:hi], sites[i]),
                                                             axis=1))])
    inward = np.sum((hole - sites[wall])[:, :2] * normals[wall][:, :2], axis=1)
    assert np.all(inward[np.abs(normals[wall][:, 2]) < 0.5] > 0)
    with_needle = insertion.scene_observation(0.1, task=insertion.Task(observe_needle=True))
    assert with_needle.points.shape == (32, 3) and with_needle.groups["needle"] == (0, 8)
    np.testing.assert_allclose(with_needle.points[8:], points)


def test_task_variants_keep_grasp_and_depth_and_set_the_working_height():
    for w in (0.01, 0.04, 0.13):
        task = insertion.Task(working_height=w)
        demo = insertion.demonstration(task)
        pad_top = model.RIGHT_PAD_CENTRE[2] + model.PAD_THICK_HALF
        np.testing.assert_allclose(demo.poses[-1, 2, 3] - pad_top, w, atol=1e-9)
        # the needle's leading end at the end of the demo, carried rigidly from the grasp
        lead = demo.poses[-1, :3, 3] + demo.poses[-1, :3, 2] * (task.grasp_below_centre
                                                                 + task.needle_half[2])
        np.testing.assert_allclose(lead[2], pad_top - insertion.INSERT_DEPTH, atol=1e-9)
        grasp = np.asarray(task.needle_start) - [0, 0, task.grasp_below_centre]
        base = task.needle_start[2] - task.needle_half[2]
        np.testing.assert_allclose(grasp[2] - base, insertion.GRASP_ABOVE_BASE, atol=1e-9)
        gw = int(round(demo.grasp_step / insertion.STEPS_PER_WAYPOINT))
        cmd = insertion.commanded_margins(demo.poses, gw, np.asarray(model.RIGHT_PAD_CENTRE),
                                          task)
        assert max(cmd.values()) < 1e-9, cmd
    assert insertion.Task().needle_half == model.NEEDLE_HALF


def test_commanded_margins_of_a_tilted_yawed_shifted_pose(demo):
    rz = lambda a: np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    rx = lambda a: np.array([[1.0, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    gw = int(round(demo.grasp_step / insertion.STEPS_PER_WAYPOINT))
    hole = np.asarray(model.RIGHT_PAD_CENTRE, float)
    # every insertion waypoint rotated by 10 deg about the vertical, tilted 5 deg about x
    turned = demo.poses.copy()
    turned[40:, :3, :3] = rz(np.radians(10)) @ rx(np.radians(5)) @ demo.poses[40:, :3, :3]
    cmd = insertion.commanded_margins(turned, gw, hole)
    assert np.degrees(cmd["tilt"]) == pytest.approx(5.0, abs=1e-6)
    assert np.degrees(cmd["yaw"]) == pytest.approx(10.0, abs=0.1)
    # the needle hangs 10 cm below the tool, the mid-plane is 5 cm below the tool at the end
    assert cmd["lateral"] == pytest.approx(np.tan(np.radians(5)) * 0.05, rel=0.05)
    # entering, the tool is ~10 cm above the top face: the offset there is ~tan(5 deg) * 0.1
    assert cmd["entry"] == pytest.approx(np.tan(np.radians(5)) * 0.10, rel=0.1)
    # a grasp 3 mm further along the approach axis carries the needle 3 mm off in the hand
    early = demo.poses.copy()
    early[gw, 0, 3] -= 0.003
    cmd = insertion.commanded_margins(early, gw, hole)
    assert cmd["grasp"] == pytest.approx(0.003) and cmd["lateral"] == pytest.approx(0.003)
    assert cmd["entry"] == pytest.approx(0.003) and cmd["tilt"] < 1e-9
    # a trajectory that stops above the pad never enters
    high = demo.poses.copy()
    high[35:, 2, 3] += 0.2
    assert np.isinf(insertion.commanded_margins(high, gw, hole)["entry"])
    # batched: leading axes broadcast
    both = insertion.commanded_margins(np.stack([demo.poses, early]), gw, np.stack([hole, hole]))
    np.testing.assert_allclose(both["entry"], [0.0, 0.003], atol=1e-9)


def test_demo_is_a_rotation_trajectory_with_a_180_degree_roll(demo):
    rot = demo.poses[:, :3, :3]
    np.testing.assert_allclose(np.swapaxes(rot, 1, 2) @ rot, np.tile(np.eye(3), (len(rot), 1, 1)),
                               atol=1e-9)
    np.testing.assert_allclose(rot[0], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(rot[-1], np.diag([1.0, -1.0, -1.0]), atol=1e-9)


def test_ik_reaches_targets_within_limits(demo, scene):
    from tpsn_jax.sim import kinematics

    poses = jnp.asarray(demo.poses, jnp.float32)
    ik = jax.jit(insertion.inverse_kinematics, static_argnums=0)
    q, perr, rerr = ik(scene.chain, poses)
    assert float(jnp.max(perr)) < 1e-3 and float(jnp.max(rerr)) < 1e-2
    lo, hi = kinematics.joint_limits(scene.chain)
    q = np.asarray(q)
    assert np.all(q >= lo - 1e-6) and np.all(q <= hi + 1e-6)
    # an unreachable target (2 m away) is approached, never leaves the limits
    far = poses.at[:, 0, 3].add(2.0)
    q_far, perr_far, _ = ik(scene.chain, far)
    assert float(jnp.min(perr_far)) > 0.5
    assert np.all(np.asarray(q_far) >= lo - 1e-6) and np.all(np.asarray(q_far) <= hi + 1e-6)


def test_demo_succeeds_unwarped_demo_fails_when_the_pad_moves_and_wrong_trajectory_fails(demo,
                                                                                           rollout):
    wrong = demo.poses.copy()
    wrong[:, 1, 3] += 0.05  # misses the needle
    out, ik_err = rollout(np.stack([demo.poses, demo.poses, wrong]),
                          [[0, 0, 0], [-0.15, 0, 0], [0, 0, 0]])
    assert out.success.tolist() == [True, False, False]
    assert out.depth[0] > insertion.MIN_DEPTH and out.lateral[0] < insertion.LATERAL_TOL
    assert out.grasped.tolist() == [True, True, False]
    assert out.lateral[1] > 0.1  # went where the hole used to be
    assert np.all(out.finite) and np.all(ik_err < 1e-3)


def test_batched_equals_looped_and_divergence_is_a_failure(demo, rollout):
    bad = demo.poses.copy()
    bad[30:, 0, 3] = np.nan  # a corrupted trajectory
    mixed, _ = rollout(np.stack([bad, demo.poses, demo.poses]), [[0, 0, 0]] * 3)
    same, _ = rollout(np.stack([demo.poses] * 3), [[0, 0, 0]] * 3)
    assert not mixed.success[0] and not mixed.finite[0]
    assert insertion.failure_reason(mixed)[0] == "blow-up: non-finite state"
    assert np.all(mixed.reason[1:] == 0) and np.all(mixed.peak_speed[1:] < insertion.MAX_SPEED)
    assert np.all(np.isfinite(mixed.needle_pos)) and np.all(np.isfinite(mixed.depth))
    for field in ("success", "depth", "lateral", "angle", "needle_pos"):
        np.testing.assert_allclose(getattr(mixed, field)[1:], getattr(same, field)[1:], atol=1e-6)


def test_registration_transfers_the_demo_to_a_moved_pad(demo):
    (ys, ss, vs), holes = episodes.test_observations([0.1])
    obs = tuple(np.asarray(a, np.float32) for a in (demo.points, demo.sites, demo.normals))
    f = methods.register("tps-rpm", obs[0], ys[0], **methods.DEFAULTS["tps-rpm"])
    hole = np.asarray(model.RIGHT_PAD_CENTRE, np.float32)
    np.testing.assert_allclose(np.asarray(f(hole[None]))[0], hole + holes[0], atol=5e-3)
    needle = np.asarray(model.NEEDLE_START, np.float32)
    np.testing.assert_allclose(np.asarray(f(needle[None]))[0], needle, atol=5e-3)
    with pytest.raises(ValueError, match="method"):
        methods.register("icp", obs[0], obs[0])
    with pytest.raises(ValueError, match="method"):
        episodes.run_episodes("tps_rpm", [0.0])  # the old underscored names are gone
    with pytest.raises(ValueError, match="y_normals"):
        methods.register("tpsn-rpm", obs[0], ys[0])


def test_chain_kinematics_equal_mujoco_site_pose_and_jacobian():
    import mujoco

    from tpsn_jax.sim import kinematics

    m = model.load_model()
    chain = kinematics.arm_chain(m)
    assert chain == kinematics.pr2_chain() and hash(chain) == hash(kinematics.pr2_chain())
    d = mujoco.MjData(m)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool")
    lo, hi = kinematics.joint_limits(chain)
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        for _ in range(4):
            q = rng.uniform(np.maximum(lo, -3.0), np.minimum(hi, 3.0))
            d.qpos[:7] = q
            mujoco.mj_forward(m, d)
            pos, rot, jac = kinematics.tool_pose_and_jacobian(chain, jnp.asarray(q))
            jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            mujoco.mj_jacSite(m, d, jp, jr, site)
            np.testing.assert_allclose(pos, d.site_xpos[site], atol=1e-12)
            np.testing.assert_allclose(rot, d.site_xmat[site].reshape(3, 3), atol=1e-12)
            np.testing.assert_allclose(jac, np.vstack([jp[:, :7], jr[:, :7]]), atol=1e-12)


def test_servo_controls_interpolate_waypoints_with_velocity_feed_forward():
    from tpsn_jax.sim import mujoco_physics

    q = np.cumsum(np.random.default_rng(1).normal(size=(2, 4, 7)) * 0.1, axis=1)
    ctrl = mujoco_physics.servo_controls(q)
    spw = insertion.STEPS_PER_WAYPOINT
    assert ctrl.shape == (2, 4 * spw, 7)
    gain = np.array([kv / kp for kp, kv in model.JOINT_GAINS.values()])
    qd = (q[:, 1] - q[:, 0]) / insertion.CONTROL_DT
    half = q[:, 0] + 0.5 * (q[:, 1] - q[:, 0])
    np.testing.assert_allclose(ctrl[:, spw // 2], half + gain * qd, atol=1e-12)
    np.testing.assert_allclose(ctrl[:, -1], q[:, -1], atol=1e-12)  # no feed-forward at the end


def test_c_mujoco_backend_agrees_with_mjx_on_the_same_joint_targets(demo, rollout, scene):
    """Same scene, controller and checks; contact code differs slightly (C vs MJX)."""
    from tpsn_jax.sim import mujoco_physics

    shifted = demo.poses.copy()
    shifted[20:, 0, 3] += 0.006  # needle 6 mm off the hole: blocked on the rim
    wrong = demo.poses.copy()
    wrong[:, 1, 3] += 0.05  # misses the needle
    poses = np.stack([demo.poses, shifted, wrong])
    offsets = np.zeros((3, 3))
    mjx_out, _ = rollout(poses, offsets)
    ik = jax.jit(jax.vmap(lambda p: insertion.inverse_kinematics(scene.chain, p)))
    q, _, _ = ik(jnp.asarray(poses, jnp.float32))
    c_out = mujoco_physics.simulate_batch(scene.mj, np.asarray(q), offsets, demo.grasp_step)
    assert c_out.success.tolist() == mjx_out.success.tolist() == [True, False, False]
    assert c_out.reason.tolist() == mjx_out.reason.tolist()
    assert c_out.grasped.tolist() == [True, True, False]
    np.testing.assert_allclose(c_out.depth[0], mjx_out.depth[0], atol=2e-3)
    np.testing.assert_allclose(c_out.needle_pos[0], mjx_out.needle_pos[0], atol=2e-3)
    assert np.all(c_out.peak_speed < insertion.MAX_SPEED) and np.all(c_out.finite)
    with pytest.raises(ValueError, match="grasp_step"):
        mujoco_physics.simulate_batch(scene.mj, np.asarray(q), offsets, 10 ** 6)
    # a corrupted trajectory and a blow-up (a huge joint target jump) are non-finite episodes,
    # as in MJX, not silently reset by MuJoCo
    bad = np.asarray(q).copy()
    bad[0, 30:, 0] = np.nan
    bad[1, 40:, 1] += 1e6
    out = mujoco_physics.simulate_batch(scene.mj, bad[:2], offsets[:2], demo.grasp_step)
    assert not out.finite.any() and not out.success.any()
    assert insertion.failure_reason(out) == ["blow-up: non-finite state"] * 2


def test_a_batched_model_field_under_vmap_equals_a_loop_of_single_rollouts(demo, scene):
    """The MJX model is an argument: joint damping batched by ``vmap`` equals one run per value.

    The first second of the demo (grasp, lift: no sliding contact, so no chaos that would
    amplify the rounding differences between a batched and an unbatched program).  Tolerance
    1e-4: float32 rounding of the two programs accumulates over the steps (peak speed 2.4e-5
    relative apart on an AMD EPYC CPU); a field the batch ignored would move it by ~1e-1.
    """
    q, _, _ = jax.jit(insertion.inverse_kinematics, static_argnums=0)(
        scene.chain, jnp.asarray(demo.poses[:20], jnp.float32))
    dampings = jnp.stack([scene.mjx.dof_damping * s for s in (0.25, 4.0)])
    offset = jnp.zeros(3, jnp.float32)

    def one(damping):
        return insertion.simulate(scene.mjx.replace(dof_damping=damping), q, offset,
                                  demo.grasp_step)

    batched = jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(dampings))
    single = jax.jit(one)
    looped = [jax.tree.map(np.asarray, single(d)) for d in dampings]
    for i, out in enumerate(looped):
        for field in ("grasped", "finite", "reason", "needle_pos", "needle_rot", "peak_speed"):
            np.testing.assert_allclose(getattr(batched, field)[i], getattr(out, field),
                                       rtol=1e-4, atol=1e-4, err_msg=field)
    assert np.all(batched.finite) and np.all(batched.grasped)
    # the field took effect: the damping changes how fast the arm moves and where the needle is
    assert abs(batched.peak_speed[0] - batched.peak_speed[1]) > 1e-3
    assert np.max(np.abs(batched.needle_pos[0] - batched.needle_pos[1])) > 1e-5


def test_compiled_programs_are_keyed_on_the_model_value(scene):
    """Two builds of one scene share compiled programs; a changed field gets its own."""
    again = insertion.build_model()
    assert again.mjx is not scene.mjx and again.chain == scene.chain
    assert insertion.model_fingerprint(again.mjx) == insertion.model_fingerprint(scene.mjx)
    changed = scene.mjx.replace(geom_friction=scene.mjx.geom_friction * 0.5)
    assert insertion.model_fingerprint(changed) != insertion.model_fingerprint(scene.mjx)
    longer = insertion.build_model(insertion.Task(working_height=0.08))
    assert insertion.model_fingerprint(longer.mjx) != insertion.model_fingerprint(scene.mjx)
