"""Hit tests and signed distances through the Python API (numpy in, numpy out)."""

import numpy as np
import pytest

import occlude
from conftest import K, look_at, plane_depth, sphere_depth

VOXEL = 0.02
CENTRE = np.array([0.0, 0.0, 0.3])
RADIUS = 0.25


@pytest.fixture(scope="module")
def sphere():
    """A sphere fused from 8 views around it."""
    r = occlude.Reconstruction(voxel_size=VOXEL)
    for a in np.linspace(0.0, 2 * np.pi, 8, endpoint=False):
        eye = CENTRE + 1.0 * np.array([np.sin(a), 0.3, -np.cos(a)])
        pose = look_at(eye, CENTRE)
        r.integrate_depth(sphere_depth(pose, CENTRE, RADIUS), intrinsics=K, world_from_camera=pose)
    r.update_mesh()
    return r


def test_rays_at_a_sphere_hit_its_surface(sphere):
    rng = np.random.default_rng(1)
    # Rays from a ring of origins aimed at random points near the centre.
    n = 2000
    a = rng.uniform(0, 2 * np.pi, n)
    origins = CENTRE + np.stack([0.9 * np.sin(a), 0.27 * np.ones(n), -0.9 * np.cos(a)], axis=1)
    targets = CENTRE + rng.normal(scale=0.08, size=(n, 3))
    dirs = targets - origins  # not normalised: any length is accepted
    out = sphere.raycast(origins, dirs, max_distance=3.0)
    assert set(out) == {"hit", "positions", "normals", "distances", "sectors"}
    hit = out["hit"]
    assert hit.dtype == np.bool_ and hit.shape == (n,)
    assert out["positions"].shape == (n, 3) and out["positions"].dtype == np.float32
    assert hit.mean() > 0.98
    p = out["positions"][hit]
    radial = np.linalg.norm(p - CENTRE, axis=1) - RADIUS
    assert np.median(np.abs(radial)) < 0.25 * VOXEL
    assert np.quantile(np.abs(radial), 0.99) < 1.0 * VOXEL
    # Normals point out of the sphere; distances are along the unit direction.
    outward = (p - CENTRE) / np.linalg.norm(p - CENTRE, axis=1, keepdims=True)
    assert np.median(np.einsum("ij,ij->i", out["normals"][hit], outward)) > 0.99
    unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    np.testing.assert_allclose(origins[hit] + unit[hit] * out["distances"][hit, None], p, atol=1e-4)
    assert set(map(tuple, out["sectors"][hit])) <= set(sphere.sector_keys())


def test_misses_are_nan_and_shared_origin_broadcasts(sphere):
    origin = CENTRE + np.array([0.0, 0.0, -1.0])
    dirs = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    out = sphere.raycast(origin, dirs)
    assert out["hit"].tolist() == [True, False, False]
    # One ray: within a voxel (the accuracy statistics are in the test above).
    assert out["distances"][0] == pytest.approx(1.0 - RADIUS, abs=VOXEL)
    assert np.isnan(out["positions"][1:]).all() and np.isnan(out["distances"][1:]).all()
    # Too short a reach, or a weight threshold above what was observed: no hit.
    assert not sphere.raycast(origin, dirs[:1], max_distance=0.5)["hit"][0]
    assert not sphere.raycast(origin, dirs[:1], min_weight=200.0)["hit"][0]


