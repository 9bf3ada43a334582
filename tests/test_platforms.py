"""Platforms: MJX's import noise, the per-file memory report, the CUDA extras.

The import checks run in a fresh interpreter (a subprocess), since this process
may have imported MJX already.
"""

import json
import os
import pathlib
import shutil
import subprocess
import sys
import textwrap
import tomllib

import pytest

ROOT = pathlib.Path(__file__).parent.parent
NOISE = ("Failed to import warp", "Failed to import mujoco_warp")


def _run(code, **env):
    full = dict(os.environ, JAX_PLATFORMS="cpu")
    full.pop("TPSN_JAX_SHOW_MJX_IMPORT", None)
    full.update(env)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=full, cwd=ROOT, timeout=200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _warp_installed():
    import importlib.util

    return importlib.util.find_spec("warp") is not None


@pytest.mark.skipif(_warp_installed(), reason="the optional Warp backend is installed")
def test_mjx_import_prints_no_warp_lines_after_tpsn_jax_sim():
    pytest.importorskip("mujoco.mjx")
    plain = _run("from mujoco import mjx")
    if not any(n in plain.stdout for n in NOISE):
        pytest.skip("this MJX release prints no warp lines")
    ours = _run("import tpsn_jax.sim\nfrom mujoco import mjx\nprint('done', mjx.Model.__name__)")
    assert not any(n in ours.stdout + ours.stderr for n in NOISE), ours.stdout
    assert ours.stdout.splitlines()[-1] == "done Model"
    # the opt-out leaves MJX's output as it is
    shown = _run("import tpsn_jax.sim\nfrom mujoco import mjx", TPSN_JAX_SHOW_MJX_IMPORT="1")
    assert shown.stdout == plain.stdout


def test_only_the_absent_backend_lines_are_dropped():
    from tpsn_jax.sim import _quiet_mjx

    text = ("Failed to import warp: No module named 'warp'\n"
            "Failed to import mujoco_warp: No module named 'warp'\n"
            "Failed to import mujoco_warp: No module named 'warp.context'\n"
            "Failed to import warp: CUDA driver version is insufficient\n"
            "Failed to import mujoco_warp: No module named 'numpy'\n"
            "something else\n")
    assert _quiet_mjx.filter_lines(text) == (
        "Failed to import warp: CUDA driver version is insufficient\n"
        "Failed to import mujoco_warp: No module named 'numpy'\n"
        "something else\n")


def test_the_hook_keeps_other_output_warnings_and_stderr_of_the_module(tmp_path):
    pkg = tmp_path / "noisy_pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "mod.py").write_text(textwrap.dedent("""
        import sys, warnings
        print("Failed to import warp: No module named 'warp'")
        print("a real line")
        print("to stderr", file=sys.stderr)
        warnings.warn("a real warning")
        VALUE = 42
    """))
    code = textwrap.dedent(f"""
        import sys, warnings
        sys.path.insert(0, {str(tmp_path)!r})
        from tpsn_jax.sim import _quiet_mjx
        assert _quiet_mjx.install("noisy_pkg.mod")
        assert not _quiet_mjx.install("noisy_pkg.mod")  # once
        warnings.simplefilter("always")
        from noisy_pkg import mod
        print("value", mod.VALUE, type(mod.__loader__).__name__)
    """)
    proc = _run(code)
    assert proc.stdout.splitlines() == ["a real line", "value 42 _QuietLoader"]
    assert "to stderr" in proc.stderr and "a real warning" in proc.stderr


# ---- --rss-report -------------------------------------------------------------------------------

ALLOC = """
import numpy as np

def test_big():
    block = np.ones(400 * 2**20 // 8)  # 400 MB, touched
    assert block.sum() > 0

def test_big_again():
    assert True
"""
SMALL = """
def test_small():
    assert sum(range(10)) == 45
"""


@pytest.mark.parametrize("workers", ["0", "2"])
def test_rss_report_records_each_files_own_peak(tmp_path, workers):
    shutil.copy(ROOT / "tests" / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_a_big.py").write_text(ALLOC)
    (tmp_path / "test_b_small.py").write_text(SMALL)
    (tmp_path / "pytest.ini").write_text("[pytest]\n")
    report = tmp_path / "out" / "rss.json"
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", workers,
         "--dist", "loadfile", f"--rss-report={report}", "test_a_big.py", "test_b_small.py"],
        capture_output=True, text=True, cwd=tmp_path, timeout=200)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "peak resident memory per test file" in proc.stdout
    data = json.loads(report.read_text())
    assert not (tmp_path / "out" / "rss.json.partial.jsonl").exists()  # removed once written
    files = {r["file"]: r for r in data["files"]}
    assert set(files) == {"test_a_big.py", "test_b_small.py"}
    big, small = files["test_a_big.py"], files["test_b_small.py"]
    assert big["tests"] == 2 and small["tests"] == 1
    assert big["peak_mb"] >= big["start_mb"] + 350, big
    assert data["files"][0]["file"] == "test_a_big.py"  # largest first
    if small["peak_is"] == "this file":  # Linux: the high-water mark is reset per file
        assert small["peak_mb"] < big["peak_mb"] - 300, data
    assert data["workers"] == (1 if workers == "0" else len({r["worker"] for r in data["files"]}))


# ---- the CUDA extras ----------------------------------------------------------------------------

def test_cuda_extras_name_one_cuda_major_each_and_cuda_is_the_cuda12_alias():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    assert any(r.startswith("jax[cuda12]") for r in extras["cuda12"]), extras["cuda12"]
    assert any(r.startswith("jax[cuda13]") for r in extras["cuda13"]), extras["cuda13"]
    assert extras["cuda"] == extras["cuda12"]
    # each extra's jax range is the core's
    core = [d for d in tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "dependencies"] if d.startswith("jax>=") or d.startswith("jax ")][0]
    for name in ("cuda12", "cuda13"):
        (req,) = [r for r in extras[name] if r.startswith("jax[")]
        assert req.split("]", 1)[1] == core[len("jax"):], (req, core)
    readme = (ROOT / "README.md").read_text()
    assert '".[sim,cuda12]"' in readme and '".[sim,cuda13]"' in readme
