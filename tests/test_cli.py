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
