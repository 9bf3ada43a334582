import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.test_util import check_grads

import tpsn_jax as tj
from tpsn_jax._src import multidemo, multidemo_scenes


def _tiny(n_demos=3, seed=0, n_tests=4):
    task = multidemo_scenes.towel_fold_task(n_demos=n_demos, n_tests=n_tests, seed=seed, t_len=20)
    return task


def _run(task, scene=0, dtype=np.float32, **kw):
    cast = lambda a: np.asarray(a, dtype)
    return tj.trajectory_aware_registration(
        cast(task["demo_clouds"]), cast(task["demo_trajectories"]), cast(task["test_clouds"][scene]),
        demo_cloud_masks=task["demo_masks"], test_mask=task["test_masks"][scene], **kw)


@pytest.mark.parametrize("registration", ["soft_chamfer", "gmm_l2"])
def test_objective_gradient_matches_finite_differences(registration):
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        k, n, t = 2, 10, 6
        clouds = rng.uniform(0, 0.3, (k, n, 3))
        masks = np.ones((k, n), bool)
        masks[1, -2:] = False
        traj = rng.uniform(0, 0.3, (k, t, 3))
        test = rng.uniform(0, 0.3, (12, 3))
        params = multidemo.MultiDemoParams(*(jnp.asarray(v) for v in (1.0, 1e-3, 5.0, 0.05, 0.01,
                                                                        0.1)))
        w_t = jnp.asarray(rng.uniform(0.2, 1.0, t))
        terms, _ = multidemo.make_objective(jnp.asarray(clouds), jnp.asarray(masks),
                                            jnp.asarray(traj), w_t, jnp.asarray(test),
                                            jnp.ones(12, bool), params, "trajectory_aware",
                                            registration)
        loss = lambda g, aff, s: sum(terms((g, aff), s)[:3])
        g0 = jnp.asarray(0.01 * rng.normal(size=(k, n, 3)))
        aff0 = jnp.asarray(np.tile(np.vstack([np.zeros(3), np.eye(3)]), (k, 1, 1))
                           + 0.01 * rng.normal(size=(k, 4, 3)))
        check_grads(loss, (g0, aff0, 0.04), order=1, modes=["rev"], eps=1e-6, atol=1e-6, rtol=1e-6)


def test_without_the_variance_term_the_joint_solve_is_k_independent_solves():
    task = _tiny()
    with jax.enable_x64(True):
        joint = _run(task, dtype=np.float64, mode="ablated", n_steps=30)
        for k in range(3):
            sub = dict(task, demo_clouds=task["demo_clouds"][k:k + 1],
                       demo_masks=task["demo_masks"][k:k + 1],
                       demo_trajectories=task["demo_trajectories"][k:k + 1])
            alone = _run(sub, dtype=np.float64, mode="ablated", n_steps=30)
            np.testing.assert_allclose(joint.warps.w_nd[k], alone.warps.w_nd[0], rtol=1e-7,
                                       atol=1e-9)
            np.testing.assert_allclose(joint.warps.aff_Dd[k], alone.warps.aff_Dd[0], atol=1e-9)


def test_permuting_the_demos_permutes_the_result():
    task = _tiny(n_demos=4)
    perm = np.array([0, 3, 1, 2])  # DTW aligns to the first demo: keep it first
    shuffled = dict(task, demo_clouds=task["demo_clouds"][perm], demo_masks=task["demo_masks"][perm],
                    demo_trajectories=task["demo_trajectories"][perm])
    with jax.enable_x64(True):
        a = _run(task, dtype=np.float64, n_steps=30)
        b = _run(shuffled, dtype=np.float64, n_steps=30)
        np.testing.assert_allclose(b.warps.w_nd, np.asarray(a.warps.w_nd)[perm], atol=1e-9)
        np.testing.assert_allclose(b.mean_trajectory, a.mean_trajectory, atol=1e-9)


def test_a_single_demo_degenerates_gracefully():
    task = _tiny(n_demos=1)
    aware = _run(task, n_steps=20)
    ablated = _run(task, n_steps=20, mode="ablated")
    single = _run(task, n_steps=20, mode="single_demo")
    assert np.all(np.isfinite(np.asarray(aware.mean_trajectory)))
    np.testing.assert_allclose(aware.mean_trajectory, ablated.mean_trajectory, atol=1e-5)
    np.testing.assert_allclose(np.asarray(aware.trace.variance), 0.0, atol=1e-12)
    assert int(single.chosen) == 0


def test_one_compilation_and_no_python_loop_over_demos_or_steps():
    task = _tiny(n_demos=3)
    opt = optax.adam(1e-3)
    _run(task, n_steps=15, optimizer=opt)
    size = multidemo._multidemo_jit._cache_size()
    _run(task, scene=1, n_steps=15, optimizer=opt, var_coef=3.0, bend_coef=1e-3,
         bandwidth_init=0.08)
    assert multidemo._multidemo_jit._cache_size() == size

    def count_eqns(n_demos, n_steps):
        t = _tiny(n_demos=n_demos)
        f32 = lambda a: jnp.asarray(a, jnp.float32)
        fn = lambda c, q, y: tj.trajectory_aware_registration(c, q, y, n_steps=n_steps)
        jaxpr = jax.make_jaxpr(fn)(f32(t["demo_clouds"]), f32(t["demo_trajectories"]),
                                   f32(t["test_clouds"][0]))
        return len(str(jaxpr).splitlines())

    assert count_eqns(2, 10) == count_eqns(5, 10) == count_eqns(2, 40)


def test_lbfgs_runs_and_lowers_the_objective():
    task = _tiny()
    # a fixed bandwidth, so that the objective is the same function at every step
    res = _run(task, n_steps=10, optimizer=optax.lbfgs(), bandwidth_init=0.02,
               bandwidth_final=0.02)
    total = np.asarray(res.trace.total)
    assert np.all(np.isfinite(total)) and total[-1] < total[0]


@pytest.mark.parametrize("experiment", ["box", "towel"])
def test_tiny_instance_trajectory_aware_beats_the_ablation(experiment):
    n_tests = 20
    if experiment == "box":
        task = multidemo_scenes.box_pick_task(n_demos=5, n_tests=n_tests, seed=0)
        error = lambda mean: np.linalg.norm(mean[:, task["grasp_step"], :2] - task["test_bottles"],
                                            axis=1)
    else:
        task = multidemo_scenes.towel_fold_task(n_demos=5, n_tests=n_tests, seed=0)
        error = lambda mean: np.abs(mean[:, -1, 0] - task["test_tapes"])
    f32 = lambda a: np.asarray(a, np.float32)
    success = {}
    for mode in ("ablated", "trajectory_aware"):
        run = jax.vmap(lambda c, m: tj.trajectory_aware_registration(
            f32(task["demo_clouds"]), f32(task["demo_trajectories"]), c,
            demo_cloud_masks=task["demo_masks"], test_mask=m, mode=mode).mean_trajectory)
        mean = np.asarray(run(f32(task["test_clouds"]), task["test_masks"]))
        success[mode] = float(np.mean(error(mean) < 0.02))  # the experiments' 2 cm success
    assert success["trajectory_aware"] > success["ablated"], success


def test_bad_input():
    task = _tiny()
    with pytest.raises(ValueError, match="mode"):
        _run(task, mode="best")
    with pytest.raises(ValueError, match="demo_trajectories"):
        tj.trajectory_aware_registration(task["demo_clouds"], task["demo_trajectories"][:2],
                                         task["test_clouds"][0])
    with pytest.raises(ValueError, match="bandwidth_init"):
        _run(task, bandwidth_init=0.001, bandwidth_final=0.01)
