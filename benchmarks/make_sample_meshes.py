"""Writes the small sample files the ``tpsn-jax register`` / ``warp`` commands ship with.

``assets/sample_source.ply``: a low-poly sphere (42 vertices, radius 8 cm) on a
metre-scale table position; ``assets/sample_target.obj``: the same mesh
stretched, bent and moved (a known smooth warp); ``assets/sample_path.xyz``: a
gripper path above the source.  Deterministic; run from the repository root.
"""

import os

import numpy as np
import trimesh

HERE = os.path.dirname(os.path.abspath(__file__))
ASSETS = os.path.join(HERE, "..", "assets")


def sample_meshes():
    """The source mesh, the target mesh and the path (float64 arrays / trimesh meshes)."""
    src = trimesh.creation.icosphere(subdivisions=1, radius=0.08)
    src.apply_translation([0.6, 0.0, 0.1])
    v = np.asarray(src.vertices)
    c = v.mean(axis=0)
    q = v - c
    warped = c + q * [1.25, 0.9, 1.0] + [0.04, -0.02, 0.0]
    warped[:, 2] += 0.6 * q[:, 0] ** 2
    tgt = trimesh.Trimesh(warped, np.asarray(src.faces), process=False)
    t = np.linspace(0.0, 1.0, 12)
    path = np.stack([0.5 + 0.2 * t, 0.03 * np.sin(np.pi * t), 0.2 + 0.0 * t], axis=1)
    return src, tgt, path


if __name__ == "__main__":
    src, tgt, path = sample_meshes()
    src.export(os.path.join(ASSETS, "sample_source.ply"), encoding="ascii")
    tgt.export(os.path.join(ASSETS, "sample_target.obj"))
    np.savetxt(os.path.join(ASSETS, "sample_path.xyz"), path, fmt="%.6f")
