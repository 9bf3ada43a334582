import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.test_util import check_grads

import tpsn_jax as tj
from tpsn_jax._src import multidemo, multidemo_scenes

# the solver option of the second round (benchmarks/results/multidemo2/tuning.md)
ROUND2 = dict(solver="gradient_affine", kw=dict(bandwidth_init=0.1, n_steps=400, var_coef=0.1))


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
            # (the descents solve normal equations of condition ~1e9: float64 rounding of the
            # batched and the single solve differ by ~1e-7 relative)
            np.testing.assert_allclose(joint.warps.w_nd[k], alone.warps.w_nd[0], rtol=1e-6,
                                       atol=1e-7)
            np.testing.assert_allclose(joint.warps.aff_Dd[k], alone.warps.aff_Dd[0], atol=1e-7)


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
               bandwidth_final=0.02, solver="gradient")
    total = np.asarray(res.trace.total)
    assert np.all(np.isfinite(total)) and total[-1] < total[0]


# the box case is the suite's slowest test (about 90 s on 2 busy cores): it runs with -m slow
@pytest.mark.parametrize("experiment", [pytest.param("box", marks=pytest.mark.slow), "towel"])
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


def _joint_reference(centres, masks, targ, wt, tw, bend, rot, reg_coef):
    """Float64 NumPy minimiser of the joint M-step objective (KKT system, one per coordinate).

    Unknowns per demo: kernel weights ``w`` on the valid centres and the affine ``a``; then the
    consensus ``c``.  Objective: ``sum_k [reg_coef sum_i wt_ki |f_k(x_i) - targ_ki|^2
    + bend w_k^T K_k w_k + sum_a rot_a |B_k[a] - e_a|^2 + sum_t tw_t |f_k(q_t) - c_t|^2]`` with
    ``P_k^T w_k = 0``.
    """
    k_demo, big_n, d = centres.shape
    n = targ.shape[1]
    t_len = big_n - n
    blocks, offs = [], []
    size = 0
    for k in range(k_demo):
        idx = np.flatnonzero(masks[k])
        offs.append((size, idx))
        size += len(idx) + d + 1
    c_off = size
    size += t_len
    n_con = sum(d + 1 for _ in range(k_demo))
    out = []
    for coord in range(d):
        h = np.zeros((size, size))
        g = np.zeros(size)
        cons = np.zeros((n_con, size))
        for k in range(k_demo):
            off, idx = offs[k]
            z = centres[k, idx]
            kmat = -np.linalg.norm(z[:, None] - z[None, :], axis=-1)  # 3-D TPS kernel -r
            p = np.hstack([np.ones((len(idx), 1)), z])
            rows = np.hstack([kmat, p])  # f at every valid centre, in (w, a)
            nw = len(idx)
            sl = slice(off, off + nw + d + 1)
            weights = np.zeros(len(idx))
            target = np.zeros(len(idx))
            is_traj = idx >= n
            cloud_i = idx[~is_traj]
            weights[~is_traj] = reg_coef * wt[k, cloud_i]
            target[~is_traj] = targ[k, cloud_i, coord]
            weights[is_traj] = tw[k, idx[is_traj] - n]
            h[sl, sl] += rows.T @ (weights[:, None] * rows)
            g[sl] += rows.T @ (weights * target * (~is_traj))
            # the trajectory rows pull towards c: + tw (f - c)^2
            tr = np.flatnonzero(is_traj)
            for j in tr:
                t = idx[j] - n
                h[sl, c_off + t] -= weights[j] * rows[j]
                h[c_off + t, sl] -= weights[j] * rows[j]
                h[c_off + t, c_off + t] += weights[j]
            h[off:off + nw, off:off + nw] += bend * kmat
            for ax in range(d):  # rotation term on the linear part's row ``ax``
                col = off + nw + 1 + ax
                h[col, col] += rot[ax]
                g[col] += rot[ax] * (1.0 if ax == coord else 0.0)
            cons[(d + 1) * k:(d + 1) * (k + 1), off:off + nw] = p.T
        kkt = np.block([[2 * h, cons.T], [cons, np.zeros((n_con, n_con))]])
        rhs = np.concatenate([2 * g, np.zeros(n_con)])
        sol = np.linalg.lstsq(kkt, rhs, rcond=None)[0]
        out.append(sol)
    out = np.stack(out, -1)
    w = np.zeros((k_demo, big_n, d))
    aff = np.zeros((k_demo, d + 1, d))
    for k, (off, idx) in enumerate(offs):
        w[k, idx] = out[off:off + len(idx)]
        aff[k] = out[off + len(idx):off + len(idx) + d + 1]
    return w, aff, out[c_off:c_off + t_len]


