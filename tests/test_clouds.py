"""Point-cloud I/O and preprocessing against independent NumPy / SciPy references."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

import tpsn_jax as tj
from tpsn_jax import clouds
from tpsn_jax.cli import sample_path


@pytest.mark.parametrize("suffix", [".npy", ".npz", ".xyz", ".txt"])
@pytest.mark.parametrize("with_normals", [False, True])
def test_save_and_load_round_trip(tmp_path, suffix, with_normals):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(17, 3))
    nrm = rng.normal(size=(17, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    path = tmp_path / f"cloud{suffix}"
    clouds.save_cloud(path, pts, nrm if with_normals else None)
    got = clouds.load_cloud(path)
    assert isinstance(got, tj.Cloud) and np.asarray(got.mask).all()
    np.testing.assert_allclose(got.points, pts, rtol=1e-8, atol=1e-8)
    if with_normals:
        np.testing.assert_allclose(got.normals, nrm, rtol=1e-7, atol=1e-7)
    else:
        assert got.normals is None


def test_ply_point_cloud_round_trip(tmp_path):
    pts = np.random.default_rng(1).uniform(size=(9, 3))
    clouds.save_cloud(tmp_path / "c.ply", pts)
    got = clouds.load_cloud(tmp_path / "c.ply")
    np.testing.assert_allclose(got.points, pts, atol=1e-6)


def test_shipped_meshes_load_with_vertex_normals():
    src = clouds.load_cloud(sample_path("sample_source.ply"))
    tgt = clouds.load_cloud(sample_path("sample_target.obj"))
    assert src.points.shape == tgt.points.shape == (42, 3)
    # the source is a sphere: vertex normals are radial
    radial = src.points - src.points.mean(axis=0)
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    assert np.min(np.sum(radial * src.normals, axis=1)) > 0.95


@pytest.mark.parametrize("suffix", [".stl", ".off", ".obj", ".ply"])
def test_mesh_formats_sample_points_on_the_surface_with_outward_normals(tmp_path, suffix):
    box = trimesh.creation.box(extents=(0.2, 0.4, 0.6))
    path = tmp_path / f"box{suffix}"
    box.export(path)
    cloud = clouds.load_cloud(path, n_points=300, seed=3)
    assert cloud.points.shape == cloud.normals.shape == (300, 3)
    half = np.array([0.1, 0.2, 0.3])
    scaled = np.abs(cloud.points) / half  # on the surface: the largest scaled coordinate is 1
    np.testing.assert_allclose(scaled.max(axis=1), 1.0, atol=1e-6)
    face_axis = np.argmax(scaled, axis=1)
    expected = np.zeros((300, 3))
    expected[np.arange(300), face_axis] = np.sign(cloud.points[np.arange(300), face_axis])
    np.testing.assert_allclose(cloud.normals, expected, atol=1e-6)
    again = clouds.load_cloud(path, n_points=300, seed=3)
    np.testing.assert_array_equal(again.points, cloud.points)


def test_voxel_downsample_matches_a_dictionary_reference():
    rng = np.random.default_rng(2)
    pts = rng.uniform(0.0, 1.0, size=(500, 3))
    nrm = np.tile([0.0, 0.0, 1.0], (500, 1)) + 0.1 * rng.normal(size=(500, 3))
    size = 0.25
    groups = {}
    for i, p in enumerate(pts):
        groups.setdefault(tuple(np.floor((p - pts.min(axis=0)) / size).astype(int)), []).append(i)
    ref = {k: pts[v].mean(axis=0) for k, v in groups.items()}
    got = clouds.voxel_downsample(pts, size, normals=nrm)
    assert len(got.points) == len(ref)
    for p, n in zip(got.points, got.normals):
        key = tuple(np.floor((p - pts.min(axis=0)) / size).astype(int))
        np.testing.assert_allclose(p, ref[key], atol=1e-12)
        mean_n = nrm[groups[key]].sum(axis=0)
        np.testing.assert_allclose(n, mean_n / np.linalg.norm(mean_n), atol=1e-12)
    assert clouds.voxel_downsample(pts, 10.0).shape == (1, 3)


def test_pca_normals_on_a_sphere_point_away_from_the_centroid():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    pts = clouds.sample_surface(mesh, 600, seed=0).points
    est = clouds.estimate_normals(pts, radius=0.03)
    radial = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    cos = np.sum(est.normals * radial, axis=1)
    assert np.min(cos) > 0.9 and np.mean(cos) > 0.99
    assert not est.ambiguous.any()
    np.testing.assert_allclose(np.linalg.norm(est.normals, axis=1), 1.0, atol=1e-12)


def test_pca_normals_of_a_table_face_the_viewpoint_and_flag_ambiguity():
    rng = np.random.default_rng(4)
    table = np.concatenate([rng.uniform(0, 0.5, size=(200, 2)), np.full((200, 1), 0.7)], axis=1)
    est = clouds.estimate_normals(table, 0.08, orient="viewpoint", viewpoint=[0.25, 0.25, 1.5])
    np.testing.assert_allclose(est.normals, np.tile([0.0, 0.0, 1.0], (200, 1)), atol=1e-9)
    assert not est.ambiguous.any()
    below = clouds.estimate_normals(table, 0.08, orient="viewpoint", viewpoint=[0.25, 0.25, 0.0])
    np.testing.assert_allclose(below.normals[:, 2], -1.0, atol=1e-9)
    # seen edge-on the sign is not decided by the viewpoint rule
    edge = clouds.estimate_normals(table, 0.08, orient="viewpoint", viewpoint=[50.0, 0.25, 0.7])
    assert edge.ambiguous.all()
    assert clouds.estimate_normals(table, 0.08, orient=None).ambiguous.all()
    lonely = clouds.estimate_normals(np.array([[0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]]), 0.1)
    assert lonely.ambiguous.all()  # too few neighbours for a plane


def test_normal_sites_match_a_kd_tree():
    rng = np.random.default_rng(5)
    table = rng.uniform(0, 1, size=(400, 3))
    obj = rng.uniform(0.4, 0.6, size=(30, 3))
    got = clouds.select_normal_sites(table, obj, radius=0.05)
    ref = cKDTree(obj).query(table)[0] <= 0.05
    np.testing.assert_array_equal(got, ref)


def test_padding_to_buckets():
    rng = np.random.default_rng(6)
    cl = [rng.normal(size=(n, 3)) for n in (5, 17, 30)]
    pad = clouds.pad_clouds(cl)
    assert pad.points.shape == (3, 32, 3) and pad.points.dtype == np.float32
    np.testing.assert_array_equal(pad.sizes, [5, 17, 30])
    for c, p, m in zip(cl, pad.points, pad.mask):
        np.testing.assert_allclose(p[m], c, rtol=1e-6)
        assert m.sum() == len(c) and np.all(np.isfinite(p))
    assert clouds.bucket_size(100) == 128 and clouds.bucket_size(3) == 8
    assert clouds.bucket_size(40, buckets=[32, 64, 256]) == 64
    assert clouds.pad_clouds(cl, size=40).points.shape == (3, 40, 3)


@pytest.mark.parametrize("call, exc, text", [
    (lambda: clouds.load_cloud("does/not/exist.ply"), FileNotFoundError, "no such file"),
    (lambda: clouds.voxel_downsample(np.zeros((3, 3)), 0.0), ValueError, "voxel_size"),
    (lambda: clouds.voxel_downsample(np.zeros((3, 4)), 1.0), ValueError, "points"),
    (lambda: clouds.estimate_normals(np.zeros((5, 3)), -1.0), ValueError, "radius"),
    (lambda: clouds.estimate_normals(np.zeros((5, 3)), 1.0, orient="up"), ValueError, "orient"),
    (lambda: clouds.estimate_normals(np.zeros((5, 3)), 1.0, orient="viewpoint"), ValueError,
     "viewpoint"),
    (lambda: clouds.select_normal_sites(np.zeros((5, 3)), np.zeros((4, 2))), ValueError, "near"),
    (lambda: clouds.pad_clouds([]), ValueError, "clouds"),
    (lambda: clouds.pad_clouds([np.zeros((5, 3)), np.zeros((4, 2))]), ValueError, "clouds[1]"),
    (lambda: clouds.pad_clouds([np.zeros((50, 3))], size=10), ValueError, "size"),
    (lambda: clouds.bucket_size(70, buckets=[32, 64]), ValueError, "largest bucket"),
    (lambda: clouds.save_cloud("x.abc", np.zeros((3, 3))), ValueError, "format"),
    (lambda: clouds.pad_clouds([np.full((3, 3), np.nan)]), ValueError, "NaN"),
])
def test_bad_input_names_the_argument(call, exc, text):
    with pytest.raises(exc, match=None) as info:
        call()
    assert text in str(info.value)


def test_unknown_suffix_and_garbage_text(tmp_path):
    (tmp_path / "a.foo").write_text("1 2 3")
    with pytest.raises(ValueError, match="unknown point-cloud format"):
        clouds.load_cloud(tmp_path / "a.foo")
    (tmp_path / "b.xyz").write_text("1 2 three\n")
    with pytest.raises(ValueError, match="not a table of numbers"):
        clouds.load_cloud(tmp_path / "b.xyz")


def test_inputs_are_not_mutated():
    pts = np.random.default_rng(7).uniform(size=(40, 3))
    keep = pts.copy()
    clouds.voxel_downsample(pts, 0.2)
    clouds.estimate_normals(pts, 0.3)
    clouds.pad_clouds([pts])
    np.testing.assert_array_equal(pts, keep)
