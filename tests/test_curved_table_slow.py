"""The full curved-table run (slow; ``pytest -m slow tests/test_curved_table_slow.py``).

Re-runs ``benchmarks/curved_table.py`` on the full protocol and checks that
the regenerated summary agrees with the committed one
(``benchmarks/results/curved_table/summary.json``): angles within 0.5 deg,
rates within 5 percentage points, grid counts within one setting.  Timings
are not compared.
"""

import json
import os
import pathlib
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))


def _close(got, want, path=""):
    if isinstance(want, dict):
        for k, v in want.items():
            if k in ("register_single_ms", "register_batched_ms", "physics_s", "mean_s", "std_s",
                     "compile_s", "prepare_s", "wall_s", "machine"):
                continue
            _close(got[k], v, f"{path}/{k}")
    elif isinstance(want, list):
        assert len(got) == len(want), path
        for i, (g, w) in enumerate(zip(got, want)):
            _close(g, w, f"{path}[{i}]")
    elif isinstance(want, bool) or isinstance(want, str):
        if path.endswith(("perpendicular", "vertical")) and "/settings" in path:
            return  # a single setting may sit on the 3-degree line
        assert got == want, path
    elif isinstance(want, (int, float)):
        if want != want:  # nan
            assert got != got, path
            return
        key = path.rsplit("/", 1)[-1]
        if key.endswith("_deg"):
            tol = 0.5
        elif key in ("perpendicular", "vertical"):
            tol = 1
        elif key.endswith(("_cm",)):
            tol = 0.3
        elif key.endswith(("_mm",)):
            tol = 0.5
        elif isinstance(want, float) and 0.0 <= want <= 1.0:
            tol = 0.05
        else:
            tol = max(1e-6, 0.02 * abs(want))
        assert abs(got - want) <= tol, f"{path}: {got} vs {want}"


@pytest.mark.slow
@pytest.mark.timeout(7200)
def test_full_run_reproduces_the_committed_results(tmp_path):
    import curved_table as bench

    committed = ROOT / "benchmarks" / "results" / "curved_table" / "summary.json"
    from tpsn_jax.sim import methods

    want = methods.canonical_names(json.loads(committed.read_text()))  # written with old names
    assert bench.main(["--out", str(tmp_path)]) == 0
    got = json.loads((tmp_path / "summary.json").read_text())
    _close(got, want)
    assert np.all([os.path.getsize(tmp_path / f) > 0 for f in
                   ("fig6_approach.png", "success_vs_amplitude.png", "curved_table.md")])
