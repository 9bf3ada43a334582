"""Experiment reproductions (slow; run with ``pytest -m slow``)."""

import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_fig2_tpsn_rpm_trades_bending_energy_for_normals_as_recorded():
    """The measured Fig. 2 result (benchmarks/RESULTS.md): the protocol's TPSN-RPM (lowest own
    energy) bends less than TPS-RPM, and with beta_final = 0.1 its normals are better; the two
    do not hold at one setting (bending energy rises with beta)."""
    import fig2_toys
    from tpsn_jax._src import toys

    tps_grid, tpsn_grid = fig2_toys.grids(quick=True)
    for name, (src, tgt) in toys.fig2_scenes().items():
        best, _ = fig2_toys.run_method("TPS-RPM", src, tgt, tps_grid)
        tps_metrics = fig2_toys.metrics(fig2_toys.register("TPS-RPM", src, tgt, best)[0].warp, src,
                                        tgt)
        best, _ = fig2_toys.run_method("TPSN-RPM", src, tgt, tpsn_grid)
        protocol = fig2_toys.metrics(fig2_toys.register("TPSN-RPM", src, tgt, best)[0].warp,
                                     src, tgt)
        grid = fig2_toys.fixed_beta_grid(tpsn_grid, fig2_toys.FIXED_BETA)
        best, _ = fig2_toys.run_method("TPSN-RPM", src, tgt, grid)
        normals = fig2_toys.metrics(fig2_toys.register("TPSN-RPM", src, tgt, best)[0].warp,
                                    src, tgt)
        assert protocol["bending_energy_integral"] < tps_metrics["bending_energy_integral"], name
        assert normals["normal_angle_error_deg"] < tps_metrics["normal_angle_error_deg"], name
