"""Fused Pallas registration kernels beside the pure-JAX path: one table and a JSON file.

Usage::

    python -m benchmarks.fused [--quick] [--out FILE] [--configs 32x4,32x8]
                               [--n 150] [--demos 148] [--tests 512] [--chunk 64]

Also run by ``python -m benchmarks.run`` (case ``fused``).  Cases, each timed
for the pure-JAX path and the fused kernels in the same process on the same
clouds (scene and demonstration clouds of ``benchmarks/run.py``; lfd defaults, 20 iterations):

* one ``tps_rpm_bij``, N = 150 (exact weights);
* 1 test vs 148 demonstrations (``tps_rpm_bij(..., batch="sources")``), exact and
  uniform weights;
* 512 tests x 148 demonstrations, exact and uniform-weight, test clouds in
  chunks (``lax.map``) to bound memory;
* float32 (fused) vs float64 (pure JAX) on 3 scenes: max error of the warped
  points as a fraction of the cloud extent;
* the agreement of the fused and pure-JAX float32 results on this device.

Roofline: algorithm FLOPs per fit counted analytically (:func:`flops_per_fit`,
unpadded sizes, ``exp``/``log``/division one FLOP each) and the device-memory
traffic per fit of the fused programs estimated from their inputs and outputs
(:func:`bytes_per_fit`), against the ceilings measured in the same run
(float32 matmul at ``Precision.HIGHEST``, copy bandwidth).

Off a GPU the kernels run in Pallas interpret mode: only tiny sizes make sense
there (``--n 20 --demos 4 --tests 2``), as a check of the command, not a timing.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
import traceback

import numpy as np

import jax
import jax.numpy as jnp

import tpsn_jax as tj
from tpsn_jax import clouds
from tpsn_jax._src import fused  # the kernel options (FusedConfig) and the fused core
from tpsn_jax._src.solve import _rpm_params

from benchmarks.run import (HERE, bench_ceilings, device_info, rmse, scene, time_compiled)

# lfd's README (GTX 770): 148 demonstrations registered in 72.5 ms, 10 iterations, its own
# uniform-weight GPU variant; recorded, not re-measured.
LFD_ANCHOR = dict(card="GTX 770", demos=148, ms=72.5, iterations=10,
                  fits_per_s=148 / 72.5e-3)


def flops_per_fit(n, m, d=3, n_iter=20, sinkhorn_iters=10, uniform=False):
    """Algorithm FLOPs of one bidirectional fit (unpadded; transcendental = 1 FLOP).

    Per iteration: both distance matrices (``3d`` each entry), logits (6), the
    first Sinkhorn sweep in the log domain (max, subtract, exp, sum over
    columns, then rows: ~8), each further sweep two matrix-vector products
    (4) plus the final column product (2), the targets of both directions
    (``2 + 4d``), and the M-steps: uniform ``G_t z + h`` and the Gram product
    of both directions (``2 S n d + 2 n^2 d``, ``S = n + d + 1``); exact: the
    weighted system (``2 S^2``), its LU (``2/3 S^3``), two triangular solves
    (``2 S^2 d``) and the Gram product, per direction.
    """
    nm = (n + 1) * (m + 1)
    e_step = nm * (2 * 3 * d + 6 + 8 + 4 * (sinkhorn_iters - 1) + 2 + 2 + 4 * d)
    m_step = 0
    for k in (n, m):
        s = k + d + 1
        if uniform:
            m_step += 2 * s * k * d + 2 * k * k * d
        else:
            m_step += 2 * s * s + (2 / 3) * s ** 3 + 2 * s * s * d + 2 * k * k * d
    return float(n_iter * (e_step + m_step))


def bytes_per_fit(n, m, d=3, n_iter=20, uniform=False, tile=32):
    """Device-memory traffic of one fused fit, estimated from the programs (padded sizes).

    Uniform (one kernel): the clouds in, the result out, and per iteration
    ``G_t`` and the Gram matrix of both directions streamed in (an upper
    bound: programs sharing a demonstration or test may hit L2).  Exact
    (E-step kernel + XLA solve): per iteration the kernel's small inputs and
    outputs, and each direction's ``S x S`` system written, factorised in
    place (read + write) and read by the solves.
    """
    pad = lambda k: tile * -(-k // tile)  # noqa: E731
    r, c = pad(n + 1), pad(m + 1)
    small = 4 * (4 * d * (r + c) + 2 * (r + c))
    if uniform:
        stream = 4 * (pad(n + d + 1) * r + r * r + pad(m + d + 1) * c + c * c)
        return float(small + n_iter * stream + 4 * r * c)
    sys_bytes = 4 * ((n + d + 1) ** 2 + (m + d + 1) ** 2)
    return float(n_iter * (small + 4 * sys_bytes) + 4 * r * c)


def scratch_bytes_per_fit(n, m, n_iter=20, sinkhorn_iters=10, tile=32, recompute=False):
    """Traffic of one fused fit to its per-pair ``K`` scratch (padded sizes; L2 or device
    memory): per iteration the matrix written once and read ``2 (S - 1) + 3`` times (each
    further Sinkhorn sweep's column and row products, the final column error, the targets of
    both directions).  Zero when the matrix is one block held in registers or is rebuilt at
    each read (``recompute``)."""
    r, c = fused._padded(n + 1, tile), fused._padded(m + 1, tile)
    if not fused._Layout(n, m, 3, tile, r, c, True, recompute).stores_k:
        return 0.0
    return float(n_iter * (1 + 2 * (sinkhorn_iters - 1) + 3) * 4 * r * c)


def parse_configs(text):
    """``"32x4,64x4r"`` -> FusedConfigs (tile x num_warps; a trailing ``r``: recompute)."""
    from benchmarks.fused_compile import parse_config

    out = []
    for item in text.split(","):
        tile, warps, recompute = parse_config(item)
        out.append(fused.FusedConfig(tile=tile, num_warps=warps, recompute=recompute))
    return out


def _cfg_label(cfg):
    more = ", recomputed K" if cfg.recompute else ""
    return f"fused (tile {cfg.tile}, {cfg.num_warps} warps{more})"


def _fused_fn(cfg, uniform):
    """``(source, target) -> result`` of bidirectional TPS-RPM on the fused kernels with the
    kernel options ``cfg`` (traceable; lfd defaults, float32).

    ``tj.tps_rpm_bij(..., fused=True)`` runs this core with the default ``FusedConfig``; the
    kernel options (tile, warps) are not public, so the benchmark calls the core itself.
    """
    params = _rpm_params(tj.Params.default("tps-rpm-bij", 3, jnp.float32))
    config = tj.Config(method="tps-rpm-bij", normalize=False)
    counts = dict(n_iter=config.iterations, em_iter=config.em_iter,
                  sinkhorn_iters=config.sinkhorn_iters)

    def run(source, target):
        return fused.tps_rpm_bij_fused_core(source.points, target.points, source.mask,
                                            target.mask, params, uniform_weights=uniform,
                                            config=cfg, **counts)
    return run


def _bank_inputs(n_demos, n, seed=0):
    """``n_demos`` demonstration clouds of ``n - 20 .. n`` points, padded: one batched Cloud."""
    rng = np.random.default_rng(seed)
    lo = max(4, n - 20)
    demos = [scene(int(rng.integers(lo, n + 1)), seed=100 + k)[0] for k in range(n_demos)]
    x_knd, mask_kn, _ = clouds.pad_clouds(demos, size=n)
    return tj.Cloud.create(x_knd.astype(np.float32), mask=mask_kn)


def _rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-30)))


def _cost_agreement(cost, ref, sources, targets, uniform):
    """Fused vs pure-JAX float32 costs of a tests x demos batch: median, 99th percentile and
    max relative difference (as :func:`_rel`), and, for the pair of the largest difference, each float32
    cost's relative error against a float64 pure-JAX fit of that pair (does the largest
    difference come from the kernels or from float32 rounding of an ill-conditioned pair?)."""
    cost, ref = np.asarray(cost, float), np.asarray(ref, float)
    rel = np.abs(cost - ref) / np.maximum(np.abs(ref), 1e-30)
    t, k = np.unravel_index(int(np.argmax(rel)), rel.shape)
    with jax.enable_x64(True):
        src = tj.Cloud.create(np.asarray(sources.points[k], np.float64),
                              mask=np.asarray(sources.mask[k]))
        tgt = tj.Cloud.create(np.asarray(targets.points[t], np.float64),
                              mask=np.asarray(targets.mask[t]))
        c64 = float(tj.tps_rpm_bij(src, tgt, uniform_weights=uniform).total_cost)
    return dict(max_rel_cost_diff_vs_pure=float(rel.max()),
                median_rel_cost_diff_vs_pure=float(np.median(rel)),
                p99_rel_cost_diff_vs_pure=float(np.quantile(rel, 0.99)),
                worst_pair=dict(test=int(t), demo=int(k), cost_f64=c64,
                                fused_rel_err_vs_f64=abs(cost[t, k] - c64) / abs(c64),
                                pure_f32_rel_err_vs_f64=abs(ref[t, k] - c64) / abs(c64)))


def case_single(n, repeat, configs):
    x, y, truth = scene(n)
    xa, ya = x.astype(np.float32), y.astype(np.float32)
    source, target = tj.Cloud.create(xa), tj.Cloud.create(ya)
    ext = float(np.max(np.ptp(x, axis=0)))
    rows = []

    def pure(a, b):
        return tj.tps_rpm_bij(a, b)

    stats, ref = time_compiled(pure, (source, target), repeat)
    stats.update(case=f"tps_rpm_bij N={n}", variant="pure JAX", n=n, m=len(ya),
                 fits_per_s=1.0 / stats["median_s"], rmse_m=rmse(ref.transform(xa), truth))
    rows.append(stats)
    for cfg in configs:
        for uniform in (False, True):
            stats, res = time_compiled(_fused_fn(cfg, uniform), (source, target), repeat)
            stats.update(case=f"tps_rpm_bij N={n}",
                         variant=_cfg_label(cfg) + (", uniform weights" if uniform else ""),
                         n=n, m=len(ya), uniform=uniform, fits_per_s=1.0 / stats["median_s"],
                         rmse_m=rmse(res.f(xa), truth), tile=cfg.tile, warps=cfg.num_warps,
                         recompute=cfg.recompute)
            if not uniform:
                stats["max_warp_diff_vs_pure_over_extent"] = float(
                    jnp.max(jnp.abs(res.f(xa) - ref.transform(xa)))) / ext
                stats["max_rel_cost_diff_vs_pure"] = _rel(res.total_cost, ref.total_cost)
            rows.append(stats)
    return rows


def case_bank(n_demos, n, repeat, configs, uniform):
    """1 test vs ``n_demos`` demonstrations: ``tps_rpm_bij(batch="sources")`` and its fused twin."""
    sources = _bank_inputs(n_demos, n)
    _, y, _ = scene(max(4, n - 10), seed=7)
    target = tj.Cloud.create(y.astype(np.float32))
    tag = ", uniform weights" if uniform else ", exact"
    case = f"1 test vs {n_demos} demos{tag}"

    def pure(src, tgt):
        return tj.tps_rpm_bij(src, tgt, batch="sources", uniform_weights=uniform).total_cost

    rows = []
    stats, ref = time_compiled(pure, (sources, target), repeat)
    stats.update(case=case, variant='pure JAX (tps_rpm_bij, batch="sources")', n=n, m=len(y),
                 demos=n_demos, uniform=uniform, fits_per_s=n_demos / stats["median_s"])
    rows.append(stats)
    for cfg in configs:
        one = _fused_fn(cfg, uniform)

        def fast(src, tgt, one=one):
            return jax.vmap(one, in_axes=(0, None))(src, tgt).total_cost
        stats, cost = time_compiled(fast, (sources, target), repeat)
        stats.update(case=case, variant=_cfg_label(cfg), n=n, m=len(y), demos=n_demos,
                     uniform=uniform,
                     fits_per_s=n_demos / stats["median_s"], tile=cfg.tile,
                     warps=cfg.num_warps, recompute=cfg.recompute,
                     max_rel_cost_diff_vs_pure=_rel(cost, ref))
        rows.append(stats)
    return rows


def case_many(n_demos, n_tests, n, repeat, cfg, uniform, chunk, pure_costs=None):
    """``n_tests`` tests x ``n_demos`` demonstrations, the tests in chunks (``lax.map``), each
    chunk batched over tests x demonstrations.

    ``pure_costs``: a dict; the pure-JAX path is timed only when it holds no costs for this
    weighting yet, and its costs are kept there for the next config's agreement check."""
    pure_costs = {} if pure_costs is None else pure_costs
    sources = _bank_inputs(n_demos, n)
    tests = [scene(max(4, n - 10), seed=200 + b)[1] for b in range(n_tests)]
    y_bmd, ym_bm, _ = clouds.pad_clouds(tests, size=n)
    targets = tj.Cloud.create(y_bmd.astype(np.float32), mask=ym_bm)
    tag = ", uniform weights" if uniform else ", exact"
    case = f"{n_tests} tests x {n_demos} demos{tag}"
    chunk = min(chunk, n_tests)

    def chunked(per_test):
        def fn(src, tgt):
            return jax.lax.map(lambda t: per_test(src, t), tgt, batch_size=chunk)
        return fn

    def pure_test(src, t):
        return tj.tps_rpm_bij(src, t, batch="sources", uniform_weights=uniform).total_cost

    one = _fused_fn(cfg, uniform)

    def fused_test(src, t):
        return jax.vmap(one, in_axes=(0, None))(src, t).total_cost

    rows, ref = [], pure_costs.get(uniform)
    if ref is None:
        stats, ref = time_compiled(chunked(pure_test), (sources, targets), repeat)
        pure_costs[uniform] = ref
        stats.update(case=case, variant=f"pure JAX, chunks of {chunk} tests", n=n,
                     demos=n_demos, tests=n_tests, uniform=uniform,
                     fits_per_s=n_demos * n_tests / stats["median_s"])
        rows.append(stats)
    stats, cost = time_compiled(chunked(fused_test), (sources, targets), repeat)
    stats.update(case=case, variant=_cfg_label(cfg) + f", chunks of {chunk} tests", n=n,
                 demos=n_demos, tests=n_tests, uniform=uniform, tile=cfg.tile,
                 warps=cfg.num_warps, recompute=cfg.recompute,
                 fits_per_s=n_demos * n_tests / stats["median_s"])
    stats.update(_cost_agreement(cost, ref, sources, targets, uniform))
    rows.append(stats)
    return rows