def test_joint_fit_is_the_exact_joint_minimiser():
    rng = np.random.default_rng(0)
    k_demo, n, t_len, d = 3, 9, 5, 3
    with jax.enable_x64(True):
        clouds = rng.uniform(0, 0.3, (k_demo, n, d))
        masks = np.ones((k_demo, n), bool)
        masks[1, -2:] = False
        traj = rng.uniform(0, 0.3, (k_demo, t_len, d))
        step_mask = np.array([True, True, True, True, False])
        w_t = rng.uniform(0.2, 1.0, t_len) * step_mask
        test = rng.uniform(0, 0.3, (7, d))
        rot = np.array([1e-3, 2e-3, 0.1])
        js = multidemo.joint_systems(jnp.asarray(clouds), jnp.asarray(masks), jnp.asarray(traj),
                                     jnp.asarray(step_mask), jnp.asarray(w_t), jnp.asarray(test),
                                     jnp.ones(7, bool), jnp.asarray(rot), jnp.asarray(2.0), True)
        targ = clouds + 0.02 * rng.normal(size=clouds.shape)
        wt = rng.uniform(0.5, 1.0, (k_demo, n)) / n * masks
        w, aff, values, c = multidemo.joint_fit(js, jnp.asarray(targ), jnp.asarray(wt),
                                                jnp.asarray(1e-3), jnp.asarray(1.5))
        centres = np.concatenate([clouds, traj], axis=1)
        cmask = np.concatenate([masks, np.tile(step_mask, (k_demo, 1))], axis=1)
        tw = np.tile(2.0 * w_t / k_demo, (k_demo, 1))
        w_ref, aff_ref, c_ref = _joint_reference(centres, cmask, targ, wt, tw, 1e-3, rot, 1.5)
        np.testing.assert_allclose(w, w_ref, atol=1e-7)
        np.testing.assert_allclose(aff, aff_ref, atol=1e-8)
        np.testing.assert_allclose(np.asarray(c)[step_mask], c_ref[step_mask], atol=1e-9)
        # the consensus is the mean warped trajectory, and the values are the warps at the centres
        np.testing.assert_allclose(np.asarray(c)[step_mask],
                                   np.asarray(values)[:, n:][:, step_mask].mean(0), atol=1e-9)
        f = tj.ThinPlateSpline(jnp.asarray(centres), w, aff)
        at_centres = np.asarray(jax.vmap(lambda f, p: f(p))(f, jnp.asarray(centres)))
        np.testing.assert_allclose(at_centres[cmask], np.asarray(values)[cmask], atol=1e-10)


def test_joint_rpm_without_the_variance_term_is_k_independent_tps_rpm_bij():
    task = _tiny()
    with jax.enable_x64(True):
        joint = _run(task, dtype=np.float64, mode="ablated", solver="joint_rpm", init_n_iter=8)
        n = task["demo_clouds"].shape[1]
        for k in range(3):
            alone = tj.tps_rpm_bij(tj.Cloud.create(task["demo_clouds"][k],
                                                   mask=task["demo_masks"][k]),
                                   tj.Cloud.create(task["test_clouds"][0],
                                                   mask=task["test_masks"][0]),
                                   n_iter=8, bend_init=0.1, bend_final=1e-4, temp_init=0.01,
                                   temp_final=1e-4)
            x = task["demo_clouds"][k]
            f_k = jax.tree.map(lambda a: a[k], joint.warps)
            np.testing.assert_allclose(f_k(x), alone.warp(x), atol=1e-8)
            np.testing.assert_allclose(np.asarray(f_k.w_nd)[n:], 0.0, atol=1e-10)
            np.testing.assert_allclose(joint.init_cost[k], alone.total_cost, rtol=1e-8)


