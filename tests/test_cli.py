import os

import numpy as np

from tpsn_jax import cli


def test_demo_runs_on_the_shipped_data_and_writes_a_png(tmp_path, capsys):
    out = tmp_path / "demo.png"
    assert cli.main(["demo", "--out", str(out), "--n-iter", "8", "--repeat", "1"]) == 0
    text = capsys.readouterr().out
    assert "RMSE to the true warp" in text
    assert out.stat().st_size > 10_000


def test_shipped_demo_data_is_reproducible():
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "make_demo_data", os.path.join(os.path.dirname(__file__), "..", "benchmarks",
                                       "make_demo_data.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    fresh = module.demo_scene()
    shipped = np.load(cli.default_demo_path())
    for key, value in fresh.items():
        np.testing.assert_array_equal(shipped[key], value)


# ---- register / warp / toy2d ------------------------------------------------------------------
import pathlib
import subprocess
import sys

import pytest

import tpsn_jax as tj
from tpsn_jax import clouds

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _cli(*args, cwd):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "tpsn_jax.cli", *map(str, args)], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=200)


def test_register_then_warp_end_to_end_on_the_shipped_samples(tmp_path):
    src, tgt, path = (cli.sample_path(n) for n in
                      ("sample_source.ply", "sample_target.obj", "sample_path.xyz"))
    run = _cli("register", src, tgt, "--out", "warp.npz", "--plot", "warp.png", "--n-iter", "10",
               cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    assert "auto: 42 source -> 42 target points" in run.stdout
    assert (tmp_path / "warp.png").stat().st_size > 10_000
    run = _cli("warp", "warp.npz", path, "--out", "path_warped.xyz", cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    reg = tj.Registration.load(tmp_path / "warp.npz")
    pts = clouds.load_cloud(path).points.astype(np.float32)
    got = clouds.load_cloud(tmp_path / "path_warped.xyz").points
    np.testing.assert_allclose(got, np.asarray(reg.transform(pts)), rtol=1e-6, atol=1e-7)
    # the warp matches the known deformation of the sample mesh
    x = clouds.load_cloud(src).points.astype(np.float32)
    y = clouds.load_cloud(tgt).points
    assert np.sqrt(np.mean(np.sum((np.asarray(reg.transform(x)) - y) ** 2, axis=1))) < 0.01


@pytest.mark.parametrize("args, text", [
    (("register", "missing.ply", "missing.obj"), "no such file: missing.ply"),
    (("warp", "missing.npz", "p.xyz", "--out", "o.xyz"), "no such file: missing.npz"),
])
def test_bad_input_exits_2_with_one_line_and_no_traceback(tmp_path, args, text):
    run = _cli(*args, cwd=tmp_path)
    assert run.returncode == 2
    assert "Traceback" not in run.stderr
    lines = [ln for ln in run.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and text in lines[0] and lines[0].startswith("tpsn-jax ")


def test_user_errors_in_process(tmp_path, capsys):
    src, path = cli.sample_path("sample_source.ply"), cli.sample_path("sample_path.xyz")
    assert cli.main(["register", src, path, "--method", "tps", "--out", str(tmp_path / "w.npz")]) == 2
    assert "needs corresponding points: 42 source vs 12 target" in capsys.readouterr().err
    assert cli.main(["warp", path, path, "--out", str(tmp_path / "o.xyz")]) == 2
    assert "is not a saved tpsn_jax Registration" in capsys.readouterr().err
    (tmp_path / "bad.xyz").write_text("1 2\n3 4 5\n")
    assert cli.main(["register", str(tmp_path / "bad.xyz"), src]) == 2
    assert "error:" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        cli.main(["register", src, src, "--method", "cpd"])
    assert info.value.code == 2
    for command in ("register", "warp", "toy2d", "demo", "insertion"):
        with pytest.raises(SystemExit) as info:
            cli.main([command, "--help"])
        assert info.value.code == 0
    assert "usage: tpsn-jax" in capsys.readouterr().out


def test_toy2d_prints_corner_errors_and_writes_the_figure(tmp_path, capsys):
    out = tmp_path / "toy.png"
    assert cli.main(["toy2d", "--scene", "vase", "--n-iter", "4", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "vase           TPS-RPM   corner error" in text and "TPSN-RPM" in text
    assert out.stat().st_size > 20_000


@pytest.mark.parametrize("argv", [
    ["demo", "--repeat", "0"], ["demo", "--n-iter", "-3"], ["demo", "--repeat", "2.5"],
    ["register", "a.ply", "b.ply", "--voxel", "nan"], ["register", "a.ply", "b.ply", "--voxel", "-1"],
    ["register", "a.ply", "b.ply", "--n-points", "0"], ["register", "a.ply", "b.ply", "--method", "cpd"],
    ["toy2d", "--n-iter", "0"], ["insertion", "--chunk", "-1"], ["register", "a.ply"],
    ["bogus-command"],
])
def test_bad_option_values_are_one_line_and_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "usage:" not in err and lines[0].startswith("tpsn-jax"), err
    assert "error:" in lines[0]
