"""Performance suite of the registration core: one command, a table and a JSON file.

Usage::

    python -m benchmarks.run [--quick] [--out FILE] [--cases single,tpsn,bank,many,scaling,fused]

Runs on whatever device JAX sees.  Every case reports the first-call compile
time (``lower().compile()``) apart from the run time (median / min / max over
repeats of a ``block_until_ready`` call), throughput, and memory: XLA's buffer
assignment of the compiled program (arguments + outputs + temporaries) and, on
GPUs, the allocator's peak.  Baselines run in the same process on the same
clouds: the pre-optimisation path of the library (all-log-domain Sinkhorn and
``jnp.linalg.solve``, restored by patching), the float64 NumPy implementation of
``benchmarks/numpy_rpm.py``, and pycpd's deformable CPD when a Python with pycpd
is given by ``--cpd-python`` (it runs in that interpreter, in a subprocess).
Accuracy is the RMSE of the warped source points against the known warp.

Case ``fused`` (default on a GPU) runs ``benchmarks/fused.py``: the fused Pallas
kernels beside the pure-JAX path (its own table and ``fused`` key in the JSON);
on a CPU, only when asked for, at tiny sizes in Pallas interpret mode (a check
of the command, not a timing).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np

import jax
import jax.numpy as jnp

import tpsn_jax as tj
from tpsn_jax import clouds
from tpsn_jax import datasets as synthetic
from tpsn_jax._src import assign, tps  # patched by plain_path() only

HERE = os.path.dirname(os.path.abspath(__file__))


def scene(n, seed=0, d=3):
    """A metre-scale source cloud, its warped/noisy/outlier target and the true warp."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, 0.3, size=(n, d)) + np.array([0.5, -0.15, 0.7])[:d]
    y, _, truth = synthetic.perturbed_copy(x, outlier_frac=0.1, missing_frac=0.1, seed=seed)
    return x, y, truth


def rmse(warped, truth):
    return float(np.sqrt(np.mean(np.sum((np.asarray(warped, float) - truth) ** 2, axis=1))))


def device_info():
    dev = jax.devices()[0]
    return dict(platform=dev.platform, device=str(dev.device_kind), jax=jax.__version__,
                cpu=platform.processor() or platform.machine(), cores=os.cpu_count(),
                date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))


def _peak_gpu():
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def time_compiled(fn, args, repeat, min_time=0.0):
    """Compile ``jax.jit(fn)`` on ``args`` and time it: a dict of seconds and bytes."""
    jitted = jax.jit(fn)
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = compiled(*args)
    jax.block_until_ready(out)
    times = []
    t_start = time.perf_counter()
    while len(times) < repeat or time.perf_counter() - t_start < min_time:
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
        if len(times) >= 10 * repeat:
            break
    mem = compiled.memory_analysis()
    xla_bytes = None
    if mem is not None:
        xla_bytes = int(mem.argument_size_in_bytes + mem.output_size_in_bytes
                        + mem.temp_size_in_bytes)
    return dict(compile_s=compile_s, median_s=float(np.median(times)), min_s=float(np.min(times)),
                max_s=float(np.max(times)), repeats=len(times), xla_bytes=xla_bytes,
                gpu_peak_bytes=_peak_gpu()), out


@contextlib.contextmanager
def plain_path():
    """The registration as it was before the speed work: every Sinkhorn sweep in the log
    domain and ``jnp.linalg.solve`` (whose pivot-to-permutation loop dominated on CPU)."""
    saved = assign.outlier_sinkhorn_full, tps.lu_solve_square
    assign.outlier_sinkhorn_full = assign.outlier_sinkhorn_log
    tps.lu_solve_square = jnp.linalg.solve
    jax.clear_caches()  # the library's inner jit caches hold traces of the fast path
    try:
        yield
    finally:
        assign.outlier_sinkhorn_full, tps.lu_solve_square = saved
        jax.clear_caches()