@pytest.mark.parametrize("solver", ["joint_rpm", "consensus", "gradient_affine"])
def test_new_solvers_permute_with_the_demos_and_reduce_the_spread(solver):
    task = _tiny(n_demos=4)
    perm = np.array([0, 3, 1, 2])
    shuffled = dict(task, demo_clouds=task["demo_clouds"][perm], demo_masks=task["demo_masks"][perm],
                    demo_trajectories=task["demo_trajectories"][perm])
    kw = dict(solver=solver, n_steps=30, init_n_iter=10, em_steps=4)
    with jax.enable_x64(True):
        a = _run(task, dtype=np.float64, **kw)
        b = _run(shuffled, dtype=np.float64, **kw)
        abl = _run(task, dtype=np.float64, mode="ablated", **kw)
    np.testing.assert_allclose(b.warped_trajectories, np.asarray(a.warped_trajectories)[perm],
                               atol=1e-7)
    np.testing.assert_allclose(b.mean_trajectory, a.mean_trajectory, atol=1e-7)
    spread = lambda r: float(np.sum(np.asarray(r.weights)[:, None] * np.var(
        np.asarray(r.warped_trajectories), axis=0)))
    assert spread(a) < spread(abl)
    assert np.all(np.isfinite(np.asarray(a.trace.total)))


def test_bad_solver_arguments():
    task = _tiny()
    with pytest.raises(ValueError, match="solver"):
        _run(task, solver="newton")
    with pytest.raises(ValueError, match="em_steps"):
        _run(task, solver="consensus", em_steps=0)
    with pytest.raises(ValueError, match="registration"):
        _run(task, registration="l1")
    # the independent registrations' arguments are named as the caller wrote them
    with pytest.raises(ValueError, match="init_n_iter"):
        _run(task, init_n_iter=0)
    with pytest.raises(ValueError, match="init_rot_coef"):
        _run(task, init_rot_coef=-1.0)
    with pytest.raises(ValueError, match="n_descents"):
        _run(task, n_descents=0)
    with pytest.raises(ValueError, match="n_descents"):
        _run(task, n_descents=7)  # 2 + K = 5 starts for K = 3
    with pytest.raises(ValueError, match="soft_chamfer"):
        _run(task, registration="gmm_l2")  # the multi-start descent is soft-chamfer's


def _box_2d(bottle, hammer, yaw):
    """A small 2-D box scene: the box outline, a bottle (ring) and a toy hammer (bar and head)."""
    lx, ly, sp = 0.5, 0.36, 0.04
    xs, ys = np.arange(-lx / 2, lx / 2 + 1e-9, sp), np.arange(-ly / 2 + sp, ly / 2 - sp + 1e-9, sp)
    box = np.concatenate([np.stack([xs, np.full_like(xs, -ly / 2)], 1),
                          np.stack([xs, np.full_like(xs, ly / 2)], 1),
                          np.stack([np.full_like(ys, -lx / 2), ys], 1),
                          np.stack([np.full_like(ys, lx / 2), ys], 1)])
    ang = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ring = np.concatenate([bottle + 0.035 * np.stack([np.cos(ang), np.sin(ang)], 1), [bottle]])
    bar = np.concatenate([np.stack([np.linspace(-0.09, 0.05, 6), np.zeros(6)], 1),
                          np.stack([np.full(4, 0.07), np.linspace(-0.04, 0.04, 4)], 1)])
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    return np.concatenate([box, ring, bar @ rot.T + hammer])


def _pick_2d(bottle, t_len=30):
    keys = [(0, np.array([0.0, -0.3])), (10, bottle + [0.0, -0.06]), (20, bottle),
            (t_len - 1, bottle + [0.0, -0.06])]
    traj = np.zeros((t_len, 2))
    for (t0, a), (t1, b) in zip(keys, keys[1:]):
        traj[t0:t1 + 1] = a + np.linspace(0, 1, t1 - t0 + 1)[:, None] * (b - a)
    return traj


