"""The core test files on one GPU, with settings that fit one card: a table and a JSON file.

Usage::

    python -m benchmarks.gpu_tests [--workers 4] [--timeout 300] [--out FILE] [--allow-cpu]
                                   [-- extra pytest arguments]

Runs ``CORE_FILES`` with pytest on the GPU JAX sees, ``--workers`` processes
sharing the card (``--dist loadfile``: one file per worker at a time), and
sets for every worker:

* ``XLA_PYTHON_CLIENT_PREALLOCATE=false``: each process takes GPU memory as it
  needs it, instead of 75 % of the card each (several workers that preallocate
  run out of memory);
* ``JAX_DEFAULT_MATMUL_PRECISION=highest``: float32 matrix products in full
  float32, not TF32 (NVIDIA's default on Ampere and later, 10 mantissa bits),
  since the tests compare float32 results with float64 references at float32
  tolerances.

A per-test limit of ``--timeout`` seconds (default 300: each worker compiles every
program for the GPU).  Exits with pytest's status; writes the counts, the
failures and the device to ``--out`` (atomically).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CORE_FILES = ["tests/test_register.py", "tests/test_tps.py", "tests/test_anneal.py",
              "tests/test_batch.py", "tests/test_normal_anneal.py", "tests/test_gradients.py",
              "tests/test_solve.py", "tests/test_fused.py"]
GPU_ENV = {"XLA_PYTHON_CLIENT_PREALLOCATE": "false", "JAX_DEFAULT_MATMUL_PRECISION": "highest"}


def _device(env):
    code = ("import jax, json; d = jax.devices()[0]; print(json.dumps(dict(backend="
            "jax.default_backend(), kind=d.device_kind, count=jax.device_count(), "
            "jax=jax.__version__)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         cwd=ROOT, timeout=300)
    if out.returncode != 0:
        raise SystemExit(f"gpu_tests: jax did not start: {out.stderr.strip()[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _junit(path):
    root = ET.parse(path).getroot()
    cases = root.iter("testcase")
    counts = dict(passed=0, failed=0, skipped=0)
    failures, slowest = [], []
    for case in cases:
        name = f"{case.get('classname')}::{case.get('name')}"
        slowest.append((float(case.get("time", 0.0)), name))
        bad = case.find("failure") if case.find("failure") is not None else case.find("error")
        if bad is not None:
            counts["failed"] += 1
            failures.append(dict(test=name, message=(bad.get("message") or "")[:2000]))
        elif case.find("skipped") is not None:
            counts["skipped"] += 1
        else:
            counts["passed"] += 1
    slowest.sort(reverse=True)
    return counts, failures, [dict(test=n, seconds=round(t, 1)) for t, n in slowest[:10]]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--workers", type=int, default=4, help="pytest-xdist workers (default 4)")
    parser.add_argument("--timeout", type=int, default=300, help="per-test limit, seconds")
    parser.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results",
                                                      "gpu_tests.json"))
    parser.add_argument("--allow-cpu", action="store_true",
                        help="run even where jax finds no GPU (a check of the command)")
    parser.add_argument("pytest_args", nargs="*", help="after --: more pytest arguments")
    args = parser.parse_args(argv)
    if args.workers < 0 or args.timeout <= 0:
        parser.error("--workers must be >= 0 and --timeout > 0")

    env = dict(os.environ)
    env.update({k: env.get(k, v) for k, v in GPU_ENV.items()})
    device = _device(env)
    if device["backend"] not in ("gpu", "cuda", "rocm") and not args.allow_cpu:
        raise SystemExit(f"gpu_tests: jax's default backend is {device['backend']!r}, not a GPU "
                         f"(install a GPU jax: README, Install; or pass --allow-cpu)")
    with tempfile.TemporaryDirectory() as tmp:
        junit = os.path.join(tmp, "junit.xml")
        cmd = [sys.executable, "-m", "pytest", *CORE_FILES, "-q", "-o", "addopts=",
               "-m", "not slow", "-p", "no:cacheprovider", f"--timeout={args.timeout}",
               f"--junitxml={junit}"]
        if args.workers:
            cmd += ["-n", str(args.workers), "--dist", "loadfile"]
        cmd += args.pytest_args
        print("gpu_tests:", " ".join(f"{k}={env[k]}" for k in GPU_ENV), " ".join(cmd[1:]),
              flush=True)
        t0 = time.time()
        status = subprocess.run(cmd, env=env, cwd=ROOT).returncode
        wall = time.time() - t0
        counts, failures, slowest = (_junit(junit) if os.path.exists(junit)
                                     else (dict(passed=0, failed=0, skipped=0), [], []))
    result = dict(device=device, python=platform.python_version(), workers=args.workers,
                  timeout_s=args.timeout, env={k: env[k] for k in GPU_ENV},
                  files=CORE_FILES, wall_s=round(wall, 1), exit_status=status, **counts,
                  failures=failures, slowest=slowest,
                  date=time.strftime("%Y-%m-%d", time.gmtime()))
    print(f"\n{'device':<28} {'workers':>7} {'passed':>6} {'failed':>6} {'skipped':>7} {'wall s':>7}")
    print(f"{device['kind'][:28]:<28} {args.workers:>7} {counts['passed']:>6} "
          f"{counts['failed']:>6} {counts['skipped']:>7} {wall:>7.0f}")
    for f in failures:
        print("FAILED", f["test"], "-", f["message"][:300])
    folder = os.path.dirname(os.path.abspath(args.out))
    os.makedirs(folder, exist_ok=True)
    tmp_out = f"{args.out}.tmp{os.getpid()}"
    with open(tmp_out, "w") as fh:
        json.dump(result, fh, indent=1)
    os.replace(tmp_out, args.out)
    return status


if __name__ == "__main__":
    sys.exit(main())
