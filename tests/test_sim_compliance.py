"""The compliant insertion: Cartesian impedance of the tool in the final descent (C MuJoCo)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tpsn_jax.sim import insertion, mujoco_physics

pytestmark = pytest.mark.timeout(240)

STIFF = insertion.DEFAULT_TASK
COMPLIANT = insertion.Task(compliance=insertion.Compliance())
AWAY = np.array([[0.0, 0.3, 0.0]])  # the right pad 30 cm aside: the descent is in free space


@pytest.fixture(scope="module")
def setup():
    demo = insertion.demonstration()
    stiff, comp = insertion.build_model(STIFF), insertion.build_model(COMPLIANT)
    q, _, _ = insertion.inverse_kinematics(stiff.chain, jnp.asarray(demo.poses, jnp.float32))
    q = np.asarray(q, float)[None]
    fk = jax.jit(jax.vmap(lambda qq: insertion.kinematics.tool_pose_and_jacobian(
        stiff.chain, qq)[0]))
    tool = lambda qs: np.asarray(fk(jnp.asarray(qs[0, :, :7], jnp.float32)), float)
    switch = int(round(COMPLIANT.compliance.start_time / insertion.DT))
    return demo, stiff, comp, q, tool, switch


def _run(setup, task, offsets=AWAY, push=None):
    demo, stiff, comp, q, tool, _ = setup
    m = comp.mj if task.compliance is not None else stiff.mj
    out, qs = mujoco_physics.simulate_batch_states(m, q, offsets, demo.grasp_step, task,
                                                   push_b3=push)
    return out, tool(qs)


def test_compliant_model_adds_a_target_frame_and_six_site_actuators_that_start_off(setup):
    import mujoco

    _, stiff, comp, _, _, _ = setup
    m = comp.mj
    assert (m.nu, m.nmocap, stiff.mj.nu, stiff.mj.nmocap) == (13, 2, 7, 1)
    cart = slice(7, 13)
    assert np.all(m.actuator_trntype[cart] == mujoco.mjtTrn.mjTRN_SITE)
    np.testing.assert_array_equal(m.actuator_gear[cart], np.eye(6))
    assert np.all(m.actuator_gainprm[cart, 0] == 0) and np.all(m.actuator_biasprm[cart] == 0)
    kp, kv = COMPLIANT.compliance.gains()
    np.testing.assert_allclose(kp, [250, 250, 25000, 200, 200, 200])
    np.testing.assert_allclose(kv, 2 * np.sqrt(kp * [5, 5, 5, 0.3, 0.3, 0.3]))


def test_compliant_descent_tracks_a_free_space_trajectory_as_the_stiff_one_does(setup):
    _, _, _, _, _, switch = setup
    out_s, tool_s = _run(setup, STIFF)
    out_c, tool_c = _run(setup, COMPLIANT)
    assert not out_s.success[0] and not out_c.success[0]  # the pad is away: nothing to hit
    gap = np.linalg.norm(tool_c - tool_s, axis=1)
    assert gap[:switch].max() < 1e-6  # identical until the final descent
    assert gap[switch:].max() < 1.5e-3, gap[switch:].max()
    assert gap[-1] < 1e-3
    # and the stiff three-rollout path equals the committed two-rollout one
    demo, stiff, _, q, _, _ = setup
    two = mujoco_physics.simulate_batch(stiff.mj, q, AWAY, demo.grasp_step, STIFF)
    np.testing.assert_allclose(out_s.needle_pos, two.needle_pos, atol=2e-4)


def test_compliant_descent_inserts_the_unwarped_demo(setup):
    out, _ = _run(setup, COMPLIANT, offsets=np.zeros((1, 3)))
    assert out.success[0], insertion.failure_reason(out)


@pytest.mark.parametrize("axis", [0, 1])
def test_compliant_descent_yields_laterally_under_a_pushed_contact(setup, axis):
    """A constant 1 N side force on the needle through the final descent moves the tool by
    about force / lateral stiffness (250 N/m plus the servos' 0.1 %: 2-4.5 mm) in the
    compliant arm, by less than a tenth of that in the stiff one."""
    push = np.zeros((1, 3))
    push[0, axis] = 1.0
    moved = {}
    for name, task in (("stiff", STIFF), ("compliant", COMPLIANT)):
        _, free = _run(setup, task)
        _, pushed = _run(setup, task, push=push)
        moved[name] = (pushed[-1] - free[-1])
    assert 2e-3 < moved["compliant"][axis] < 4.5e-3, moved
    assert abs(moved["stiff"][axis]) < 0.1 * moved["compliant"][axis], moved


def test_compliant_descent_stays_stiff_axially(setup):
    push = np.array([[0.0, 0.0, -5.0]])  # 5 N along the needle axis (the tool's z points down)
    _, free = _run(setup, COMPLIANT)
    _, pushed = _run(setup, COMPLIANT, push=push)
    assert abs(pushed[-1, 2] - free[-1, 2]) < 5e-4  # 25 kN/m: 0.2 mm


def test_bad_compliance_and_backends_are_clear_errors(setup):
    demo, stiff, comp, q, _, _ = setup
    with pytest.raises(ValueError, match="lateral"):
        insertion.Compliance(lateral=0.0)
    with pytest.raises(ValueError, match="joint_scale"):
        insertion.Compliance(joint_scale=2.0)
    with pytest.raises(TypeError, match="compliance"):
        insertion.Task(compliance=250.0)
    with pytest.raises(ValueError, match="compliant model"):
        mujoco_physics.simulate_batch(stiff.mj, q, AWAY, demo.grasp_step, COMPLIANT)
    with pytest.raises(ValueError, match="C MuJoCo"):
        insertion.simulate(comp.mjx, jnp.asarray(q[0], jnp.float32), jnp.zeros(3),
                           demo.grasp_step, COMPLIANT)
