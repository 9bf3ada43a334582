"""The insertion grid search end to end through the CLI, at toy size."""

import json

import numpy as np
import pytest

from tpsn_jax import cli
from tpsn_jax.sim import experiment

pytestmark = pytest.mark.timeout(900)


def test_toy_grid_runs_through_the_cli_and_tables_come_from_the_records(tmp_path, capsys,
                                                                        monkeypatch):
    monkeypatch.setenv("TPSN_JAX_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "insertion"
    assert cli.main(["insertion", "--toy", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Protocol: per-offset" in printed and "Protocol: held-out" in printed
    for name in ("episodes.json", "table1_per-offset.json", "table1_per-offset.md",
                 "table1_held-out.json", "table1_held-out.md", "fig5.png",
                 "chosen_hyperparameters.json", "grid_summary.md"):
        assert (out / name).stat().st_size > 0
    assert not list(out.glob("*.tmp*"))  # outputs are written atomically
    assert any((tmp_path / "cache").iterdir())  # the CLI's persistent compilation cache
    records = json.loads((out / "episodes.json").read_text())
    episodes = [r for r in records["records"] if "success" in r]
    assert len(episodes) == 2 * 2 * 2  # 2 methods x 2 settings x 2 offsets (x 1 seed)
    recomputed = experiment.tables_from_records(str(out / "episodes.json"))
    for protocol in ("per-offset", "held-out"):
        written = json.loads((out / f"table1_{protocol}.json").read_text())
        assert written["protocol"] == protocol and written["machine"]
        assert written["offsets_cm"] == [0.0, 10.0]
        assert set(written["methods"]) == {"tps-rpm", "tpsn-rpm"}
        for name, entry in written["methods"].items():
            again = recomputed[protocol]["methods"][name]
            assert entry["success_rate"] == again["success_rate"]
            assert entry["success_by_offset"] == again["success_by_offset"]
            assert entry["registration_time_s"]["mean"] > 0
    # the per-offset protocol is, by construction, never below the held-out one here
    # (a single seed: the held-out protocol scores its tuning episodes)
    for name in ("tps-rpm", "tpsn-rpm"):
        per = json.loads((out / "table1_per-offset.json").read_text())["methods"][name]
        held = json.loads((out / "table1_held-out.json").read_text())["methods"][name]
        assert per["success_rate"] >= held["success_rate"]
    # an independent count straight from the records
    tps = [r for r in episodes if r["method"] == "tps-rpm"]
    best = max(np.mean([r["success"] for r in tps if r["setting"] == s]) for s in (0, 1))
    held = json.loads((out / "table1_held-out.json").read_text())["methods"]["tps-rpm"]
    assert held["success_rate"] == pytest.approx(best)


def test_an_explicit_chunk_splits_the_episodes_without_changing_them():
    """``chunk`` smaller than a method's 4 toy episodes (3 + 1, the last chunk padded) gives the
    default run's outcomes; a chunk that is no positive integer is refused up front."""
    kw = dict(methods=["tps-rpm"], backend="mujoco")
    whole = experiment.run_grid("toy", **kw)
    split = experiment.run_grid("toy", chunk=3, **kw)
    key = ("setting", "offset", "seed", "success", "reason")
    outcomes = [[tuple(r[k] for k in key) for r in run["records"] if "success" in r]
                for run in (whole, split)]
    assert len(outcomes[0]) == 4 and outcomes[0] == outcomes[1]
    depth = [[r["depth"] for r in run["records"] if "success" in r] for run in (whole, split)]
    np.testing.assert_allclose(depth[0], depth[1], atol=1e-4)
    with pytest.raises(ValueError, match="chunk"):
        experiment.run_grid("toy", chunk=0, **kw)
    for bad in (2.5, True):
        with pytest.raises(TypeError, match="chunk"):
            experiment.run_grid("toy", chunk=bad, **kw)
