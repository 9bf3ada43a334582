"""The MJX erasing task: scene, recorded demos, learned gains, a toy batched comparison.

One compiled IK program and one compiled physics program (batch 5) serve every test here.
"""

import jax
import numpy as np
import pytest

from tpsn_jax.sim import erasing_demos, erasing_experiment, erasing_rollout
from tpsn_jax.sim import erasing_scene, kinematics, model

pytestmark = pytest.mark.timeout(600)

BUCKET = 5
TOY_SCENES = erasing_experiment.EXPERIMENT_SCENES["toy"]


@pytest.fixture(scope="module")
def scene():
    return erasing_scene.build_model()


@pytest.fixture(scope="module")
def demos(scene):
    return erasing_demos.record_demonstrations(bucket=BUCKET, model=scene)


@pytest.fixture(scope="module")
def comparison(demos, scene):
    return erasing_experiment.compare(demos, TOY_SCENES, bucket=BUCKET, model=scene)


def test_shipped_model_matches_the_generator_and_copies_the_insertion_arm():
    from mujoco import mjx

    assert erasing_scene.model_path().read_text() == erasing_scene.build_mjcf()
    arm = erasing_scene._arm_block()
    assert arm in model.build_mjcf()  # the kinematic chain is the insertion model's, verbatim
    m = erasing_scene.load_model()
    assert (m.nq, m.nv, m.nu) == (7, 7, 7)
    mjx.put_model(m)
    assert kinematics.arm_chain(m) == kinematics.pr2_chain()


def test_commanded_demos_follow_the_board_and_bad_input_is_rejected():
    poses, length = erasing_demos.commanded_poses(erasing_demos.DEMO_SPECS[0])
    assert poses.shape == (erasing_demos.N_WAYPOINTS, 4, 4) and 0 < length <= erasing_demos.N_WAYPOINTS
    np.testing.assert_allclose(poses[:, :3, :3], np.broadcast_to(erasing_demos.DOWN, (len(poses), 3, 3)))
    touch = erasing_demos.tool_height_for_contact(erasing_scene.BOARD_TOP)
    lowest = poses[:, 2, 3].min()
    np.testing.assert_allclose(lowest, touch - erasing_demos.DEMO_SPECS[0].depth, atol=1e-12)
    with pytest.raises(ValueError, match="n_waypoints"):
        erasing_demos.commanded_poses(erasing_demos.DEMO_SPECS[1], n_waypoints=40)
    with pytest.raises(ValueError, match="scenes"):
        erasing_experiment.compare(None, [])
    with pytest.raises(ValueError, match=r"scenes\[1\].board_offset"):
        erasing_experiment.compare(None, [(0.03, (0, 0, 0)), (0.03, (0, 0))])
    with pytest.raises(ValueError, match=r"scenes\[0\].grasp_height"):
        erasing_experiment.compare(None, [(float("nan"), (0, 0, 0))])
    with pytest.raises(ValueError, match="mode"):
        erasing_experiment.run_experiment("huge", "unused")
    with pytest.raises(ValueError, match="bucket"):
        erasing_rollout.pad_batch(np.zeros((6, 2)), 5)


def _metrics_reference(force, pos, rot, marks, threshold):
    """Naive float64 loop: a mark is erased from the first step it is under a pressing eraser."""
    erased = np.zeros(len(marks), bool)
    frac = []
    for f, p, r in zip(force, pos, rot):
        for j, mk in enumerate(marks):
            local = r.T @ (mk - p)
            if (f > threshold and abs(local[1]) <= erasing_scene.ERASER_HALF[1]
                    and abs(local[2]) <= erasing_scene.ERASER_HALF[2]):
                erased[j] = True
        frac.append(erased.mean())
    return np.array(frac), erased


def test_erasing_metrics_match_a_numpy_loop():
    rng = np.random.default_rng(0)
    steps, marks = 40, erasing_scene.marks()
    force = rng.uniform(0.0, 8.0, steps)
    pos = np.stack([np.full(steps, erasing_scene.PATH_X), np.linspace(-0.05, -0.22, steps),
                    np.full(steps, erasing_scene.BOARD_TOP + 0.015)], axis=1)
    pos[:, :2] += rng.normal(0.0, 0.02, (steps, 2))
    ang = rng.normal(0.0, 0.3, steps)  # yaw about the vertical
    rot = np.stack([np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
                    @ erasing_demos.DOWN for a in ang])
    want_t, want = _metrics_reference(force, pos, rot, marks, erasing_rollout.FORCE_THRESHOLD)
    got_t, got = jax.jit(erasing_rollout.erasing_metrics)(*(np.asarray(a, np.float32)
                                                    for a in (force, pos, rot, marks)))
    np.testing.assert_array_equal(np.asarray(got), want)
    np.testing.assert_allclose(np.asarray(got_t), want_t, atol=1e-6)
    assert 0 < want.mean() < 1  # the case is not trivial
    # batched (vmap) equals one at a time
    batch = [np.stack([a, a[::-1]]).astype(np.float32) for a in (force, pos, rot)]
    got_bt, got_b = jax.vmap(erasing_rollout.erasing_metrics, in_axes=(0, 0, 0, None))(
        *batch, marks.astype(np.float32))
    rev_t, rev = _metrics_reference(force[::-1], pos[::-1], rot[::-1], marks,
                                    erasing_rollout.FORCE_THRESHOLD)
    np.testing.assert_array_equal(np.asarray(got_b), np.stack([want, rev]))
    np.testing.assert_allclose(np.asarray(got_bt), np.stack([want_t, rev_t]), atol=1e-6)


