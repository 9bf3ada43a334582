import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tpsn_jax as tj
import reference


def _unit(a):
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def sheared_table(seed=0, side=8, shear=(0.4, 0.3)):
    """Points on a flat table; the warp shears space along z, so the points do not move
    but their normals tilt: point positions cannot reveal the warp, normals can."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.linspace(0, 0.3, side), np.linspace(0, 0.3, side)), -1)
    g = g.reshape(-1, 2) + 0.5 + rng.uniform(-0.005, 0.005, (side * side, 2))
    x = np.c_[g, np.full(len(g), 0.7)]
    lin = np.array([[1.0, 0.0, shear[0]], [0.0, 1.0, shear[1]], [0.0, 0.0, 1.0]])
    warp = lambda p: (p - [0, 0, 0.7]) @ lin.T + [0, 0, 0.7]
    y = warp(x)[rng.permutation(len(x))]
    u = np.tile([[0.0, 0.0, 1.0]], (len(x), 1))
    v = _unit(u @ lin.T)
    return x, y, u, v, warp


def _clouds(x, y, xs, xu, ys, yv):
    """The old positional normal arguments as the two clouds (create inside x64 blocks)."""
    return tj.Cloud.create(x, xu, sites=xs), tj.Cloud.create(y, yv, sites=ys)


def _normal_error_deg(reg, sites, u, v):
    ju = np.asarray(reg.transform_normals(sites, u, unit_length=True))
    ref = _unit(np.einsum("kga,ka->kg", np.asarray(reg.jacobian(sites)), u))
    np.testing.assert_allclose(ju, ref, atol=1e-5)  # the unit image J u / |J u|
    return np.degrees(np.arccos(np.clip(np.sum(ju * v, axis=1), -1, 1))).mean()


def test_tpsn_rpm_recovers_a_shear_that_points_cannot_reveal():
    x, y, u, v, warp = sheared_table()
    args = [a.astype(np.float32) for a in (x, y, x, u, y, v)]
    rpm = tj.tps_rpm(args[0], args[1])
    tpsn = tj.tpsn_rpm(*_clouds(*args), beta_init=1e-3, beta_final=1e-1)
    err_rpm = _normal_error_deg(rpm, args[0], args[3], v)
    err_tpsn = _normal_error_deg(tpsn, args[0], args[3], v)
    assert err_rpm > 20.0  # TPS-RPM keeps the table's normals vertical
    assert err_tpsn < 1.0 and err_tpsn < err_rpm / 20
    np.testing.assert_allclose(np.asarray(tpsn.warp(args[0])), warp(x), atol=2e-3)
    assert isinstance(tpsn.warp, tj.TPSNSpline) and tpsn.normal_correspondence.shape == (64, 64)
    assert tpsn.trace.cost.shape == (20, 4)
    np.testing.assert_allclose(np.asarray(tpsn.trace.beta)[[0, -1]], [1e-3, 1e-1], rtol=1e-5)


def test_tpsn_rpm_float64_matches_an_independent_numpy_implementation():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 0.3, (30, 3)) + 0.5
    y = x + 0.02 * np.sin(6 * x[:, [1, 2, 0]]) + 0.01
    xs, xu = x[:12], _unit(rng.normal(size=(12, 3)))
    ys, yv = y[:12] + 0.003, _unit(xu + 0.1 * rng.normal(size=(12, 3)))
    kw = dict(n_iter=6, bend_init=0.05, bend_final=1e-3, temp_init=1e-2, temp_final=1e-3,
              normal_temp_init=0.5, normal_temp_final=0.1, beta_init=1e-4, beta_final=1e-2)
    ref = reference.tpsn_rpm_reference(x, y, xs, xu, ys, yv, **kw)
    p = rng.uniform(0, 0.3, (6, 3)) + 0.5
    with jax.enable_x64(True):
        res = tj.tpsn_rpm(*_clouds(x, y, xs, xu, ys, yv), rot_coef=0.0, **kw)
        np.testing.assert_allclose(res.warp(jnp.asarray(p)), ref["evaluate"](p), atol=1e-8)
        np.testing.assert_allclose(res.warp.jacobian(jnp.asarray(p)), ref["jacobian"](p),
                                   atol=1e-6)
        np.testing.assert_allclose(res.correspondence, ref["corr"], atol=1e-8)
        np.testing.assert_allclose(res.normal_correspondence, ref["normal_corr"], atol=1e-8)


def test_sign_invariant_option_ignores_the_sign_of_target_normals():
    x, y, u, v, _ = sheared_table(side=6)
    flip = np.where(np.arange(len(v)) % 3 == 0, -1.0, 1.0)[:, None]
    kw = dict(sign_invariant=True, n_iter=8)
    with jax.enable_x64(True):
        a = tj.tpsn_rpm(*_clouds(x, y, x, u, y, v), **kw)
        b = tj.tpsn_rpm(*_clouds(x, y, x, u, y, v * flip), **kw)
        np.testing.assert_allclose(b.warp(jnp.asarray(x)), a.warp(jnp.asarray(x)), atol=1e-10)
        np.testing.assert_allclose(b.normal_correspondence, a.normal_correspondence, atol=1e-12)
        # the oriented default sees the flips
        c = tj.tpsn_rpm(*_clouds(x, y, x, u, y, v * flip), n_iter=8)
        assert not np.allclose(c.normal_correspondence, a.normal_correspondence, atol=1e-3)


def test_tps_rpm_then_tpsn_reuses_the_point_correspondences():
    x, y, u, v, _ = sheared_table(side=6)
    with jax.enable_x64(True):
        res = tj.tps_rpm_then_tpsn(*_clouds(x, y, x, u, y, v), n_iter=10, beta=1e-2)
        rpm = tj.tps_rpm(x, y, n_iter=10)
        np.testing.assert_allclose(res.correspondence, rpm.correspondence, atol=1e-12)
        np.testing.assert_allclose(res.normal_correspondence, rpm.correspondence,
                                   atol=1e-12)  # sites == points
        assert isinstance(res.warp, tj.TPSNSpline) and res.cost.shape == (4,)


def test_tps_rpma_registers_the_augmented_clouds():
    x, y, u, v, _ = sheared_table(side=6)
    with jax.enable_x64(True):
        res = tj.tps_rpma(*_clouds(x, y, x, u, y, v), eps=0.03, n_iter=10)
        aug_x = np.concatenate([x, x + 0.03 * u])
        aug_y = np.concatenate([y, y + 0.03 * v])
        plain = tj.tps_rpm(aug_x, aug_y, n_iter=10)
        np.testing.assert_allclose(res.warp(jnp.asarray(x)), plain.warp(jnp.asarray(x)),
                                   atol=1e-12)
        pc = np.asarray(plain.correspondence)
        np.testing.assert_allclose(res.correspondence, pc[:36, :36], atol=1e-14)
        np.testing.assert_allclose(res.normal_correspondence, pc[36:, 36:], atol=1e-14)
        assert res.warp.ctrl_nd.shape == (72, 3)


@pytest.mark.parametrize("fn, kwargs, match", [
    (tj.tpsn_rpm, dict(beta_init=1.0, beta_final=0.1), "beta_init must be <="),
    (tj.tpsn_rpm, dict(normal_temp_init=0.01, normal_temp_final=0.1), "normal_temp_init"),
    (tj.tpsn_rpm, dict(normal_outlier_frac=0.0), "normal_outlier_frac"),
    (tj.tps_rpma, dict(eps=0.0), "eps"),
    (tj.tps_rpm_then_tpsn, dict(beta=-1.0), "beta"),
    (tj.tpsn_rpm, dict(normal_mask=np.ones(3, bool)), "normal_mask"),  # in the source cloud
])
def test_bad_input(fn, kwargs, match):
    x, y, u, v, _ = sheared_table(side=4)
    kwargs = dict(kwargs)
    # (a normal mask of the wrong length is refused by Cloud.create itself, naming the field)
    with pytest.raises(ValueError, match=match):
        source = tj.Cloud.create(x, u, normal_mask=kwargs.pop("normal_mask", None))
        fn(source, tj.Cloud.create(y, v), **kwargs)


def test_normals_must_match_sites():
    x, y, u, v, _ = sheared_table(side=4)
    with pytest.raises(ValueError, match="normals"):
        tj.tpsn_rpm(tj.Cloud.create(x, u[:5], sites=x), tj.Cloud.create(y, v))
    with pytest.raises(ValueError, match="sites"):
        tj.tpsn_rpm(tj.Cloud.create(x, u), tj.Cloud.create(y, v, sites=y[:, :2]))


# ---- invariants: identity, rigid motion, no shrinking, the ratchet ablation ---------------------

def _insertion_scene():
    from tpsn_jax.sim import insertion

    demo = insertion.demonstration()
    return tuple(np.asarray(a, np.float32) for a in (demo.points, demo.sites, demo.normals))


def _grid_self_registration(method):
    """Max point error (m) and det J range of every full-grid setting of ``method`` (self)."""
    from tpsn_jax.sim import experiment, methods

    obs = _insertion_scene()
    x = obs[0]
    combos = experiment.grids("full")[method]
    hyper = {k: jnp.asarray([c[k] for c in combos], jnp.float32) for k in combos[0]}

    def one(hp):
        _, xs, xu = obs
        kw = dict(methods.DEFAULTS[method], rot_coef=0.0, **hp)
        if method == "tps-rpm":
            f = tj.tps_rpm(x, x, **kw).warp
        else:
            cloud = tj.Cloud.create(x, xu, sites=xs)
            f = tj.tpsn_rpm(cloud, cloud, **kw).warp
        return f(x), f.jacobian(x)

    fx, jac = jax.jit(jax.vmap(one))(hyper)
    err = np.abs(np.asarray(fx) - x[None]).max(axis=(1, 2))
    det = np.linalg.det(np.asarray(jac, np.float64))
    return combos, err, det.min(axis=1), det.max(axis=1)


def test_insertion_scene_onto_itself_is_the_identity_wherever_tps_rpm_is():
    """Every setting of the insertion grid (rotation prior 0, as the protocol).

    Settings with temp_final = 1e-4 m^2 (sqrt(T) = 1 cm against corners 2 cm
    apart) are too hot to resolve the scene for every method; at 1e-5 every
    TPS-RPM and every TPSN-RPM setting returns the identity.
    """
    rpm, err_r, lo_r, hi_r = _grid_self_registration("tps-rpm")
    ok_r = (err_r <= 1e-3) & (lo_r >= 0.9) & (hi_r <= 1.1)
    tpsn, err_n, lo_n, hi_n = _grid_self_registration("tpsn-rpm")
    ok_n = (err_n <= 1e-3) & (lo_n >= 0.9) & (hi_n <= 1.1)
    point_keys = ("temp_init", "temp_final", "bend_init", "bend_final", "outlier_prior")
    rpm_ok = {tuple(c[k] for k in point_keys): bool(o) for c, o in zip(rpm, ok_r)}
    for c, o in zip(tpsn, ok_n):
        assert o or not rpm_ok[tuple(c[k] for k in point_keys)], c
    cold_r = np.array([c["temp_final"] == 1e-5 for c in rpm])
    cold_n = np.array([c["temp_final"] == 1e-5 for c in tpsn])
    assert ok_r[cold_r].all() and ok_n[cold_n].all()
    assert not ok_r[~cold_r].any()  # the hot settings do not resolve the scene for TPS-RPM
    assert lo_n[cold_n].min() > 0.95 and err_n[cold_n].max() < 3e-4


def test_rigidly_moved_scene_gives_that_rigid_motion():
    x, s, u = (a.astype(np.float64) for a in _insertion_scene())
    a, b = np.radians(8.0), np.radians(4.0)
    rot = (np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
           @ np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]]))
    centre = x.mean(axis=0)
    move = lambda p: (p - centre) @ rot.T + centre + [0.03, -0.02, 0.01]
    kw = dict(temp_init=1e-2, temp_final=1e-5, bend_init=0.1, bend_final=1e-3, rot_coef=0.0)
    clouds = _clouds(x, move(x), s, u, move(s), u @ rot.T)
    for res in (tj.tpsn_rpm(*clouds, beta_init=1e-3, beta_final=0.1, **kw),
                tj.tps_rpm_then_tpsn(*clouds, beta=0.1, **kw)):
        np.testing.assert_allclose(np.asarray(res.warp(x)), move(x), atol=1e-3)
        jac = np.asarray(res.warp.jacobian(x))
        np.testing.assert_allclose(jac, np.broadcast_to(rot, jac.shape), atol=0.02)
        ju = np.einsum("kga,ka->kg", np.asarray(res.warp.jacobian(s)), u)
        cos = np.sum(ju / np.linalg.norm(ju, axis=1, keepdims=True) * (u @ rot.T), axis=1)
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 1.0


def test_normal_lengths_stay_near_one_along_the_anneal_when_the_points_resolve():
    """Sparse landmarks that every temperature of the schedule resolves: |J u| ~ 1 throughout."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    x = 0.15 * signs + [0.6, 0.0, 0.8]
    s = np.repeat(x, 3, axis=0)
    u = np.concatenate([np.diag(sg) for sg in signs])
    for beta in (1e-3, 1e-1):
        res = tj.tpsn_rpm(*_clouds(x, x, s, u, s, u), temp_init=1e-3, temp_final=1e-5,
                          beta_init=beta / 100, beta_final=beta, rot_coef=0.0)
        lengths = np.asarray(res.trace.normal_length)
        assert lengths.shape == (20, 2)
        assert lengths[:, 0].min() > 0.97 and lengths[:, 1].max() < 1.03, lengths
        np.testing.assert_allclose(np.asarray(res.warp(x)), x, atol=1e-4)