def test_the_chosen_solver_leaves_a_wrong_start_that_the_earlier_one_keeps():
    """Demo 0's bottle lies next to where the test hammer is: its independent registration maps
    the bottle onto the hammer.  Started from that registration, the earlier solver keeps it;
    annealing from the affine start with the variance term on from the first step does not."""
    bottles = np.array([[-0.147, -0.034], [-0.024, 0.103], [0.021, -0.053]])
    hammers = [((-0.077, 0.078), 0.71), ((-0.113, -0.042), 1.841), ((0.038, 0.092), 1.161)]
    demos = np.stack([_box_2d(b, np.array(h), y) for b, (h, y) in zip(bottles, hammers)])
    test = _box_2d(np.zeros(2), np.array([-0.15, -0.1]), 2.643)
    trajs = np.stack([_pick_2d(b) for b in bottles])
    f32 = lambda a: np.asarray(a, np.float32)
    grasp_error = lambda res: np.linalg.norm(np.asarray(res.warped_trajectories)[:, 20], axis=1)
    start = tj.tps_rpm_bij(f32(demos[0]), f32(test)).warp(f32(trajs[0, 20:21]))
    earlier = tj.trajectory_aware_registration(f32(demos), f32(trajs), f32(test),
                                               solver="gradient", bandwidth_init=0.05,
                                               n_steps=200, var_coef=0.3, bend_coef=1e-4)
    chosen = tj.trajectory_aware_registration(f32(demos), f32(trajs), f32(test),
                                              solver=ROUND2["solver"], bend_coef=1e-4,
                                              **ROUND2["kw"])
    default = tj.trajectory_aware_registration(f32(demos), f32(trajs), f32(test))
    assert np.linalg.norm(start) > 0.10  # the wrong start: demo 0's grasp on the hammer
    assert grasp_error(earlier)[0] > 0.04 and np.linalg.norm(earlier.mean_trajectory[20]) > 0.02
    assert np.all(grasp_error(chosen) < 0.02), grasp_error(chosen)
    assert np.linalg.norm(chosen.mean_trajectory[20]) < 0.02
    # the multi-start default never ends above its starts, and finds a lower (3.3) than the
    # right transfer above: on this instance the objective itself prefers a wrong one
    # (benchmarks/results/multidemo3/PROTOCOL.md, revision 1)
    assert float(default.objective) <= float(np.min(default.start_objectives))
    assert float(default.objective) < float(default.start_objectives[0])  # below "independent"
    assert float(default.objective) < float(chosen.objective)
    assert np.any(grasp_error(default) > 0.04)


@pytest.mark.slow
def test_full_heldout_run_reproduces_the_committed_table(tmp_path):
    """``python benchmarks/multidemo_experiments.py --stage heldout``, checked against the
    committed ``benchmarks/results/multidemo2/heldout.json`` (successes within 2 scenes of 50)."""
    import json
    import os
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sys.path.insert(0, os.path.join(root, "benchmarks"))
    import multidemo_experiments as me

    with open(os.path.join(root, "benchmarks", "results", "multidemo2", "heldout.json")) as fh:
        committed = json.load(fh)
    choice = committed["choice"]
    got = me.heldout(str(tmp_path), me.HELDOUT_SEEDS, me.HELDOUT_TESTS, choice["option"],
                     choice["var_coef"])
    key = lambda r: (r["row"], r["task"], r["method"])
    got_rows = {key(r): r for r in got["rows"]}
    assert committed["rows"]
    for b in committed["rows"]:  # (the committed table may hold a subset of the methods)
        a = got_rows[key(b)]
        assert a["scenes"] == b["scenes"] == 50
        assert abs(a["successes"] - b["successes"]) <= 2, key(b)


# ---- the multi-start solver (solver="multistart", the default) ------------------------------

def _np_softmin(d2, temp, axis):
    m = np.min(d2, axis=axis, keepdims=True)
    return np.squeeze(m - temp * np.log(np.sum(np.exp(-(d2 - m) / temp), axis=axis,
                                               keepdims=True)), axis=axis)