def bench_single(n, repeat, with_plain=True, dtype=np.float32):
    x, y, truth = scene(n)
    xa, ya = x.astype(dtype), y.astype(dtype)
    fn = lambda a, b: tj.tps_rpm_bij(a, b)  # noqa: E731
    rows = []
    variants = [("tpsn_jax", contextlib.nullcontext)]
    if with_plain:
        variants.append(("tpsn_jax before (log Sinkhorn, jnp.linalg.solve)", plain_path))
    for label, ctx in variants:
        with ctx():
            stats, res = time_compiled(fn, (xa, ya), repeat)
        stats.update(case="tps_rpm_bij", variant=label, n=n, m=len(y),
                     dtype=np.dtype(dtype).name, fits_per_s=1.0 / stats["median_s"],
                     rmse_m=rmse(res.transform(xa), truth))
        rows.append(stats)
    return rows


def bench_numpy(n, repeat):
    from benchmarks import numpy_rpm
    x, y, truth = scene(n)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f, _, _, _ = numpy_rpm.tps_rpm_bij(x, y)
        times.append(time.perf_counter() - t0)
    return dict(case="tps_rpm_bij", variant="NumPy/SciPy float64 (benchmarks/numpy_rpm.py)", n=n,
                m=len(y), dtype="float64", compile_s=0.0, median_s=float(np.median(times)),
                min_s=float(np.min(times)), max_s=float(np.max(times)), repeats=repeat,
                fits_per_s=1.0 / float(np.median(times)), rmse_m=rmse(f(x), truth))


_CPD_SCRIPT = r"""
import json, sys, time, numpy as np
from pycpd import DeformableRegistration
d = np.load(sys.argv[1])
x, y = d["x"], d["y"]
times = []
for _ in range(int(sys.argv[2])):
    t0 = time.perf_counter()
    reg = DeformableRegistration(X=y, Y=x)
    ty, _ = reg.register()
    times.append(time.perf_counter() - t0)
np.save(sys.argv[3], ty)
print(json.dumps(times))
"""


def bench_cpd(n, repeat, python):
    x, y, truth = scene(n)
    with tempfile.TemporaryDirectory() as tmp:
        data, script, out = (os.path.join(tmp, f) for f in ("d.npz", "cpd.py", "ty.npy"))
        np.savez(data, x=x, y=y)
        with open(script, "w") as fh:
            fh.write(_CPD_SCRIPT)
        proc = subprocess.run([python, script, data, str(repeat), out], capture_output=True,
                              text=True, timeout=1800)
        if proc.returncode != 0:
            return dict(case="tps_rpm_bij", variant="pycpd deformable CPD", n=n,
                        error=proc.stderr[-300:])
        times = json.loads(proc.stdout.strip().splitlines()[-1])
        ty = np.load(out)
    return dict(case="tps_rpm_bij", variant="pycpd deformable CPD (float64, 1 thread)", n=n,
                m=len(y), dtype="float64", compile_s=0.0, median_s=float(np.median(times)),
                min_s=float(np.min(times)), max_s=float(np.max(times)), repeats=len(times),
                fits_per_s=1.0 / float(np.median(times)), rmse_m=rmse(ty, truth))