def test_previous_warp_normalisation_locks_in_the_hot_phase_shrink():
    """Ablation (module docstring): alpha from the previous warp vs from the point-only fit."""
    x, s, u = _insertion_scene()
    cloud = tj.Cloud.create(x, u, sites=s)
    kw = dict(n_iter=20, em_iter=1, sinkhorn_iters=10, bend_init=0.1, bend_final=1e-4,
              temp_init=3e-2, temp_final=1e-5, rot_coef=0.0, outlier_prior=0.1, outlier_frac=1e-2,
              normal_temp_init=0.5, normal_temp_final=0.05, beta_init=1e-3, beta_final=1e-1,
              normal_outlier_prior=0.1, normal_outlier_frac=1e-2, sign_invariant=False)
    out = {}
    for scale in ("point_fit", "previous_warp"):
        res = tj.tpsn_rpm(cloud, cloud, normal_scale=scale, **kw)
        out[scale] = (np.abs(np.asarray(res.warp(x)) - x).max(),
                      np.linalg.det(np.asarray(res.warp.jacobian(x))).min())
    assert out["point_fit"][0] < 1e-3 and out["point_fit"][1] > 0.95
    assert out["previous_warp"][0] > 5e-3 and out["previous_warp"][1] < 0.5
    with pytest.raises(ValueError, match="normal_scale"):
        tj.tpsn_rpm(cloud, cloud, normal_scale="bad", **kw)