def _reference_objective(clouds, masks, traj, w_t, test, w, aff, reg, bend, var, s, rot):
    """Objective (3.3) with the soft-chamfer registration term, in float64 NumPy, from the
    published definitions (the temperature ``2 s^2``; ``tr Cov`` the ML covariance's trace;
    TPS-RPM's rotation term ``sum_a r_a sum_g (B_ga - delta_ga)^2``)."""
    from scipy.spatial.distance import cdist

    from reference import tps_kernel

    total, warped = 0.0, []
    for k in range(len(clouds)):
        x = clouds[k][masks[k]]
        wk = w[k][masks[k]]
        kxx = tps_kernel(cdist(x, x), x.shape[1])
        fx = kxx @ wk + x @ aff[k][1:] + aff[k][0]
        d2 = cdist(fx, test) ** 2
        temp = 2.0 * s * s
        total += reg * (_np_softmin(d2, temp, 1).mean() + _np_softmin(d2, temp, 0).mean())
        total += bend * np.sum(wk * (kxx @ wk))
        total += np.sum(np.asarray(rot)[:, None] * (aff[k][1:] - np.eye(x.shape[1])) ** 2)
        warped.append(tps_kernel(cdist(traj[k], x), x.shape[1]) @ wk + traj[k] @ aff[k][1:]
                      + aff[k][0])
    warped = np.stack(warped)
    total += var * np.sum(w_t * np.sum(np.var(warped, axis=0), axis=-1))
    return total, warped


def _box_instance():
    bottles = np.array([[-0.147, -0.034], [-0.024, 0.103], [0.021, -0.053]])
    hammers = [((-0.077, 0.078), 0.71), ((-0.113, -0.042), 1.841), ((0.038, 0.092), 1.161)]
    demos = np.stack([_box_2d(b, np.array(h), y) for b, (h, y) in zip(bottles, hammers)])
    test = _box_2d(np.zeros(2), np.array([-0.15, -0.1]), 2.643)
    return demos, np.stack([_pick_2d(b) for b in bottles]), test


@pytest.mark.parametrize("case", range(3))
def test_multistart_never_ends_above_any_start_and_reports_its_objective(case):
    """The guarantee, on random instances of both tasks: the returned objective is the lowest
    of every start and every descent, and it is (3.3) of the returned warps, checked against a
    float64 NumPy evaluation."""
    rng = np.random.default_rng(case)
    if case < 2:  # the towel, random tape positions
        task = multidemo_scenes.towel_fold_task(n_demos=3, n_tests=1, seed=case + 10, t_len=16)
        clouds, masks = task["demo_clouds"], task["demo_masks"]
        trajs, test = task["demo_trajectories"], task["test_clouds"][0][task["test_masks"][0]]
    else:  # the 2-D box, a random test bottle
        clouds, trajs, _ = _box_instance()
        masks = np.ones(clouds.shape[:2], bool)
        test = _box_2d(rng.uniform(-0.1, 0.1, 2), np.array([0.15, 0.1]), 0.4)
    kw = dict(var_coef=float(rng.choice([0.1, 0.3, 1.0])), bend_coef=1e-3, n_steps=8,
              init_n_iter=8, bandwidth_init=0.03)
    with jax.enable_x64(True):
        res = tj.trajectory_aware_registration(clouds, trajs, test, demo_cloud_masks=masks, **kw)
        res = jax.tree_util.tree_map(np.asarray, res)
    j = float(res.objective)
    assert res.start_objectives.shape == (len(multidemo.start_labels(len(clouds))),)
    assert j <= float(np.min(res.start_objectives))
    assert j <= float(np.min(res.descent_objectives))
    ref, warped = _reference_objective(np.asarray(clouds, float), masks,
                                       np.asarray(res.aligned_trajectories),
                                       np.asarray(res.weights), np.asarray(test, float),
                                       np.asarray(res.warps.w_nd), np.asarray(res.warps.aff_Dd),
                                       1.0, kw["bend_coef"], kw["var_coef"], 0.01,
                                       (1e-4, 1e-4, 0.1)[:clouds.shape[-1]] if clouds.shape[-1] == 3
                                       else (1e-4, 1e-4))
    np.testing.assert_allclose(j, ref, rtol=1e-8)
    np.testing.assert_allclose(res.warped_trajectories, warped, atol=1e-9)
    np.testing.assert_allclose(res.mean_trajectory, warped.mean(axis=0), atol=1e-9)
    # every descent kept the objective at or below its start (the majorise-minimise check)
    starts = np.asarray(res.start_objectives)[np.asarray(res.descent_starts)]
    assert np.all(np.asarray(res.descent_objectives) <= starts * (1 + 1e-12))


