"""Regenerates the shipped demo scene ``assets/demo_scene.npz`` (deterministic).

Run from the repository root: ``python benchmarks/make_demo_data.py``.
"""

import os

import numpy as np

from tpsn_jax import datasets as synthetic


def demo_scene():
    source = synthetic.rope_on_table(seed=0)
    target, index, truth = synthetic.perturbed_copy(source, warp_seed=1, outlier_frac=0.05,
                                                    missing_frac=0.05, seed=0)
    return dict(source=source, target=target, target_index=index, truth=truth)


if __name__ == "__main__":
    out = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets",
                       "demo_scene.npz")
    np.savez(out, **demo_scene())
    print("wrote", out)