def case_accuracy(n, cfg, seeds=(0, 1, 2)):
    """Fused float32 vs pure-JAX float64: warped points max error / extent, cost rel error."""
    warp, cost = [], []
    run32 = jax.jit(_fused_fn(cfg, False))
    for s in seeds:
        x, y, _ = scene(n, seed=s)
        x32, y32 = x.astype(np.float32), y.astype(np.float32)
        r32 = run32(tj.Cloud.create(x32), tj.Cloud.create(y32))
        w32, c32 = np.asarray(r32.f(x32)), float(r32.total_cost)
        with jax.enable_x64(True):
            r64 = tj.tps_rpm_bij(x, y)
            w64, c64 = np.asarray(r64.transform(jnp.asarray(x))), float(r64.total_cost)
        warp.append(float(np.max(np.abs(w32 - w64)) / np.max(np.ptp(x, axis=0))))
        cost.append(abs(c32 - c64) / abs(c64))
    return dict(warp_rel=warp, cost_rel=cost, n=n, tile=cfg.tile, warps=cfg.num_warps)


def add_roofline(rows, ceilings, d=3, n_iter=20, sinkhorn_iters=10):
    """Achieved FLOP/s and bytes/s of each row, as fractions of the measured ceilings."""
    for r in rows:
        if "fits_per_s" not in r or "n" not in r:
            continue
        n = r["n"]
        m = r.get("m", n)
        fl = flops_per_fit(n, m, d, n_iter, sinkhorn_iters, r.get("uniform", False))
        r["flops_per_fit"] = fl
        r["achieved_flops"] = fl * r["fits_per_s"]
        if ceilings:
            r["flops_frac_of_matmul_ceiling"] = r["achieved_flops"] / ceilings[
                "matmul_f32_highest_flops"]
        if r["variant"].startswith("fused"):
            by = bytes_per_fit(n, m, d, n_iter, r.get("uniform", False), r.get("tile", 32))
            r["bytes_per_fit_est"] = by
            r["achieved_bytes_per_s_est"] = by * r["fits_per_s"]
            sc = scratch_bytes_per_fit(n, m, n_iter, sinkhorn_iters, r.get("tile", 32),
                                       r.get("recompute", False))
            r["scratch_bytes_per_fit_est"] = sc
            if ceilings:
                r["bytes_frac_of_copy_bw_est"] = r["achieved_bytes_per_s_est"] / ceilings[
                    "copy_bytes_per_s"]
                r["scratch_frac_of_copy_bw_est"] = sc * r["fits_per_s"] / ceilings[
                    "copy_bytes_per_s"]