def test_multistart_trace_never_increases_at_a_fixed_bandwidth():
    task = _tiny()
    with jax.enable_x64(True):
        res = _run(task, dtype=np.float64, n_steps=12, bandwidth_init=0.01,
                   bandwidth_final=0.01)
        res = jax.tree_util.tree_map(np.asarray, res)
    total = np.asarray(res.trace.total)
    assert np.all(np.diff(total) <= 1e-15 * np.abs(total[:-1])), total
    assert np.all(np.isfinite(total))


def test_trajectory_fit_matches_a_float64_constrained_least_squares():
    from scipy.spatial.distance import cdist

    from reference import tps_kernel

    rng = np.random.default_rng(3)
    n, t, d = 12, 5, 3
    x = rng.uniform(0, 0.4, (n, d))
    mask = np.ones(n, bool)
    mask[-2:] = False
    q = rng.uniform(0, 0.4, (t, d))
    targ = x + 0.02 * rng.normal(size=(n, d))
    wt = rng.uniform(0.5, 1.5, n) / n
    tw = rng.uniform(0.0, 0.3, t)
    c = q + 0.03 * rng.normal(size=(t, d))
    bend = 1e-3
    rot = np.array([1e-4, 1e-3, 0.1])
    with jax.enable_x64(True):
        w0, a0, w_nt, a_dt, b_td, m_tt = multidemo.trajectory_fit(
            jnp.asarray(x), jnp.asarray(mask), jnp.asarray(q), jnp.asarray(targ),
            jnp.asarray(wt), jnp.asarray(tw), bend, jnp.asarray(rot))
        w = np.asarray(w0) + np.asarray(w_nt) @ c
        aff = np.asarray(a0) + np.asarray(a_dt) @ c
    # reference: minimise over (w, a) with [1 X]^T w = 0 on the valid points, by eliminating
    # the side conditions with an SVD null-space basis and solving the normal equations
    xv = x[mask]
    kxx = tps_kernel(cdist(xv, xv), d)
    kqx = tps_kernel(cdist(q, xv), d)
    p = np.hstack([np.ones((len(xv), 1)), xv])
    null = np.linalg.svd(p.T)[2][d + 1:].T  # (n_valid, n_valid - D)
    rows = np.vstack([np.hstack([kxx @ null, p]), np.hstack([kqx @ null, np.hstack(
        [np.ones((t, 1)), q])])])
    om = np.concatenate([wt[mask], tw])
    y = np.vstack([targ[mask], c])
    bend_blk = np.zeros((rows.shape[1],) * 2)
    bend_blk[:null.shape[1], :null.shape[1]] = null.T @ kxx @ null
    # the rotation term: rows of the linear block pulled to the identity with weights r_a
    rot_blk = np.zeros_like(bend_blk)
    rot_rhs = np.zeros((rows.shape[1], d))
    for a in range(d):
        rot_blk[null.shape[1] + 1 + a, null.shape[1] + 1 + a] = rot[a]
        rot_rhs[null.shape[1] + 1 + a, a] = rot[a]
    sol = np.linalg.solve(rows.T @ (om[:, None] * rows) + bend * bend_blk + rot_blk,
                          rows.T @ (om[:, None] * y) + rot_rhs)
    w_ref = null @ sol[:null.shape[1]]
    np.testing.assert_allclose(w[mask], w_ref, atol=1e-8)
    np.testing.assert_allclose(w[~mask], 0.0, atol=1e-12)
    np.testing.assert_allclose(aff, sol[null.shape[1]:], atol=1e-8)
    np.testing.assert_allclose(np.asarray(b_td) + np.asarray(m_tt) @ c,
                               kqx @ w_ref + np.hstack([np.ones((t, 1)), q]) @ sol[null.shape[1]:],
                               atol=1e-8)


