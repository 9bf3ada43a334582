"""Batch sharding across devices: several CPU devices emulated in a fresh process."""

import json
import os
import pathlib
import subprocess
import sys

import pytest

SCRIPT = pathlib.Path(__file__).parent / "scripts" / "sharded_check.py"


def _run(*flags, n_devices=4, timeout=600):
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") +
                          f" --xla_force_host_platform_device_count={n_devices}").strip())
    proc = subprocess.run([sys.executable, str(SCRIPT), *flags], env=env, capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("CHECKS ")][-1]
    return json.loads(line[len("CHECKS "):])


@pytest.fixture(scope="module")
def checks():
    return _run()


def test_the_batch_is_split_over_four_devices(checks):
    assert checks["n_devices"] == 4
    assert checks["shard_rows"] == [2, 2, 2, 2]          # 8 registrations, 2 per device
    assert checks["shard_devices"] == [0, 1, 2, 3]
    assert checks["shard_index_starts"] == [0, 2, 4, 6]  # contiguous shards of the batch


def test_sharded_equals_unsharded(checks):
    assert checks["x64_max_abs"] < 1e-12                 # the same computation per row
    assert checks["equal_max_abs"] < 1e-4                # float32: rounding of the annealing only
    assert checks["odd_shape"] == [6, 24, 3]             # padded to 8, sliced back to 6
    assert checks["odd_max_abs"] < 1e-4
    assert checks["register_sources_max_abs"] < 1e-4     # register(batch="sources", mesh=...)
    assert checks["sources_max_abs"] < 1e-4              # masked tps-rpm-bij sources, mesh=...
    assert checks["product_max_abs"] < 1e-4              # batch="product", mesh=...
    assert checks["product_shape"] == [6, 5, 6]          # (sources, targets, cost terms)


def test_bad_batches_and_meshes_are_rejected(checks):
    batch, devices, axes = checks["errors"]
    assert "disagree on the batch size" in batch
    assert "devices must be in [1, 4]" in devices
    assert "in_axes entries must be 0 or None" in axes


@pytest.mark.slow
def test_sharded_insertion_episodes_equal_unsharded():
    out = _run("--sim")
    # registration and IK are the same program on every device: equal to rounding
    assert out["sim_ik_max_abs"] < 1e-6
    assert out["sim_success"][0] == out["sim_success"][1]
    # the physics is not bitwise batch-size invariant (contact in float32 amplifies rounding: the
    # unsharded run with one more episode in its batch moves the needle by sim_batch_jitter,
    # 0.5 mm when measured); sharding pads the batch, so it gets the same kind of difference.
    # 5 mm is far below the centimetre hole margins that decide success.
    assert out["sim_max_abs"] < 5e-3, (out["sim_max_abs"], out["sim_batch_jitter"])