def bench_tpsn(n, n_normals, repeat):
    x, y, truth = scene(n)
    rng = np.random.default_rng(1)
    u = rng.normal(size=(n_normals, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    f32 = lambda a: a.astype(np.float32)  # noqa: E731
    source = tj.Cloud.create(f32(x), f32(u), sites=f32(x[:n_normals]))
    target = tj.Cloud.create(f32(y), f32(u), sites=f32(y[:n_normals]))
    stats, res = time_compiled(lambda a, b: tj.tpsn_rpm(a, b), (source, target), repeat)
    stats.update(case="tpsn_rpm", variant="tpsn_jax", n=n, m=len(y), normals=n_normals,
                 dtype="float32", fits_per_s=1.0 / stats["median_s"])
    return [stats]


def _bank_inputs(n_demos, n, seed=0):
    """``n_demos`` demonstration clouds of ``n - 20 .. n`` points, padded: one batched Cloud."""
    rng = np.random.default_rng(seed)
    demos = [scene(int(rng.integers(n - 20, n + 1)), seed=100 + k)[0] for k in range(n_demos)]
    x_knd, mask_kn, _ = clouds.pad_clouds(demos, size=n)
    return tj.Cloud.create(x_knd.astype(np.float32), mask=mask_kn)


def bench_bank(n_demos, n, repeat, with_plain_vmap=True, uniform=False):
    """One test cloud against ``n_demos`` demonstrations: ``tps_rpm_bij(batch="sources")``."""
    sources = _bank_inputs(n_demos, n)
    tag = " uniform weights" if uniform else ""
    _, y, _ = scene(n - 10, seed=7)
    target = tj.Cloud.create(y.astype(np.float32))

    def batched(src, tgt):
        return tj.tps_rpm_bij(src, tgt, batch="sources", uniform_weights=uniform).total_cost

    rows = []
    stats, cost = time_compiled(batched, (sources, target), repeat)
    stats.update(case=f"1 test vs {n_demos} demos", variant='tps_rpm_bij(batch="sources")' + tag,
                 n=n, demos=n_demos, fits_per_s=n_demos / stats["median_s"])
    rows.append(stats)
    if with_plain_vmap:
        def plain(src, tgt):
            return jax.vmap(lambda s: tj.tps_rpm_bij(s, tgt).total_cost)(src)
        stats2, cost2 = time_compiled(plain, (sources, target), max(2, repeat // 2))
        stats2.update(case=f"1 test vs {n_demos} demos", variant="vmap(tps_rpm_bij)", n=n,
                      demos=n_demos, fits_per_s=n_demos / stats2["median_s"],
                      max_rel_cost_diff=float(np.max(np.abs(np.asarray(cost2) - np.asarray(cost))
                                                     / np.abs(np.asarray(cost2)))))
        rows.append(stats2)
    return rows


def bench_many(n_demos, n_tests, n, repeat, chunk=None, uniform=False):
    """``n_tests`` test clouds x ``n_demos`` demonstrations: ``tps_rpm_bij(batch="product")``,
    or with ``chunk``, ``batch="sources"`` over the tests in chunks (``lax.map``)."""
    sources = _bank_inputs(n_demos, n)
    tests = [scene(n - 10, seed=200 + b)[1] for b in range(n_tests)]
    y_bmd, ym_bm, _ = clouds.pad_clouds(tests, size=n)
    targets = tj.Cloud.create(y_bmd.astype(np.float32), mask=ym_bm)

    def fast(src, tgt):
        if chunk is None or chunk >= n_tests:
            return tj.tps_rpm_bij(src, tgt, batch="product", uniform_weights=uniform).total_cost
        # bounded memory: test clouds in chunks, each chunk batched over tests x demos
        return jax.lax.map(lambda t: tj.tps_rpm_bij(
            src, t, batch="sources", uniform_weights=uniform).total_cost, tgt, batch_size=chunk)

    stats, cost = time_compiled(fast, (sources, targets), repeat)
    variant = ('tps_rpm_bij(batch="product")' if chunk is None or chunk >= n_tests else
               f'tps_rpm_bij(batch="sources"), chunks of {chunk} tests')
    stats.update(case=f"{n_tests} tests x {n_demos} demos",
                 variant=variant + (" uniform weights" if uniform else ""), n=n,
                 demos=n_demos, tests=n_tests,
                 fits_per_s=n_demos * n_tests / stats["median_s"])
    return [stats]


def f32_vs_f64(n=150, seeds=(0, 1, 2)):
    """max |f32 - f64| of warped points relative to the cloud extent, and of the costs."""
    warp, cost = [], []
    for s in seeds:
        x, y, _ = scene(n, seed=s)
        r32 = tj.tps_rpm_bij(x.astype(np.float32), y.astype(np.float32))
        w32, c32 = np.asarray(r32.transform(x.astype(np.float32))), np.asarray(r32.total_cost)
        with jax.enable_x64(True):
            r64 = tj.tps_rpm_bij(x, y)
            w64, c64 = np.asarray(r64.transform(jnp.asarray(x))), np.asarray(r64.total_cost)
        warp.append(float(np.max(np.abs(w32 - w64)) / np.max(np.ptp(x, axis=0))))
        cost.append(float(abs(c32 - c64) / abs(c64)))
    return dict(warp_rel=warp, cost_rel=cost)


def bench_scaling(sizes, repeat):
    rows = []
    for n in sizes:
        x, y, truth = scene(n)
        xa, ya = x.astype(np.float32), y.astype(np.float32)
        try:
            stats, res = time_compiled(lambda a, b: tj.tps_rpm_bij(a, b), (xa, ya),
                                       repeat if n <= 1000 else 1)
        except Exception as err:  # noqa: BLE001 - reported, not hidden
            rows.append(dict(case="scaling", n=n, error=f"{type(err).__name__}: {err}"[:300]))
            continue
        dense = 4 * (n + 4) * (n + 4) * 2 + 4 * (n + 1) * (len(y) + 1) * 4
        stats.update(case="scaling", variant="tps_rpm_bij", n=n, m=len(y),
                     fits_per_s=1.0 / stats["median_s"], rmse_m=rmse(res.transform(xa), truth),
                     dense_block_bytes=dense)
        rows.append(stats)
    return rows


def bench_ceilings():
    """Measured device ceilings: float32 HIGHEST matmul FLOP/s and copy bandwidth."""
    gpu = jax.devices()[0].platform != "cpu"
    n = 8192 if gpu else 1024
    a = jnp.ones((n, n), jnp.float32)
    mm = jax.jit(lambda u, v: jnp.matmul(u, v, precision=jax.lax.Precision.HIGHEST))
    st, _ = time_compiled(mm, (a, a), 5)
    flops = 2 * n ** 3 / st["min_s"]
    size = (1 << 28) if gpu else (1 << 24)
    b = jnp.ones((size,), jnp.float32)
    st2, _ = time_compiled(lambda u: u * 2.0, (b,), 5)
    bw = 2 * 4 * size / st2["min_s"]
    return dict(matmul_f32_highest_flops=flops, copy_bytes_per_s=bw, matmul_n=n)


def _fmt_bytes(b):
    return "-" if b is None else f"{b / 2**20:.1f} MiB"


def print_table(result):
    info = result["info"]
    print(f"\ndevice: {info['platform']} ({info['device']}), {info['cores']} cores, "
          f"jax {info['jax']}, {info['date']}")
    print("\n| case | variant | N | compile s | median ms | min ms | max ms | fits/s | "
          "XLA memory | GPU peak | RMSE mm |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in result["rows"]:
        if "error" in r:
            print(f"| {r['case']} | {r.get('variant', '')} | {r['n']} | error: {r['error'][:80]} |")
            continue
        rm = f"{r['rmse_m'] * 1e3:.2f}" if "rmse_m" in r else "-"
        fps = f"{r['fits_per_s']:.0f}" if "fits_per_s" in r else "-"
        print(f"| {r['case']} | {r['variant']} | {r['n']} | {r['compile_s']:.2f} | "
              f"{r['median_s'] * 1e3:.2f} | {r['min_s'] * 1e3:.2f} | {r['max_s'] * 1e3:.2f} | "
              f"{fps} | {_fmt_bytes(r.get('xla_bytes'))} | {_fmt_bytes(r.get('gpu_peak_bytes'))} "
              f"| {rm} |")
    if "f32_vs_f64" in result:
        a = result["f32_vs_f64"]
        print(f"\nfloat32 vs float64: warped points max err / extent "
              f"{max(a['warp_rel']):.1e}, total cost rel err {max(a['cost_rel']):.1e}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats and sizes")
    parser.add_argument("--out", default=None, help="JSON file (default benchmarks/results/"
                        "perf_<platform>.json)")
    parser.add_argument("--cases", default=None,
                        help="default: single,tpsn,bank,uniform,many,scaling,ceilings,accuracy"
                        " (and fused on a GPU)")
    parser.add_argument("--cpd-python", default=None,
                        help="a Python interpreter with pycpd installed (optional baseline)")
    parser.add_argument("--tests", type=int, default=None, help="test clouds in the many case")
    parser.add_argument("--chunk", type=int, default=None, help="tests per chunk (many case)")
    parser.add_argument("--sizes", default=None, help="comma-separated N of the scaling case")
    parser.add_argument("--fused-configs", default="32x4",
                        help="fused case: tile x warps, comma-separated")
    parser.add_argument("--fused-cases", default=None,
                        help="fused case: its sub-cases (default ceilings,single,accuracy,bank,"
                        "uniform,many; without many under --quick)")
    args = parser.parse_args(argv)
    gpu = jax.devices()[0].platform != "cpu"
    if args.cases is None:
        args.cases = ("single,tpsn,bank,uniform,many,scaling,ceilings,accuracy"
                      + (",fused" if gpu else ""))
    cases = set(args.cases.split(","))
    repeat = 5 if args.quick else 20
    result = dict(info=device_info(), rows=[])
    rows = result["rows"]

    def log(new):
        rows.extend(new)
        for r in new:
            print(f"  {r.get('case')} / {r.get('variant')} N={r.get('n')}: "
                  f"{r.get('median_s', float('nan')) * 1e3:.2f} ms", flush=True)

    if "single" in cases:
        log(bench_single(150, repeat))
        log([bench_numpy(150, 3 if args.quick else 5)])
        if args.cpd_python:
            log([bench_cpd(150, 3, args.cpd_python)])
    if "tpsn" in cases:
        log(bench_tpsn(150, 100, repeat))
    if "bank" in cases:
        log(bench_bank(148, 150, repeat, with_plain_vmap=True))
    if "uniform" in cases:
        log(bench_bank(148, 150, repeat, with_plain_vmap=False, uniform=True))
    if "many" in cases:
        n_tests = args.tests or (512 if gpu else 4)
        log(bench_many(148, n_tests, 150, max(3, repeat // 4),
                       chunk=args.chunk or (64 if gpu else None)))
        if "uniform" in cases:
            log(bench_many(148, n_tests, 150, max(3, repeat // 4),
                           chunk=args.chunk or (64 if gpu else None), uniform=True))
    if "scaling" in cases:
        if args.sizes:
            sizes = [int(s) for s in args.sizes.split(",")]
        else:
            sizes = [150, 500, 1000, 2000, 5000] if gpu else (
                [150, 500, 1000] if args.quick else [150, 500, 1000, 2000])
        log(bench_scaling(sizes, max(2, repeat // 4)))
        if not gpu and args.cpd_python and not args.quick:
            log([bench_cpd(1000, 1, args.cpd_python)])
    if "ceilings" in cases:
        result["ceilings"] = bench_ceilings()
        print("  ceilings:", result["ceilings"], flush=True)
    if "accuracy" in cases:
        result["f32_vs_f64"] = f32_vs_f64()
    out = args.out or os.path.join(HERE, "results", f"perf_{result['info']['platform']}.json")
    if "fused" in cases:
        from benchmarks import fused as fused_bench
        small = {} if gpu else dict(n=20, demos=4)
        configs = fused_bench.parse_configs(args.fused_configs if gpu else "8x4")
        fused_cases = ("ceilings", "single", "bank", "uniform", "many", "accuracy")
        if args.quick:
            fused_cases = ("ceilings", "single", "bank", "uniform", "accuracy")
        if args.fused_cases:
            fused_cases = tuple(args.fused_cases.split(","))
        partial = os.path.splitext(out)[0] + "_fused_partial.json"
        result["fused"] = fused_bench.run_all(configs=configs, repeat=repeat, cases=fused_cases,
                                              chunk=args.chunk or 64,
                                              tests=args.tests or (None if gpu else 2),
                                              out=partial, **small)
        os.remove(partial)
    print_table(result)
    if "fused" in result:
        fused_bench.print_table(result["fused"])
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    tmp = out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(result, fh, indent=2)
    os.replace(tmp, out)
    print("wrote", out)


if __name__ == "__main__":
    main(sys.argv[1:])