def test_soft_chamfer_targets_are_its_tangent_majoriser():
    rng = np.random.default_rng(4)
    x = rng.uniform(0, 0.3, (9, 3))
    y = rng.uniform(0, 0.3, (11, 3))
    xm, ym = np.ones(9, bool), np.ones(11, bool)
    xm[-1] = ym[-2] = False
    s = 0.04
    with jax.enable_x64(True):
        targ, wt = multidemo.soft_chamfer_targets(jnp.asarray(x), jnp.asarray(xm), jnp.asarray(y),
                                                  jnp.asarray(ym), s)
        value = lambda p: float(multidemo.soft_chamfer(jnp.asarray(p), jnp.asarray(xm),
                                                       jnp.asarray(y), jnp.asarray(ym), s))
        surrogate = lambda p: float(np.sum(np.asarray(wt)[:, None] * (p - np.asarray(targ)) ** 2))
        const = value(x) - surrogate(x)
        for scale in (0.003, 0.03, 0.3):
            p = x + scale * rng.normal(size=x.shape)
            assert value(p) <= surrogate(p) + const + 1e-12
        # the tangent touches at the point: equal first-order change
        e = 1e-6 * rng.normal(size=x.shape)
        np.testing.assert_allclose(value(x + e) - value(x), surrogate(x + e) - surrogate(x),
                                   rtol=1e-4, atol=1e-14)
    assert np.all(np.asarray(wt)[~xm] == 0)


def test_identical_demonstrations_of_the_test_scene_transfer_the_trajectory_unchanged():
    task = _tiny(n_demos=1)
    cloud = task["demo_clouds"][0][task["demo_masks"][0]]
    traj = task["demo_trajectories"][0]
    clouds, trajs = np.stack([cloud] * 3), np.stack([traj] * 3)
    with jax.enable_x64(True):
        res = tj.trajectory_aware_registration(clouds, trajs, cloud, n_steps=10)
        res = jax.tree_util.tree_map(np.asarray, res)
    np.testing.assert_allclose(res.mean_trajectory, traj, atol=2e-3)
    np.testing.assert_allclose(np.asarray(res.trace.variance), 0.0, atol=1e-12)


def test_multistart_is_the_same_under_vmap_and_jit():
    """Batched over test scenes == one call per scene (float64, where rounding is far below the
    tolerance; in float32 the normal equations of the descents differ by up to 0.4 mm)."""
    task = _tiny(n_tests=2)
    call = lambda c, m: tj.trajectory_aware_registration(
        task["demo_clouds"], task["demo_trajectories"], c,
        demo_cloud_masks=task["demo_masks"], test_mask=m, n_steps=6, init_n_iter=6)
    with jax.enable_x64(True):
        batched = jax.jit(jax.vmap(call))(task["test_clouds"], task["test_masks"])
        for i in range(2):
            one = call(task["test_clouds"][i], task["test_masks"][i])
            np.testing.assert_allclose(batched.mean_trajectory[i], one.mean_trajectory,
                                       atol=1e-9)
            np.testing.assert_allclose(batched.objective[i], one.objective, rtol=1e-9)


def test_the_defaults_are_the_configuration_chosen_on_the_tuning_scenes():
    """``benchmarks/results/multidemo3/tuning3.json`` holds the third round's choice (made on
    the tuning scenes only); a call with no options must run exactly that."""
    import inspect
    import json
    import os

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with open(os.path.join(root, "benchmarks", "results", "multidemo3", "tuning3.json")) as fh:
        choice = json.load(fh)["choice"]
    sys_path = os.path.join(root, "benchmarks")
    import sys

    sys.path.insert(0, sys_path)
    try:
        import multidemo_experiments as me
    finally:
        sys.path.remove(sys_path)
    defaults = {k: p.default for k, p in inspect.signature(
        tj.trajectory_aware_registration).parameters.items()}
    chosen = dict(me.OPTIONS[choice["option"]], **choice["config"])
    for key, value in chosen.items():
        assert defaults[key] == value, (key, defaults[key], value)
    assert defaults["bandwidth_final"] == 0.01 and defaults["mode"] == "trajectory_aware"
