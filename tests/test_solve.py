"""solve(source, target, config, params): equal to the method functions, vmap over Params, batch axes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tpsn_jax as tj
from tpsn_jax import Cloud, Config, Params, solve, solve_batch

N_ITER = 6
_solve = jax.jit(solve, static_argnums=2)  # one compiled program per config and shapes


def _scene(seed=0, n=24, m=22, d=3):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.2, 0.2, size=(n, d))
    y = 1.05 * x[:m] + 0.02 * np.sin(4 * x[:m]) + 0.01
    return x.astype(np.float32), y.astype(np.float32)


def _normal_scene(seed=0):
    x, y = _scene(seed)
    rng = np.random.default_rng(seed + 1)
    u = rng.normal(size=x.shape)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = u[: len(y)] + 0.1 * rng.normal(size=(len(y), 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return x, y, u.astype(np.float32), v.astype(np.float32)


def _close(a, b, tol=2e-4):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=tol, rtol=tol)


@pytest.mark.parametrize("method", ["tps-rpm", "tps-rpm-bij"])
def test_solve_equals_the_lfd_functions(method):
    x, y = _scene()
    fn = tj.tps_rpm if method == "tps-rpm" else tj.tps_rpm_bij
    ref = fn(x, y, n_iter=N_ITER)  # the expert functions: lfd units (normalize=False)
    cfg = Config(method=method, n_iter=N_ITER, normalize=False)
    reg = jax.jit(solve, static_argnums=2)(Cloud.create(x), Cloud.create(y), cfg,
                                           Params.default(method, 3))
    _close(reg.warp(x), ref.warp(x))
    _close(reg.correspondence, ref.correspondence)
    _close(reg.cost, ref.cost)
    if method == "tps-rpm-bij":
        _close(reg.inverse(y), ref.inverse(y))


@pytest.mark.parametrize("method", ["tpsn-rpm", "tps-rpm-then-tpsn", "tps-rpma"])
def test_solve_equals_the_normal_functions(method):
    x, y, u, v = _normal_scene()
    fn = {"tpsn-rpm": tj.tpsn_rpm, "tps-rpm-then-tpsn": tj.tps_rpm_then_tpsn,
          "tps-rpma": tj.tps_rpma}[method]
    extra = dict(eps=0.01) if method == "tps-rpma" else {}
    ref = fn(Cloud.create(x, u), Cloud.create(y, v), n_iter=N_ITER, **extra)
    reg = _solve(Cloud.create(x, u), Cloud.create(y, v),
                 Config(method=method, n_iter=N_ITER, normalize=False), Params.default(method, 3))
    _close(reg.warp(x), ref.warp(x))
    _close(reg.normal_correspondence, ref.normal_correspondence)


def test_solve_auto_equals_register_default():
    x, y = _scene(2)
    ref = tj.register(x, y, pad=False)
    reg = _solve(Cloud.create(x), Cloud.create(y), Config(), Params.default("auto", 3))
    _close(reg.warp(x), ref.transform(x), 1e-4)


def test_known_correspondences_equal_fit_tps_and_fit_tpsn():
    x, y, u, v = _normal_scene(3)
    y = y[:20]
    x, u, v = x[:20], u[:20], v[:20]
    f = tj.fit_tps(x, y, bend_coef=1e-4)
    reg = _solve(Cloud.create(x), Cloud.create(y), Config(method="tps", normalize=False),
                 Params.default("tps", 3))
    _close(reg.warp(x), f(x))
    g = tj.fit_tpsn(x, y, x, u, v, bend_coef=1e-4)
    reg = _solve(Cloud.create(x, u), Cloud.create(y, v, sites=x),
                 Config(method="tpsn", normalize=False), Params.default("tpsn", 3))
    _close(reg.warp(x), g(x))


def test_vmap_over_params_equals_a_loop():
    x, y = _scene(4)
    cfg = Config(method="tps-rpm", n_iter=N_ITER, normalize=False)
    base = Params.default("tps-rpm", 3)
    temps = jnp.asarray([1e-3, 3e-4, 1e-4], jnp.float32)
    sweep = jax.vmap(lambda t: base.replace(temp_final=t))(temps)
    src, tgt = Cloud.create(x), Cloud.create(y)
    batched = jax.jit(jax.vmap(solve, in_axes=(None, None, None, 0)), static_argnums=2)(
        src, tgt, cfg, sweep)
    for i, t in enumerate(temps):
        one = _solve(src, tgt, cfg, base.replace(temp_final=t))
        _close(batched.warp.w_nd[i], one.warp.w_nd)


def test_gradient_modes_through_one_call():
    x, y = _scene(5)
    src, tgt = Cloud.create(x), Cloud.create(y)
    base = Params.default("tps-rpm", 3)

    def loss(temp_final, mode):
        reg = _solve(src, tgt, Config(method="tps-rpm", n_iter=N_ITER, grad_mode=mode,
                                      normalize=False), base.replace(temp_final=temp_final))
        return jnp.sum((reg.warp(x[:22]) - y) ** 2)

    grads = {mode: jax.jit(jax.grad(loss), static_argnums=1)(jnp.float32(3e-4), mode)
             for mode in ("unroll", "remat", "implicit")}
    _close(grads["remat"], grads["unroll"], 1e-4)  # float32 rounding of the recomputation
    assert np.isfinite(float(grads["implicit"]))
    # the implicit gradient is the one of the final fixed point: same sign and order
    assert np.sign(float(grads["implicit"])) == np.sign(float(grads["unroll"]))


def test_batch_axes_equal_loops():
    xs = [_scene(s)[0][:20] for s in range(3)]
    ys = [_scene(s + 10)[1][:18] for s in range(2)]
    cfg = Config(method="tps-rpm-bij", n_iter=N_ITER, normalize=False)
    p = Params.default("tps-rpm-bij", 3)
    S = Cloud.create(np.stack(xs))
    T = Cloud.create(np.stack(ys))
    run = jax.jit(solve_batch, static_argnums=(2, 4))
    prod = run(S, T, cfg, p, "product")
    assert prod.warp.w_nd.shape[:2] == (3, 2)
    srcs = run(S, Cloud.create(ys[0]), cfg, p, "sources")
    tgts = run(Cloud.create(xs[1]), T, cfg, p, "targets")
    pairs = run(Cloud.create(np.stack(xs[:2])), T, cfg, p, "pairs")
    for i in range(3):
        for j in range(2):
            one = _solve(Cloud.create(xs[i]), Cloud.create(ys[j]), cfg, p)
            _close(prod.warp.w_nd[i, j], one.warp.w_nd, 1e-3)
            if j == 0:
                _close(srcs.warp.w_nd[i], one.warp.w_nd, 1e-3)
            if i == 1:
                _close(tgts.warp.w_nd[j], one.warp.w_nd, 1e-3)
            if i == j:
                _close(pairs.warp.w_nd[i], one.warp.w_nd, 1e-3)


def test_unit_box_normalisation_is_unit_free():
    x, y = _scene(6)
    cfg = Config(method="tps-rpm", n_iter=N_ITER, normalize=True)
    p = Params.default("tps-rpm", 3)
    a = _solve(Cloud.create(x), Cloud.create(y), cfg, p)
    b = _solve(Cloud.create(1000 * x), Cloud.create(1000 * y), cfg, p)
    _close(1000 * a.warp(x), b.warp(1000 * x), 5e-2)


def test_config_rejects_bad_settings():
    with pytest.raises(ValueError, match="method"):
        Config(method="cpd")
    with pytest.raises(ValueError, match="n_iter"):
        Config(n_iter=0)
    with pytest.raises(ValueError, match="implicit"):
        Config(method="tps-rpm-bij", grad_mode="implicit")
    with pytest.raises(TypeError, match="no field"):
        Params.default().replace(temperature=1.0)
    assert Config(method="tps_rpm").method == "tps-rpm"
    assert hash(Config()) == hash(Config())


# ---- the boundary: register(source, target, config, params, batch=...) ------------------------

def test_register_overrides_and_unknown_names():
    x, y = _scene(7)
    a = tj.register(x, y, method="tps-rpm", n_iter=N_ITER, temp_final=3e-4)
    b = _solve(Cloud.create(x), Cloud.create(y), Config(method="tps-rpm", n_iter=N_ITER),
               Params.default("tps-rpm", 3).replace(temp_final=3e-4))
    _close(a.warp(x), b.warp(x))
    with pytest.raises(TypeError, match="unknown argument"):
        tj.register(x, y, temperature=1.0)
    with pytest.raises(ValueError, match="temp_init must be >= temp_final"):
        tj.register(x, y, method="tps-rpm", temp_final=1.0)
    with pytest.raises(ValueError, match="needs normals on source"):
        tj.register(x, y, method="tpsn-rpm")


def test_register_padded_equals_unpadded_and_batches_equal_loops():
    xs = [_scene(s)[0][: 17 + 2 * s] for s in range(3)]
    y = _scene(9)[1][:19]
    kw = dict(method="tps-rpm-bij", n_iter=N_ITER)
    loose = tj.register(xs[0], y, pad=False, **kw)
    padded = tj.register(xs[0], y, **kw)
    _close(padded.warp(xs[0]), loose.warp(xs[0]), 1e-4)
    assert padded.correspondence.shape == (17, 19)
    many = tj.register(xs, y, batch="sources", **kw)
    assert many.batch_shape == (3,)
    for i, x in enumerate(xs):
        _close(many[i].warp(x), tj.register(x, y, **kw).warp(x), 1e-3)
    prod = tj.register(xs[:2], [y, y[:15]], batch="product", **kw)
    assert prod.batch_shape == (2, 2) and prod.transform(xs[0][:3]).shape == (2, 2, 3, 3)
    _close(prod[1][1].warp(xs[1]), tj.register(xs[1], y[:15], **kw).warp(xs[1]), 1e-3)


def test_register_normal_method_on_clouds():
    x, y, u, v = _normal_scene(11)
    reg = tj.register(Cloud.create(x, u), Cloud.create(y, v), method="tpsn-rpm", n_iter=N_ITER,
                      normalize=False)
    ref = tj.tpsn_rpm(Cloud.create(x, u), Cloud.create(y, v), n_iter=N_ITER)
    _close(reg.warp(x), ref.warp(x), 1e-3)
    assert reg.normal_correspondence.shape == (24, 22)