def test_replaying_each_demo_in_its_own_scene_erases_and_forces_are_jt_consistent(demos):
    assert np.all(demos.ik_error < 1e-3)
    np.testing.assert_array_equal(demos.erased[:, -1], 1.0)
    for k, length in enumerate(demos.lengths):
        # steady wiping (middle third): the vertical wrench from the joint torques balances the
        # contact normal force the solver reports at the same steps
        steps = np.arange(length // 3, 2 * length // 3)
        normal = demos.force[k, steps * erasing_scene.STEPS_PER_WAYPOINT]
        assert normal.min() > erasing_rollout.FORCE_THRESHOLD
        np.testing.assert_allclose(-demos.forces[k, steps, 2], normal, rtol=0.15, atol=1.0)
    # pressing deeper presses harder
    depth = np.array([s.depth for s in demos.specs])
    mean_force = [demos.force[k][demos.force[k] > 1].mean() for k in range(len(depth))]
    assert np.corrcoef(depth, mean_force)[0, 1] > 0.5


def test_learned_gains_are_finite_and_non_negative(demos, comparison):
    kp = comparison.gains
    assert np.all(np.isfinite(kp)) and np.all(np.isfinite(comparison.mean_force))
    sym = 0.5 * (kp + np.swapaxes(kp, -1, -2))
    scale = np.abs(kp).max()
    assert np.linalg.eigvalsh(sym).min() >= -1e-4 * scale
    assert np.all(np.diagonal(kp, axis1=-2, axis2=-1) >= -1e-4 * scale)
    # the feed-forward force presses down while wiping, as hard as the demos did on average (the
    # board is only translated, so the warp's Jacobian is the identity)
    length = int(comparison.reference_length[0])
    wipe = slice(length // 3, 2 * length // 3)
    ff = np.median(comparison.mean_force[0, wipe, 2])
    demo_mean = np.mean([np.median(demos.forces[k, demos.lengths[k] // 3:2 * demos.lengths[k] // 3,
                                                2]) for k in range(len(demos.specs))])
    assert ff < -erasing_rollout.FORCE_THRESHOLD
    np.testing.assert_allclose(ff, demo_mean, rtol=0.2)


def test_toy_batched_comparison_baseline_loses_contact_impedance_erases(comparison):
    assert comparison.controller == ("kinematic", "impedance") * len(TOY_SCENES)
    assert np.all(comparison.finite) and np.all(comparison.ik_error < 1e-3)
    kin = comparison.erased[0::2]
    imp = comparison.erased[1::2]
    assert np.all(kin < 0.2), kin
    assert np.all(imp > 0.9), imp
    assert np.all(comparison.force[0::2].max(axis=1) < erasing_rollout.FORCE_THRESHOLD)
    assert comparison.erased_t.shape == comparison.force.shape
    assert np.all(np.diff(comparison.erased_t, axis=1) >= 0)  # erased marks stay erased


def test_cli_erase_toy_writes_the_table_figure_and_json(demos, tmp_path, capsys):
    from tpsn_jax import cli

    out = tmp_path / "force"
    assert cli.main(["erase", "--toy", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "impedance" in text and "kinematic" in text
    for name in ("erasing.md", "erasing.json", "erasing.png"):
        assert (out / name).stat().st_size > 200


@pytest.mark.slow
def test_full_experiment_baseline_fails_and_impedance_erases_when_the_eraser_is_held_higher(
        tmp_path):
    summary = erasing_experiment.run_experiment("full", str(tmp_path))
    rows = summary["episodes"]
    assert all(r["finite"] for r in rows)
    for r in rows:
        if r["controller"] == "impedance":
            assert r["erased_fraction"] > 0.9, r
        elif r["grasp_height_m"] >= 0.01:
            assert r["erased_fraction"] < 0.1, r
        else:
            assert r["erased_fraction"] > 0.9, r  # held as in the demos, the baseline erases too