def print_table(result):
    info = result["info"]
    print(f"\ndevice: {info['platform']} ({info['device']}), {info['cores']} cores, "
          f"jax {info['jax']}, {info['date']}")
    print("\n| case | variant | compile s | median ms | min ms | max ms | fits/s | "
          "% matmul ceil. | % copy BW (est.) | K scratch, % copy BW (est.) | "
          "fused vs pure: warp/extent (single), cost rel. |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in result["rows"]:
        if "error" in r:
            print(f"| {r.get('case')} | {r.get('variant', '')} | error: {r['error'][:120]} |")
            continue
        fl = r.get("flops_frac_of_matmul_ceiling")
        bw = r.get("bytes_frac_of_copy_bw_est")
        sc = r.get("scratch_frac_of_copy_bw_est")
        diff = r.get("max_warp_diff_vs_pure_over_extent", r.get("max_rel_cost_diff_vs_pure"))
        print(f"| {r['case']} | {r['variant']} | {r['compile_s']:.2f} | "
              f"{r['median_s'] * 1e3:.3f} | {r['min_s'] * 1e3:.3f} | {r['max_s'] * 1e3:.3f} | "
              f"{r['fits_per_s']:,.0f} | {'-' if fl is None else f'{100 * fl:.1f}'} | "
              f"{'-' if bw is None else f'{100 * bw:.1f}'} | "
              f"{'-' if sc is None else f'{100 * sc:.1f}'} | "
              f"{'-' if diff is None else f'{diff:.1e}'} |")
    a = LFD_ANCHOR
    print(f"| anchor: lfd, {a['card']} | {a['demos']} demos, {a['iterations']} iterations "
          f"(recorded) | - | {a['ms']} | - | - | {a['fits_per_s']:,.0f} | - | - | - | - |")
    if "accuracy" in result:
        acc = result["accuracy"]
        print(f"\nfused float32 vs pure-JAX float64 (N={acc['n']}, 3 scenes): warped points max "
              f"err / extent {max(acc['warp_rel']):.1e}, total cost rel err "
              f"{max(acc['cost_rel']):.1e}")
    for r in result["rows"]:
        if "worst_pair" in r:
            w = r["worst_pair"]
            print(f"{r['case']}, {r['variant']}: fused vs pure cost rel. diff median "
                  f"{r['median_rel_cost_diff_vs_pure']:.1e}, p99 "
                  f"{r['p99_rel_cost_diff_vs_pure']:.1e}, max {r['max_rel_cost_diff_vs_pure']:.1e}"
                  f"; worst pair vs float64: fused {w['fused_rel_err_vs_f64']:.1e}, pure float32 "
                  f"{w['pure_f32_rel_err_vs_f64']:.1e}")
    if "ceilings" in result:
        c = result["ceilings"]
        print(f"ceilings: f32 HIGHEST matmul {c['matmul_f32_highest_flops'] / 1e12:.1f} TFLOP/s, "
              f"copy {c['copy_bytes_per_s'] / 1e12:.2f} TB/s")


def _write(result, out):
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    tmp = out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(result, fh, indent=2)
    os.replace(tmp, out)


def run_all(*, n=150, demos=148, tests=None, chunk=64, configs=None, repeat=20,
            cases=("ceilings", "single", "bank", "uniform", "many", "accuracy"), out=None,
            log=print, many_configs=None):
    """Every case; the JSON is rewritten after each one (a cut-off run keeps what it did).

    A case that fails (a kernel that does not compile on this device, say) is
    recorded as an error row and the next one runs.
    """
    gpu = jax.devices()[0].platform != "cpu"
    configs = configs or [fused.FusedConfig()]
    if not gpu:
        configs = [dataclasses.replace(c, interpret=True) for c in configs]
        many_configs = many_configs and [dataclasses.replace(c, interpret=True)
                                         for c in many_configs]
    tests = tests or (512 if gpu else 2)
    result = dict(info=device_info(), rows=[], lfd_anchor=LFD_ANCHOR,
                  interpret=not gpu, configs=[dataclasses.asdict(c) for c in configs])
    rows = result["rows"]
    ceilings = None

    def step(name, fn):
        t0 = time.perf_counter()
        try:
            new = fn()
        except Exception as err:  # noqa: BLE001 - recorded in the table, not hidden
            traceback.print_exc()
            new = [dict(case=name, variant="", error=f"{type(err).__name__}: {err}"[:600])]
        if isinstance(new, list):
            add_roofline(new, ceilings)
            rows.extend(new)
            for r in new:
                log(f"  {r.get('case')} / {r.get('variant')}: "
                    f"{r.get('median_s', float('nan')) * 1e3:.3f} ms "
                    f"{r.get('fits_per_s', float('nan')):,.0f} fits/s {r.get('error', '')}")
        log(f"[{name}: {time.perf_counter() - t0:.1f} s]")
        if out:
            _write(result, out)
        return new

    def best(case_prefix):
        cand = [r for r in rows if r.get("case", "").startswith(case_prefix)
                and r.get("variant", "").startswith("fused") and "median_s" in r]
        if not cand:
            return configs[0]
        r = min(cand, key=lambda r: r["median_s"])
        return dataclasses.replace(configs[0], tile=r["tile"], num_warps=r["warps"],
                                   recompute=r.get("recompute", False))

    if "ceilings" in cases:
        got = step("ceilings", bench_ceilings)
        if isinstance(got, dict):
            ceilings = result["ceilings"] = got
    if "single" in cases:
        step("single", lambda: case_single(n, repeat, configs))
    if "accuracy" in cases:
        cfg_a = best(f"tps_rpm_bij N={n}")
        got = step("accuracy", lambda: case_accuracy(n, cfg_a))
        if isinstance(got, dict):
            result["accuracy"] = got
    if "bank" in cases:
        step("bank", lambda: case_bank(demos, n, repeat, configs, uniform=False))
    if "uniform" in cases:
        step("uniform bank", lambda: case_bank(demos, n, repeat, configs, uniform=True))
    if "many" in cases:
        rep, pure_costs = max(3, repeat // 4), {}
        for uniform, tag in ((False, "exact"), (True, "uniform")):
            for cfg_m in many_configs or [best(f"1 test vs {demos} demos, {tag}")]:
                step(f"many {tag}", lambda: case_many(demos, tests, n, rep, cfg_m, uniform,
                                                      chunk, pure_costs))
    return result


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument("--out", default=None,
                        help="JSON file (default benchmarks/results/fused_<platform>.json)")
    parser.add_argument("--cases", default="ceilings,single,bank,uniform,many,accuracy")
    parser.add_argument("--configs", default="32x4", help="tile x warps, comma-separated")
    parser.add_argument("--many-configs", default=None,
                        help="configs of the many cases (default: the bank cases' fastest)")
    parser.add_argument("--n", type=int, default=150, help="points per cloud")
    parser.add_argument("--demos", type=int, default=148)
    parser.add_argument("--tests", type=int, default=None, help="test clouds (many cases)")
    parser.add_argument("--chunk", type=int, default=64, help="tests per chunk (many cases)")
    args = parser.parse_args(argv)
    out = args.out or os.path.join(HERE, "results",
                                   f"fused_{jax.devices()[0].platform}.json")
    result = run_all(n=args.n, demos=args.demos, tests=args.tests, chunk=args.chunk,
                     configs=parse_configs(args.configs), repeat=5 if args.quick else 20,
                     cases=tuple(args.cases.split(",")), out=out,
                     many_configs=parse_configs(args.many_configs) if args.many_configs else None)
    print_table(result)
    _write(result, out)
    print("wrote", out)


if __name__ == "__main__":
    main(sys.argv[1:])
