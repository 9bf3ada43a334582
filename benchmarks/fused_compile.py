"""Compile time and run time of the fused Pallas kernels per block size: one table and a JSON file.

Usage::

    python -m benchmarks.fused_compile [--n 150] [--configs 256x8,128x4,...]
                                       [--programs estep,uniform,exact] [--timeout 90]
                                       [--budget 420] [--out FILE]

Each (program, tile, warps) is compiled and timed in its own subprocess with a
wall-clock limit, so a program whose compile does not finish is recorded as
"> limit" and the next one runs.  Programs, one registration pair of ``N``
points (the scene of ``benchmarks/run.py``, lfd defaults, float32):

* ``estep``: one fused E-step kernel (:func:`tpsn_jax._src.fused.estep_fused`,
  exact-weight targets, 10 Sinkhorn sweeps), alone and ``vmap``-ed over 148 pairs;
* ``uniform``: the whole uniform-weight anneal in one kernel (20 iterations), alone and
  ``vmap``-ed over 148 pairs;
* ``exact``: the exact-weight registration, fused E-steps and the XLA LU solves.

A configuration ``TILExWARPS`` may end in ``r``: the Sinkhorn matrix is rebuilt
at each read (``FusedConfig(recompute=True)``) instead of stored in scratch.
The pure-JAX ``tps_rpm_bij`` of the same pair is timed in the same run.  Off a GPU
the kernels run in Pallas interpret mode: only a check of the command.

``--lowered`` measures, on any machine, the size of the whole registration
program (``uniform`` and ``exact``) lowered for CUDA (``lower(lowering_platforms=
("cuda",))``, whose text embeds the Triton kernels) per tile: a proxy of how the
GPU program grows with the number of blocks.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

DEFAULT_CONFIGS = "256x8,256x16,128x4,128x8,64x4,32x4"


def _median_ms(fn, args, repeat):
    import jax
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts)), 1e3 * float(np.min(ts))


def _compile_and_time(fn, args, repeat):
    import jax
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))
    med, low = _median_ms(compiled, args, repeat)
    return dict(compile_s=compile_s, median_ms=med, min_ms=low)


def parse_config(text):
    """``"64x4"`` / ``"64x4r"`` -> ``(tile, warps, recompute)``."""
    text = text.strip().lower()
    recompute = text.endswith("r")
    tile, warps = (int(v) for v in text.rstrip("r").split("x"))
    return tile, warps, recompute


def _label(r):
    return f"{r['tile']}x{r['warps']}" + ("r" if r.get("recompute") else "")


def _batched_sources(x32, k=148):
    import jax.numpy as jnp
    return jnp.broadcast_to(x32, (k,) + x32.shape) * (1.0 + 1e-3 * jnp.arange(k))[:, None, None]


def one(program, tile, warps, n, repeat, recompute=False):
    """Compile and time one program in this process; returns a row."""
    import jax
    import jax.numpy as jnp
    import tpsn_jax as tj
    from tpsn_jax._src import fused
    from tpsn_jax._src.solve import _rpm_params
    from benchmarks.run import scene

    gpu = jax.devices()[0].platform != "cpu"
    x, y, _ = scene(n)
    x32, y32 = jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)
    mx, my = jnp.ones(len(x), bool), jnp.ones(len(y), bool)
    row = dict(program=program, tile=tile, warps=warps, recompute=recompute, n=len(x), m=len(y),
               device=str(jax.devices()[0]), jax=jax.__version__, interpret=not gpu)
    if program == "pure":
        src, tgt = tj.Cloud.create(x32), tj.Cloud.create(y32)
        row.update(_compile_and_time(lambda a, b: tj.tps_rpm_bij(a, b).total_cost,
                                     (src, tgt), repeat))
        return row
    cfg = fused.FusedConfig(tile=tile, num_warps=warps, recompute=recompute, interpret=not gpu)
    if program == "estep":
        def estep(x_nd, y_md, fx_nd, gy_md):
            return fused.estep_fused(x_nd, y_md, fx_nd, gy_md, mx, my, 1e-3, 0.1, 0.01,
                                     sinkhorn_iters=10, config=cfg)[:5]
        fx = x32 * 1.01
        row.update(_compile_and_time(estep, (x32, y32, fx, y32), repeat))
        k = 148
        xs = _batched_sources(x32, k)
        batched = jax.vmap(estep, in_axes=(0, None, 0, None))
        b = _compile_and_time(batched, (xs, y32, xs, y32), max(3, repeat // 4))
        row.update(batch=k, batch_compile_s=b["compile_s"], batch_median_ms=b["median_ms"],
                   batch_estep_per_s=k / (b["median_ms"] * 1e-3))
        return row
    params = _rpm_params(tj.Params.default("tps-rpm-bij", 3, jnp.float32))
    config = tj.Config(method="tps-rpm-bij", normalize=False)
    counts = dict(n_iter=config.iterations, em_iter=config.em_iter,
                  sinkhorn_iters=config.sinkhorn_iters)

    def reg(x_nd, y_md):
        res = fused.tps_rpm_bij_fused_core(x_nd, y_md, mx, my, params,
                                           uniform_weights=program == "uniform", config=cfg,
                                           **counts)
        return res.total_cost, res.f.w_nd
    row.update(_compile_and_time(reg, (x32, y32), repeat))
    if program == "uniform":  # throughput: 148 sources against one target
        k = 148
        b = _compile_and_time(jax.vmap(reg, in_axes=(0, None)), (_batched_sources(x32, k), y32),
                              max(3, repeat // 4))
        row.update(batch=k, batch_compile_s=b["compile_s"], batch_median_ms=b["median_ms"],
                   batch_fits_per_s=k / (b["median_ms"] * 1e-3))
    return row


def lowered_sizes(n, tiles=(16, 32, 64, 128, 256)):
    """Characters of the CUDA-lowered registration programs per tile (no GPU needed)."""
    import jax
    import jax.numpy as jnp
    import tpsn_jax as tj
    from tpsn_jax._src import fused
    from tpsn_jax._src.solve import _rpm_params
    from benchmarks.run import scene

    x, y, _ = scene(n)
    x32, y32 = jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)
    mx, my = jnp.ones(len(x), bool), jnp.ones(len(y), bool)
    params = _rpm_params(tj.Params.default("tps-rpm-bij", 3, jnp.float32))
    config = tj.Config(method="tps-rpm-bij", normalize=False)
    counts = dict(n_iter=config.iterations, em_iter=config.em_iter,
                  sinkhorn_iters=config.sinkhorn_iters)
    rows = []
    for tile in tiles:
        cfg = fused.FusedConfig(tile=tile, interpret=False)
        for uniform in (False, True):
            def reg(a, b, uniform=uniform, cfg=cfg):
                return fused.tps_rpm_bij_fused_core(a, b, mx, my, params, config=cfg,
                                                    uniform_weights=uniform, **counts).total_cost
            text = jax.jit(reg).trace(x32, y32).lower(lowering_platforms=("cuda",)).as_text()
            rows.append(dict(program="uniform" if uniform else "exact", tile=tile,
                             chars=len(text), n=len(x), m=len(y)))
            print(json.dumps(rows[-1]), flush=True)
    return rows


def run_all(programs, configs, n, repeat, timeout, budget, log=print):
    rows = []
    start = time.perf_counter()
    jobs = [("pure", 0, 0, False)] + [(p,) + c for p in programs for c in configs]
    for program, tile, warps, recompute in jobs:
        left = budget - (time.perf_counter() - start)
        if left < 10:
            rows.append(dict(program=program, tile=tile, warps=warps, recompute=recompute,
                             skipped="budget"))
            continue
        limit = min(timeout, left)
        cmd = [sys.executable, "-m", "benchmarks.fused_compile", "--one", program,
               f"{tile}x{warps}" + ("r" if recompute else ""), "--n", str(n),
               "--repeat", str(repeat)]
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=limit)
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
            if proc.returncode == 0 and lines:
                row = json.loads(lines[-1])
            else:
                row = dict(program=program, tile=tile, warps=warps, recompute=recompute,
                           error=(proc.stderr or proc.stdout)[-800:])
        except subprocess.TimeoutExpired:
            row = dict(program=program, tile=tile, warps=warps, recompute=recompute,
                       timeout_s=limit)
        row["wall_s"] = time.perf_counter() - t0
        rows.append(row)
        log(json.dumps({k: v for k, v in row.items() if k != "error"})
            + (f" error: {row['error'][-300:]}" if "error" in row else ""))
    return rows


def print_table(rows):
    print("\n| program | tile x warps | compile s | median ms | min ms | 148-pair batch: "
          "compile s / median ms / E-steps or fits per s |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        cfg = "-" if r["program"] == "pure" else _label(r)
        if "timeout_s" in r:
            print(f"| {r['program']} | {cfg} | > {r['timeout_s']:.0f} (not finished) | - | - | - |")
        elif "skipped" in r:
            print(f"| {r['program']} | {cfg} | skipped ({r['skipped']}) | - | - | - |")
        elif "error" in r:
            print(f"| {r['program']} | {cfg} | error: {r['error'][-120:]!r} | - | - | - |")
        else:
            per_s = r.get("batch_estep_per_s", r.get("batch_fits_per_s"))
            b = (f"{r['batch_compile_s']:.1f} / {r['batch_median_ms']:.3f} / "
                 f"{per_s:,.0f}" if "batch" in r else "-")
            print(f"| {r['program']} | {cfg} | {r['compile_s']:.2f} | {r['median_ms']:.3f} | "
                  f"{r['min_ms']:.3f} | {b} |")


def _write_json(path, obj):
    from benchmarks.fused import _write  # imports jax, needed here only
    _write(obj, path)
    print("wrote", path)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--one", nargs=2, metavar=("PROGRAM", "CONFIG"), default=None,
                        help=argparse.SUPPRESS)
    parser.add_argument("--n", type=int, default=150)
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--configs", default=DEFAULT_CONFIGS,
                        help="tile x warps[r], comma-separated (r: recompute)")
    parser.add_argument("--programs", default="estep,uniform,exact")
    parser.add_argument("--timeout", type=float, default=90.0, help="seconds per program")
    parser.add_argument("--budget", type=float, default=420.0, help="seconds for the whole run")
    parser.add_argument("--out", default=None)
    parser.add_argument("--lowered", action="store_true",
                        help="only the CUDA-lowered program sizes per tile (any machine)")
    args = parser.parse_args(argv)
    here = os.path.dirname(os.path.abspath(__file__))
    if args.lowered:
        out = args.out or os.path.join(here, "results", "fused", "lowered_size_cpu.json")
        rows = lowered_sizes(args.n)
        print("\n| tile | exact program chars | uniform program chars |\n|---|---|---|")
        for t in sorted({r["tile"] for r in rows}):
            got = {r["program"]: r["chars"] for r in rows if r["tile"] == t}
            print(f"| {t} | {got['exact']:,} | {got['uniform']:,} |")
        _write_json(out, dict(rows=rows, n=args.n))
        return
    if args.one:
        program, text = args.one
        tile, warps, recompute = parse_config(text)
        print(json.dumps(one(program, tile, warps, args.n, args.repeat, recompute)), flush=True)
        return
    configs = [parse_config(c) for c in args.configs.split(",")]
    rows = run_all(args.programs.split(","), configs, args.n, args.repeat, args.timeout,
                   args.budget)
    print_table(rows)
    out = args.out or os.path.join(here, "results", "fused", "compile_cpu.json")
    _write_json(out, dict(rows=rows, n=args.n))


if __name__ == "__main__":
    main(sys.argv[1:])
