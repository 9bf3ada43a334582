"""Run in a fresh process with several CPU devices; prints one JSON line of checks.

Usage: XLA_FLAGS=--xla_force_host_platform_device_count=4 python sharded_check.py [--sim]
"""

import json
import sys

import numpy as np

import tpsn_jax as tj  # noqa: E402
import tpsn_jax.sim  # noqa: E402,F401  (sets the CPU flag MJX needs before jax starts)
import jax  # noqa: E402


def one(x_nd, mask_n, y_md):
    """One demo cloud (padded, masked) registered to the test cloud."""
    res = tj.tps_rpm_bij(tj.Cloud.create(x_nd, mask=mask_n), y_md, n_iter=6)
    return res.warp(x_nd), res.cost


def main():
    checks = {"n_devices": len(jax.devices())}
    rng = np.random.default_rng(3)
    n, b = 24, 8
    demos = rng.uniform(0.0, 0.5, (b, n, 3)).astype(np.float32)
    masks = np.arange(n)[None, :] < rng.integers(12, n + 1, size=(b, 1))
    test = (demos[0] + 0.02 * np.sin(4 * demos[0])).astype(np.float32)
    plain = jax.jit(jax.vmap(one, in_axes=(0, 0, None)))(demos, masks, test)
    mapped = tj.sharded_vmap(one, tj.batch_mesh(), in_axes=(0, 0, None))
    sharded = mapped(demos, masks, test)
    checks["equal_max_abs"] = max(float(np.max(np.abs(np.asarray(u) - np.asarray(v))))
                                  for u, v in zip(jax.tree.leaves(sharded), jax.tree.leaves(plain)))
    checks["bit_identical"] = all(np.array_equal(np.asarray(u), np.asarray(v))
                                  for u, v in zip(jax.tree.leaves(sharded), jax.tree.leaves(plain)))
    with jax.enable_x64(True):
        d64, t64 = demos.astype(np.float64), test.astype(np.float64)
        p64 = jax.jit(jax.vmap(one, in_axes=(0, 0, None)))(d64, masks, t64)
        s64 = tj.sharded_vmap(one, tj.batch_mesh(), in_axes=(0, 0, None))(d64, masks, t64)
        checks["x64_max_abs"] = max(float(np.max(np.abs(np.asarray(u) - np.asarray(v))))
                                    for u, v in zip(jax.tree.leaves(s64), jax.tree.leaves(p64)))
    leaf = jax.tree.leaves(sharded)[0]
    checks["shard_rows"] = [int(s.data.shape[0]) for s in leaf.addressable_shards]
    checks["shard_devices"] = sorted({int(s.device.id) for s in leaf.addressable_shards})
    checks["shard_index_starts"] = sorted(int(s.index[0].start or 0) for s in leaf.addressable_shards)
    # a batch that does not divide: padded, then sliced back
    odd = mapped(demos[:6], masks[:6], test)
    checks["odd_shape"] = list(jax.tree.leaves(odd)[0].shape)
    checks["odd_max_abs"] = max(float(np.max(np.abs(np.asarray(u) - np.asarray(v)[:6])))
                                for u, v in zip(jax.tree.leaves(odd), jax.tree.leaves(plain)))
    # the high-level batched form: several sources against one target
    sources = [demos[i, :int(masks[i].sum())] for i in range(5)]
    reg_plain = tj.register(sources, test, batch="sources", n_iter=6)
    reg_shard = tj.register(sources, test, batch="sources", n_iter=6, mesh=tj.batch_mesh())
    checks["register_sources_max_abs"] = float(np.max(np.abs(
        np.asarray(reg_plain.transform(test)) - np.asarray(reg_shard.transform(test)))))
    # bidirectional TPS-RPM: masked sources split over devices / source x target products
    srcs = tj.Cloud.create(demos[:6], mask=masks[:6])
    kw = dict(method="tps-rpm-bij", normalize=False, n_iter=6)
    a = tj.register(srcs, test, batch="sources", **kw)
    c = tj.register(srcs, test, batch="sources", mesh=tj.batch_mesh(), **kw)
    checks["sources_max_abs"] = float(np.max(np.abs(np.asarray(a.cost) - np.asarray(c.cost))))
    tests_b = np.stack([test, test[::-1], test + 0.01, test - 0.01, test * 1.01])
    a = tj.register(srcs, tests_b, batch="product", **kw)
    c = tj.register(srcs, tests_b, batch="product", mesh=tj.batch_mesh(), **kw)
    checks["product_max_abs"] = float(np.max(np.abs(np.asarray(a.cost) - np.asarray(c.cost))))
    checks["product_shape"] = list(c.cost.shape)
    errors = []
    for bad in (lambda: mapped(demos, masks[:5], test), lambda: tj.batch_mesh(99),
                lambda: tj.sharded_vmap(one, tj.batch_mesh(), in_axes=(0, 1, None))(demos, masks, test)):
        try:
            bad()
            errors.append("no error")
        except ValueError as err:
            errors.append(str(err))
    checks["errors"] = errors
    if "--sim" in sys.argv:
        from tpsn_jax.sim import episodes

        offsets = [0.0, 0.1, 0.2]
        a = episodes.run_episodes("tps-rpm", offsets, backend="mjx")
        c = episodes.run_episodes("tps-rpm", offsets, backend="mjx", mesh=tj.batch_mesh(2))
        checks["sim_success"] = [np.asarray(a.outcome.success).tolist(),
                                 np.asarray(c.outcome.success).tolist()]
        checks["sim_max_abs"] = float(np.max(np.abs(a.outcome.needle_pos - c.outcome.needle_pos)))
        checks["sim_ik_max_abs"] = float(np.max(np.abs(np.asarray(a.ik_error)
                                                       - np.asarray(c.ik_error))))
        # the same three episodes in a batch of four, one device: batched MJX contact in float32
        # is not batch-size invariant, and the sharded run pads the batch to the device count
        d = episodes.run_episodes("tps-rpm", offsets + [0.0], backend="mjx")
        checks["sim_batch_jitter"] = float(np.max(np.abs(a.outcome.needle_pos
                                                         - d.outcome.needle_pos[:3])))
    print("CHECKS " + json.dumps(checks))


if __name__ == "__main__":
    main()