def test_unit_targets_are_the_normalised_resultant_weighted_by_its_length():
    from tpsn_jax._src import normal_anneal

    q = np.array([[0.6, 0.2, 0.0], [0.0, 0.0, 0.0], [0.5, 0.0, 0.5]])
    v = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    uhat = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    target, res = normal_anneal.unit_normal_targets(jnp.asarray(q), jnp.asarray(uhat),
                                                    jnp.asarray(v), False)
    r0 = np.array([0.6, 0.2, 0.0])
    np.testing.assert_allclose(target[0], r0 / np.linalg.norm(r0), atol=1e-7)
    np.testing.assert_allclose(res, [np.linalg.norm(r0), 0.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(target[1:], 0.0)  # no mass / cancelling normals: no target
    # sign-invariant: the opposite normal is flipped towards uhat, so nothing cancels
    target, res = normal_anneal.unit_normal_targets(jnp.asarray(q), jnp.asarray(uhat),
                                                    jnp.asarray(v), True)
    np.testing.assert_allclose(target[2], [1.0, 0.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(res[2], 1.0, atol=1e-7)
    # the identity behind the M-step: sum_l q |v_l - n|^2 = |r| |n - r/|r||^2 + 2 (w - |r|)
    n = np.array([0.0, 0.6, 0.8])
    lhs = np.sum(q[0][:, None] * (v - n) ** 2)
    rhs = np.linalg.norm(r0) * np.sum((n - r0 / np.linalg.norm(r0)) ** 2) + 2 * (
        q[0].sum() - np.linalg.norm(r0))
    np.testing.assert_allclose(lhs, rhs, atol=1e-12)