def test_distances_in_the_band_of_an_oblique_wall(wall):
    depth, pose = wall
    r = occlude.Reconstruction(voxel_size=VOXEL)
    r.integrate_depth(depth, intrinsics=K, world_from_camera=pose)
    rng = np.random.default_rng(3)
    offsets = rng.uniform(-2.0, 2.0, 2000) * VOXEL
    xy = rng.uniform(-0.15, 0.15, (2000, 2))
    points = np.column_stack([xy, 0.3 - offsets])  # free space is towards -z
    out = r.distance(points)
    known = out["known"]
    assert known.mean() > 0.95
    err = np.abs(out["distances"][known] - offsets[known])
    # Seen at ~15 degrees: the projective distance is corrected by the gradient.
    assert np.quantile(err, 0.95) <= 0.25 * VOXEL, np.quantile(err, [0.5, 0.95, 0.99]) / VOXEL
    assert np.median(out["gradients"][known] @ np.array([0.0, 0.0, -1.0])) > 0.999
    # Outside the band and in unobserved space: unknown.
    far = r.distance(np.array([[0.0, 0.0, 0.1], [3.0, 3.0, 3.0]]))
    assert not far["known"].any() and np.isnan(far["distances"]).all()


def test_distances_around_a_sphere(sphere):
    rng = np.random.default_rng(2)
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[np.abs(d[:, 1]) < 0.5]  # the latitudes the views saw
    offsets = rng.uniform(-2.0, 2.0, len(d)) * VOXEL
    points = CENTRE + d * (RADIUS + offsets)[:, None]
    out = sphere.distance(points)
    known = out["known"]
    assert known.mean() > 0.9
    err = np.abs(out["distances"][known] - offsets[known])
    # Eight coarse views bias the fused field itself on a convex surface (projective
    # distances from oblique views; the mesh shows the same 0.5-0.7 voxel bulges at the
    # sphere's extremes), so the tail is looser here than on the wall (measured median
    # 0.11, p95 0.67 voxel). The sim crate's test bounds a denser scan at p95 0.5.
    assert np.median(err) <= 0.25 * VOXEL and np.quantile(err, 0.95) <= 1.0 * VOXEL, np.quantile(
        err, [0.5, 0.95, 0.99]
    ) / VOXEL
    assert np.median(np.einsum("ij,ij->i", out["gradients"][known], d[known])) > 0.99


def test_bad_input_raises_and_empty_map_misses(wall):
    r = occlude.Reconstruction(voxel_size=VOXEL)
    o = np.zeros((2, 3))
    assert not r.raycast(o, np.array([[0.0, 0.0, 1.0]] * 2))["hit"].any()  # empty map
    assert not r.distance(o)["known"].any()
    depth, pose = wall
    r.integrate_depth(depth, intrinsics=K, world_from_camera=pose)
    with pytest.raises(occlude.InvalidQuery) as e:
        r.raycast(o, np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]]))
    assert e.value.index == 1 and "zero" in str(e.value)
    with pytest.raises(occlude.InvalidQuery):
        r.raycast(o, np.array([[np.nan, 0.0, 1.0]] * 2))
    with pytest.raises(occlude.InvalidQuery):
        r.raycast(np.array([[np.inf, 0.0, 0.0]] * 2), np.array([[0.0, 0.0, 1.0]] * 2))
    with pytest.raises(occlude.InvalidQuery):
        r.raycast(o, np.array([[0.0, 0.0, 1.0]] * 2), max_distance=-1.0)
    with pytest.raises(occlude.InvalidQuery):
        r.raycast(o, np.array([[0.0, 0.0, 1.0]] * 2), min_weight=float("nan"))
    with pytest.raises(occlude.InvalidQuery) as e:
        r.distance(np.array([[0.0, 0.0, 0.0], [0.0, np.nan, 0.0]]))
    assert e.value.index == 1
    assert isinstance(e.value, occlude.OccludeError)
    with pytest.raises(occlude.BufferSizeError):
        r.raycast(np.zeros((3, 3)), np.ones((2, 3)))
    with pytest.raises(occlude.BufferSizeError):
        r.distance(np.zeros((4, 2)))
    # The wall is hit where it is: z = 0.3.
    hit = r.raycast(pose[:3, 3], pose[:3, 2][None, :])
    assert hit["hit"][0] and hit["positions"][0, 2] == pytest.approx(0.3, abs=0.25 * VOXEL)
    n = np.array([0.0, 0.0, 1.0])
    assert plane_depth(pose, n, 0.3).max() > 0  # the fixture's wall is in view
