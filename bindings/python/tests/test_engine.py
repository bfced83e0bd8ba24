"""occlude.Engine: queued input, tick, mesh events, residency, save/load, errors, defaults."""

import ast
import importlib.util
import math
import pathlib
import subprocess
import sys
import threading

import numpy as np
import pytest

import occlude
from conftest import H, K, W, look_at, plane_depth, sphere_depth

DATA = pathlib.Path(__file__).resolve().parents[3].parent / "shared" / "data" / "7scenes-redkitchen"

VOXEL = 0.02
WALL_Z = 0.3
NZ = np.array([0.0, 0.0, 1.0])


def wall_pose(dx=0.0):
    return look_at((0.2 + dx, -0.1, -0.9), (dx, 0.0, WALL_Z))


def fused(**kwargs):
    """An engine that has fused and meshed one view of the wall z = 0.3."""
    e = occlude.Engine(**kwargs)
    pose = wall_pose()
    e.submit_depth(plane_depth(pose, NZ, WALL_Z), intrinsics=K, world_from_camera=pose)
    e.tick()
    return e


def snapshot(e):
    v, f, n = e.merged_mesh()
    return (v.tobytes(), f.tobytes(), n.tobytes(), e.content_digest(), e.memory(), e.queued, e.meshed_sectors())


def keys_of(events):
    return [ev.key for ev in events]


# --- defaults and config -------------------------------------------------------------


def stub_kwonly_defaults(func):
    stub = pathlib.Path(importlib.util.find_spec("occlude").origin).parent / "__init__.pyi"
    tree = ast.parse(stub.read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Engine")
    fn = next(n for n in cls.body if isinstance(n, ast.FunctionDef) and n.name == func)
    return {a.arg: ast.literal_eval(d) for a, d in zip(fn.args.kwonlyargs, fn.args.kw_defaults)}


def same(a, b):
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        return isinstance(b, (int, float)) and not isinstance(b, bool) and a == pytest.approx(b, rel=1e-6)
    return a == b and type(a) is type(b)


def test_defaults_mirror_rust():
    rust = occlude.Engine.defaults()  # built from EngineConfig::default() in Rust
    # The constructor's defaults (the pyo3 signature) produce exactly the Rust config.
    actual = occlude.Engine().config()
    assert actual.keys() == rust.keys()
    for k, v in rust.items():
        assert same(v, actual[k]), (k, v, actual[k])
    # The stub documents the same defaults.
    stubbed = stub_kwonly_defaults("__init__")
    assert stubbed.keys() == rust.keys()
    for k, v in rust.items():
        assert same(v, stubbed[k]), (k, v, stubbed[k])
    # Spot checks against the documented Rust values (EngineConfig docs).
    assert rust["ram_budget_mb"] == 1024.0 and rust["gpu_budget_mb"] == 1024.0 and rust["ram_cache_mb"] == 64.0
    assert rust["back_pressure"] == "coalesce_per_camera" and rust["queue_limit"] == 2
    assert rust["active_range"] == 8.0 and rust["lod"] is False and rust["backend"] == "cpu"


# Every field of the Rust EngineConfig (serde names; a prefix covers a nested struct or
# enum) and the keyword(s) that set it. A field added in Rust fails this test until the
# binding gets a keyword for it.
RUST_FIELDS = {
    "map.voxel_size_m": "voxel_size", "map.sector_bricks": "sector_bricks",
    "fusion.truncation_voxels": "truncation_voxels", "fusion.max_weight": "max_weight",
    "fusion.min_weight_for_mesh": "min_weight_for_mesh", "fusion.max_depth_m": "max_depth",
    "fusion.min_depth_m": "min_depth", "fusion.weighting": "depth_weighting",
    "fusion.allocation_stride_px": "allocation_stride", "fusion.carve_weight": "carve_weight",
    "fusion.dynamic": "dynamic", "back_pressure": ("back_pressure", "queue_limit"),
    "active_range_m": "active_range", "range_hysteresis_m": "range_hysteresis", "near_range_m": "near_range",
    "ram_budget_bytes": "ram_budget_mb", "gpu_budget_bytes": "gpu_budget_mb", "ram_cache_bytes": "ram_cache_mb",
    "lod": ("lod", "lod_distances", "lod_leave_factor"), "store_path": "store_path",
    "max_residency_moves_per_tick": "max_residency_moves_per_tick", "cost_ewma_alpha": "cost_ewma_alpha",
    "initial_mesh_ms_per_brick": "initial_mesh_ms_per_brick", "cost_model_learning": "cost_model_learning",
    "budget_margin": "budget_margin", "slice_fusion": "slice_fusion", "fusion_share": "fusion_share",
    "fail_over_to_cpu": "fail_over_to_cpu", "gpu_mirror_every_ticks": "gpu_mirror_every_ticks",
}
# Rust fields deliberately not in the Python API yet, each with its reason (the test still
# fails on any other field that lacks a keyword).
RUST_ONLY = {
    "colliders": "collision meshes (issue 18) reach Rust mesh events only; Python has no collider arrays yet",
    "fusion.normal_band_min_cos": "the grazing-angle band (issue 15) is opt-in and Rust-only while it costs accuracy",
}


def leaves(d, prefix=""):
    for k, v in d.items():
        path = f"{prefix}{k}"
        if isinstance(v, dict) and path not in RUST_FIELDS:
            yield from leaves(v, path + ".")
        else:
            yield path, v


def test_every_rust_config_field_has_a_keyword_with_the_rust_default():
    rust = dict(leaves(occlude.Engine._rust_default_config()))
    uncovered = [p for p in rust if p not in RUST_ONLY and not any(p == k or p.startswith(k + ".") for k in RUST_FIELDS)]
    assert not uncovered, f"Rust EngineConfig fields without a Python keyword: {uncovered}"
    d = occlude.Engine.defaults()
    covered = set()
    for v in RUST_FIELDS.values():
        covered |= {v} if isinstance(v, str) else set(v)
    # Python-only keywords: backend choice and the pose-convention check.
    assert covered | {"backend", "adapter", "forbid_cpu_adapter", "pose_check"} == set(d)
    # Scalar fields carry the Rust default (budgets converted from bytes to MiB).
    for path, value in rust.items():
        kw = RUST_FIELDS.get(path)
        if not isinstance(kw, str) or value is None or isinstance(value, (dict, str)):
            continue
        expected = value / 2**20 if path.endswith("_bytes") else value
        assert same(d[kw], expected) or d[kw] == pytest.approx(expected, rel=1e-6), (path, value, d[kw])
    assert rust["fusion.weighting"] == "Constant" and d["depth_weighting"] is False
    assert rust["back_pressure"] == {"CoalescePerCamera": {"per_camera": d["queue_limit"]}}
    assert rust["lod"] is None and d["lod"] is False and rust["store_path"] is None


def test_load_defaults_match_constructor():
    init, load = stub_kwonly_defaults("__init__"), stub_kwonly_defaults("load")
    assert init.keys() == load.keys()
    map_fusion = {"voxel_size", "sector_bricks", "truncation_voxels", "max_weight", "min_weight_for_mesh",
                  "max_depth", "min_depth", "depth_weighting", "allocation_stride", "carve_weight", "dynamic"}
    for k in init:
        assert load[k] is None if k in map_fusion else same(init[k], load[k]), k


def test_config_is_keyword_only_and_applied(tmp_path):
    with pytest.raises(TypeError):
        occlude.Engine(0.02)  # type: ignore[misc]
    e = occlude.Engine(voxel_size=0.04, back_pressure="drop_oldest", queue_limit=5, ram_budget_mb=256,
                       ram_cache_mb=16, lod=True, lod_distances=(2.0, 4.0), store_path=tmp_path / "s.redb")
    c = e.config()
    assert c["voxel_size"] == pytest.approx(0.04) and e.voxel_size == pytest.approx(0.04)
    assert (c["back_pressure"], c["queue_limit"]) == ("drop_oldest", 5)
    assert c["ram_budget_mb"] == 256.0 and c["ram_cache_mb"] == 16.0
    assert c["lod"] is True and c["lod_distances"] == (2.0, 4.0)
    assert c["store_path"] == str(tmp_path / "s.redb")


def stub_typeddict_keys(name):
    stub = pathlib.Path(importlib.util.find_spec("occlude").origin).parent / "__init__.pyi"
    tree = ast.parse(stub.read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == name)
    return {n.target.id for n in cls.body if isinstance(n, ast.AnnAssign)}


def test_report_dicts_match_stubs(tmp_path):
    e = fused()
    r = e.tick()
    assert set(r) == stub_typeddict_keys("TickReport")
    assert set(r["memory"]) == stub_typeddict_keys("EngineMemory") == set(e.memory())
    assert all(set(level) == stub_typeddict_keys("LodStats") for level in r["lod"])
    assert set(e.totals()) == stub_typeddict_keys("EngineTotals")
    assert set(e.save(tmp_path / "m.occlmap")) == stub_typeddict_keys("SaveReport")
    assert set(e.config()) == stub_typeddict_keys("EngineConfig")
    assert set(e.tick_timings()) == stub_typeddict_keys("StageTiming")


@pytest.mark.parametrize(
    "kwargs,match",
    [(dict(voxel_size=0.0), "voxel"), (dict(max_weight=1000.0), "max_weight"), (dict(active_range=4.0), "active_range"),
     (dict(queue_limit=0), "per_camera"), (dict(back_pressure="drop_oldest", queue_limit=0), "capacity"),
     (dict(back_pressure="newest"), "back_pressure"), (dict(ram_budget_mb=-1.0), "ram_budget_mb"),
     (dict(ram_budget_mb=32.0), "ram_cache_bytes"), (dict(budget_margin=0.95), "budget_margin"),
     (dict(lod=True, lod_distances=(5.0, 2.0)), "distances"), (dict(backend="tpu"), "backend"),
     (dict(gpu_budget_mb=math.nan), "gpu_budget_mb")],
)
def test_invalid_config(kwargs, match):
    with pytest.raises(occlude.InvalidConfig, match=match):
        occlude.Engine(**kwargs)


# --- fusion and events ---------------------------------------------------------------


def test_fuses_frames_and_emits_added_events():
    e = occlude.Engine(voxel_size=VOXEL)
    pose = wall_pose()
    e.submit_depth(plane_depth(pose, NZ, WALL_Z), intrinsics=K, world_from_camera=pose)
    assert e.queued == 1
    r = e.tick()
    assert r["tick"] == 1 and e.ticks == 1 and e.queued == 0
    assert r["frames_fused"] == 1 and r["frames_dropped"] == 0 and r["frames_failed"] == 0 and not r["errors"]
    assert r["sectors_meshed"] > 0 and r["triangles_meshed"] > 1000 and r["events"] > 0
    assert r["budget_ms"] == math.inf and r["fuse_ms"] > 0 and r["mesh_ms"] > 0
    assert r["memory"]["resident_sectors"] > 0 and len(r["lod"]) == 3
    events = e.drain_events()
    assert len(events) == r["events"]
    assert len(set(keys_of(events))) == len(events)
    assert sorted(keys_of(events)) == e.meshed_sectors()
    total = 0
    for ev in events:
        assert ev.kind == "added" and ev.version == 1 and ev.lod == 0 and not ev.evicted
        v, f, n = ev.mesh
        assert v is ev.vertices and v.dtype == np.float32 and v.shape[1] == 3 and n.shape == v.shape
        assert f.dtype == np.uint32 and f.shape == (ev.triangles, 3) and ev.triangles > 0 and f.max() < len(v)
        lo, hi = np.array(ev.bounds[0]), np.array(ev.bounds[1])
        # Cells run from voxel centre to voxel centre: the last ones reach half a voxel past the box.
        assert np.all(v >= lo - 1e-5) and np.all(v <= hi + 0.5 * VOXEL + 1e-5)
        assert np.abs(v[:, 2] - WALL_Z).max() < 0.1 * VOXEL  # seen head-on enough: on the plane
        sv, sf, sn = e.sector_mesh(ev.key)
        assert np.array_equal(sv, v) and np.array_equal(sf, f) and np.array_equal(sn, n)
        total += ev.triangles
    v, f, _ = e.merged_mesh()
    assert len(f) == total
    # Each event is handed out once.
    assert e.drain_events() == []
    r = e.tick()
    assert r["frames_fused"] == 0 and r["events"] == 0 and e.drain_events() == []


def test_new_data_gives_updated_events_with_higher_versions():
    e = fused(voxel_size=VOXEL)
    first = {ev.key: ev for ev in e.drain_events()}
    pose = wall_pose(dx=0.05)
    e.submit_depth(plane_depth(pose, NZ, WALL_Z), intrinsics=K, world_from_camera=pose)
    e.tick()
    events = e.drain_events()
    assert events and len(set(keys_of(events))) == len(events)  # one event per sector per tick
    for ev in events:
        if ev.key in first:
            assert ev.kind == "updated" and ev.version == first[ev.key].version + 1
        else:
            assert ev.kind == "added" and ev.version == 1
    assert any(ev.kind == "updated" for ev in events)


def test_eviction_removes_and_restore_adds_back_bit_identically():
    e = fused(voxel_size=VOXEL)
    added = {ev.key: ev for ev in e.drain_events()}
    before = e.merged_mesh()
    digest = e.content_digest()
    # The camera walks away beyond active_range + range_hysteresis (8 + 1 m).
    far = wall_pose()
    far[:3, 3] += (40.0, 0.0, 0.0)
    e.set_camera(0, intrinsics=K, image_size=(W, H), world_from_camera=far)
    r = e.tick()
    assert r["evicted"] == len(added)
    removed = e.drain_events()
    assert sorted(keys_of(removed)) == sorted(added)
    for ev in removed:
        assert ev.kind == "removed" and ev.evicted and ev.mesh is None and ev.triangles == 0
        assert ev.version == added[ev.key].version + 1
    assert e.meshed_sectors() == [] and len(e.merged_mesh()[1]) == 0
    assert e.cold_sectors() == sorted(added)
    assert e.memory()["ram_tier_sectors"] == len(added) and e.content_digest() == digest
    # Back again: restored (bit-exact), then re-meshed as added with a newer version.
    e.set_camera(0, intrinsics=K, image_size=(W, H), world_from_camera=wall_pose())
    e.tick()
    e.tick()
    back = e.drain_events()
    assert sorted(keys_of(back)) == sorted(added) and e.cold_sectors() == []
    by_key = {ev.key: ev for ev in removed}
    for ev in back:
        assert ev.kind == "added" and ev.version == by_key[ev.key].version + 1
    assert e.totals()["restored_verified"] == len(added)
    after = e.merged_mesh()
    assert all(np.array_equal(a, b) for a, b in zip(before, after))


def test_carved_away_surface_gives_removed_events():
    # Small sectors so the old and the new wall lie in different sectors; carving clears
    # the old wall once the camera sees through it to the new one.
    e = occlude.Engine(voxel_size=VOXEL, sector_bricks=2, carve_weight=1.0)
    pose = wall_pose()
    e.submit_depth(plane_depth(pose, NZ, WALL_Z), intrinsics=K, world_from_camera=pose)
    e.tick()
    old = {ev.key for ev in e.drain_events()}
    n_old = len(e.merged_mesh()[0])
    e.submit_depth(plane_depth(pose, NZ, WALL_Z + 0.8), intrinsics=K, world_from_camera=pose)
    e.tick()
    events = e.drain_events()
    removed = [ev for ev in events if ev.kind == "removed"]
    assert removed, [repr(ev) for ev in events]
    for ev in removed:
        assert ev.key in old and not ev.evicted and ev.mesh is None
        assert ev.key not in e.meshed_sectors()
    v, _, _ = e.merged_mesh()
    # The old wall is gone but for a sliver at the image corner the rays graze.
    assert np.sum(np.abs(v[:, 2] - WALL_Z) < 2 * VOXEL) < 0.01 * n_old
    assert np.sum(np.abs(v[:, 2] - (WALL_Z + 0.8)) < 2 * VOXEL) > 0.98 * len(v)


def test_points_are_fused():
    e = occlude.Engine(voxel_size=VOXEL)
    rng = np.random.default_rng(3)
    d = rng.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    centre, radius = np.array([0.0, 0.0, 2.0]), 0.5
    pts = (centre + radius * d[d[:, 2] < 0]).astype(np.float32)  # the half facing the sensor
    e.submit_points(pts, origin=(0.0, 0.0, 0.0), camera_id=7)
    r = e.tick()
    assert r["frames_fused"] == 1
    events = e.drain_events()
    assert events and all(ev.kind == "added" for ev in events)
    v, f, _ = e.merged_mesh()
    assert len(f) > 100
    assert np.median(np.abs(np.linalg.norm(v - centre, axis=1) - radius)) < 0.5 * VOXEL


def test_uint16_depth_with_scale_and_3x3_k():
    e = occlude.Engine(voxel_size=VOXEL)
    pose = wall_pose()
    mm = np.round(plane_depth(pose, NZ, WALL_Z) * 1000.0).astype(np.uint16)
    kmat = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1]])
    e.submit_depth(mm, intrinsics=kmat, world_from_camera=pose, depth_scale=0.001, camera_id=3, timestamp=1.0)
    e.tick()
    v, _, _ = e.merged_mesh()
    assert len(v) > 1000 and np.abs(v[:, 2] - WALL_Z).max() < 0.1 * VOXEL + 5e-4


# --- back-pressure and budgets -------------------------------------------------------


def test_coalesce_per_camera():
    e = occlude.Engine()
    pose = wall_pose()
    depth = plane_depth(pose, NZ, WALL_Z)
    for _ in range(5):
        e.submit_depth(depth, intrinsics=K, world_from_camera=pose, camera_id=0)
    e.submit_depth(depth, intrinsics=K, world_from_camera=pose, camera_id=1)
    assert e.queued == 3  # two per camera
    r = e.tick()
    assert r["frames_dropped"] == 3 and r["frames_fused"] == 3
    assert e.totals()["frames_dropped"] == 3


def test_drop_oldest():
    e = occlude.Engine(back_pressure="drop_oldest", queue_limit=3)
    pose = wall_pose()
    depth = plane_depth(pose, NZ, WALL_Z)
    for cam in range(5):
        e.submit_depth(depth, intrinsics=K, world_from_camera=pose, camera_id=cam)
    assert e.queued == 3
    assert e.tick()["frames_dropped"] == 2


def test_zero_budget_defers_meshing():
    e = occlude.Engine()
    pose = wall_pose()
    e.submit_depth(plane_depth(pose, NZ, WALL_Z), intrinsics=K, world_from_camera=pose)
    r = e.tick(0.0)
    assert r["sectors_meshed"] == 0 and r["events"] == 0 and e.drain_events() == []
    r = e.tick(math.inf)
    assert r["sectors_meshed"] > 0 and r["sectors_deferred"] == 0 and not r["frame_in_progress"]
    assert e.totals()["frames_fused"] == 1 and e.drain_events()
    for bad in (-1.0, math.nan):
        with pytest.raises(occlude.InvalidConfig, match="budget_ms"):
            e.tick(bad)
    t = e.tick_timings()
    assert t["count"] == 2 and t["max"] >= t["p50"] > 0


# --- bad input leaves the engine unchanged -------------------------------------------


def bad_pose(kind):
    m = wall_pose()
    if kind == "nan":
        m[0, 3] = np.nan
    elif kind == "inf":
        m[1, 1] = np.inf
    elif kind == "scaled":
        m[:3, :3] *= 1.5
    elif kind == "far":
        m[0, 3] = 1e9  # beyond the map's addressable extent
    elif kind == "shape":
        m = m[:3]
    return m


@pytest.mark.parametrize("kind", ["nan", "inf", "scaled", "far", "shape"])
def test_bad_pose_is_rejected_and_changes_nothing(kind):
    e = fused()
    e.drain_events()
    before = snapshot(e)
    depth = plane_depth(wall_pose(), NZ, WALL_Z)
    with pytest.raises(occlude.InvalidPose):
        e.submit_depth(depth, intrinsics=K, world_from_camera=bad_pose(kind))
    if kind != "far":  # set_camera does not check the map extent (it fuses nothing)
        with pytest.raises(occlude.InvalidPose):
            e.set_camera(0, intrinsics=K, image_size=(W, H), world_from_camera=bad_pose(kind))
    assert snapshot(e) == before
    r = e.tick()
    assert r["frames_fused"] == 0 and e.drain_events() == []
    assert snapshot(e) == before


def test_bad_depth_and_points_are_rejected_and_change_nothing():
    e = fused()
    e.drain_events()
    before = snapshot(e)
    pose = wall_pose()
    depth = plane_depth(pose, NZ, WALL_Z)
    with pytest.raises(TypeError, match="dtype"):
        e.submit_depth(depth.astype(np.complex64), intrinsics=K, world_from_camera=pose)
    with pytest.raises(occlude.BufferSizeError, match="2-D"):
        e.submit_depth(depth[None], intrinsics=K, world_from_camera=pose)
    with pytest.raises(occlude.BufferSizeError, match="2-D"):
        e.submit_depth(depth.ravel(), intrinsics=K, world_from_camera=pose)
    with pytest.raises(occlude.BufferSizeError, match=r"\[0, 65535\]"):
        e.submit_depth((depth * 1e5).astype(np.int64), intrinsics=K, world_from_camera=pose)
    with pytest.raises(occlude.InvalidConfig, match="scale"):
        e.submit_depth((depth * 1000).astype(np.uint16), intrinsics=K, world_from_camera=pose, depth_scale=0.0)
    with pytest.raises(occlude.InvalidIntrinsics):
        e.submit_depth(depth, intrinsics=(0.0, 120.0, 80.0, 60.0), world_from_camera=pose)
    with pytest.raises(occlude.InvalidIntrinsics):
        e.submit_depth(depth, intrinsics=(1.0, 2.0, 3.0), world_from_camera=pose)
    with pytest.raises(occlude.InvalidConfig, match="timestamp"):
        e.submit_depth(depth, intrinsics=K, world_from_camera=pose, timestamp=math.inf)
    with pytest.raises(occlude.BufferSizeError, match="Nx3"):
        e.submit_points(np.zeros((10, 2)), origin=(0, 0, 0))
    with pytest.raises(occlude.BufferSizeError, match="3 elements"):
        e.submit_points(np.zeros((10, 3)), origin=(0, 0))
    pts = np.ones((5, 3), np.float32)
    pts[2, 0] = np.nan
    with pytest.raises(occlude.InvalidPointCloud, match="point 2"):
        e.submit_points(pts, origin=(0, 0, 0))
    with pytest.raises(occlude.InvalidPointCloud, match="origin"):
        e.submit_points(np.ones((5, 3)), origin=(np.inf, 0, 0))
    with pytest.raises(occlude.InvalidIntrinsics):
        e.set_camera(1, intrinsics=K, image_size=(0, H), world_from_camera=pose)
    with pytest.raises(occlude.InvalidConfig, match="far"):
        e.set_camera(1, intrinsics=K, image_size=(W, H), world_from_camera=pose, far=-1.0)
    assert snapshot(e) == before
    # The core rejected what reached it, and counted it.
    assert e.totals()["frames_rejected"] == 5  # scale, timestamp, fx = 0, point 2, origin
    r = e.tick()
    assert r["frames_fused"] == 0 and r["events"] == 0
    assert snapshot(e) == before


def test_frame_without_valid_depth_fails_in_tick_and_changes_nothing():
    e = fused()
    e.drain_events()
    before = snapshot(e)
    e.submit_depth(np.zeros((H, W), np.float32), intrinsics=K, world_from_camera=wall_pose())
    r = e.tick()
    assert r["frames_failed"] == 1 and r["frames_fused"] == 0
    assert snapshot(e) == before


def test_panic_never_reaches_python():
    e = fused()
    with pytest.raises(occlude.OccludeError, match="internal error.*panic requested by a test"):
        e._panic_for_tests()
    # The engine's state may be half-updated after a panic: it refuses further calls.
    for call in (e.tick, e.memory, e.merged_mesh, e.drain_events, lambda: e.queued):
        with pytest.raises(occlude.OccludeError, match="unusable"):
            call()
    assert e.fallback_reason is None  # plain attributes still read


def test_signature_defaults_match_rust():
    import inspect

    rust = occlude.Engine.defaults()
    params = inspect.signature(occlude.Engine).parameters
    assert set(params) == set(rust)
    for name, p in params.items():
        assert p.kind is inspect.Parameter.KEYWORD_ONLY, name
        if p.default is not Ellipsis:  # pyo3 writes "..." for defaults it cannot render
            assert same(rust[name], p.default), (name, rust[name], p.default)


def test_error_classes():
    for cls in (occlude.FormatError, occlude.BackendError):
        assert issubclass(cls, occlude.OccludeError) and cls.__module__ == "occlude"


# --- persistence and export ----------------------------------------------------------


def test_save_load_round_trip(tmp_path):
    e = fused(voxel_size=VOXEL, sector_bricks=4)
    for dx in (0.1, -0.1):
        pose = wall_pose(dx)
        e.submit_depth(plane_depth(pose, NZ, WALL_Z), intrinsics=K, world_from_camera=pose)
    e.tick()
    saved = {ev.key: ev.version for ev in e.drain_events()}
    before = e.merged_mesh()
    path = tmp_path / "room.occlmap"
    rep = e.save(path)
    # Every sector with bricks is saved (some hold no surface, so no mesh).
    assert rep["sectors"] >= len(e.meshed_sectors()) and rep["bytes"] == path.stat().st_size
    # Map and fusion settings come from the file.
    g = occlude.Engine.load(path)
    assert g.config()["voxel_size"] == pytest.approx(VOXEL) and g.config()["sector_bricks"] == 4
    assert g.content_digest() == e.content_digest()
    assert g.meshed_sectors() == [] and len(g.cold_sectors()) == rep["sectors"]
    assert g.totals()["frames_fused"] == e.totals()["frames_fused"]
    # Sectors come back as a camera approaches them.
    g.set_camera(0, intrinsics=K, image_size=(W, H), world_from_camera=wall_pose())
    g.tick()
    g.tick()
    assert g.cold_sectors() == []
    after = g.merged_mesh()
    assert all(np.array_equal(a, b) for a, b in zip(before, after))
    events = g.drain_events()
    assert {ev.key for ev in events} == set(e.meshed_sectors())
    assert all(ev.kind == "added" for ev in events)
    # Versions keep increasing across save/load.
    last = {k: v for k, v in saved.items()}
    for k in e.meshed_sectors():
        last.setdefault(k, 1)
    assert all(ev.version > last[ev.key] for ev in events)


def test_load_errors(tmp_path):
    e = fused(sector_bricks=4)
    path = tmp_path / "m.occlmap"
    e.save(path)
    with pytest.raises(occlude.InvalidConfig, match="map config"):
        occlude.Engine.load(path, voxel_size=0.04)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad = tmp_path / "bad.occlmap"
    bad.write_bytes(bytes(data))
    with pytest.raises(occlude.FormatError, match="checksum") as ex:
        occlude.Engine.load(bad)
    assert "bad.occlmap" in ex.value.what
    with pytest.raises(occlude.IoError) as ex:
        occlude.Engine.load(tmp_path / "missing.occlmap")
    assert "missing.occlmap" in ex.value.path
    with pytest.raises(occlude.IoError):
        e.save(tmp_path / "no-such-dir" / "m.occlmap")


def test_export_ply(tmp_path):
    e = fused()
    v, f, _ = e.merged_mesh()
    path = tmp_path / "wall.ply"
    e.export(path)
    assert path.read_bytes().startswith(b"ply\n")
    trimesh = pytest.importorskip("trimesh")
    m = trimesh.load(path, process=False)
    assert len(m.faces) == len(f) and np.allclose(np.sort(m.vertices, axis=0), np.sort(v, axis=0))
    with pytest.raises(occlude.InvalidConfig, match="unknown mesh format"):
        e.export(tmp_path / "wall.xyz")


# --- backends and threads ------------------------------------------------------------


def test_gpu_backend_or_fallback_with_reason():
    e = occlude.Engine(backend="gpu", voxel_size=0.04)
    assert e.config()["backend"] == "gpu"
    if e.backend == "gpu":
        assert e.fallback_reason is None
    else:
        assert e.backend == "cpu" and isinstance(e.fallback_reason, str) and e.fallback_reason
    pose = wall_pose()
    depth = plane_depth(pose, NZ, WALL_Z)
    e.submit_depth(depth, intrinsics=K, world_from_camera=pose)
    e.tick()
    cpu = occlude.Engine(voxel_size=0.04)
    cpu.submit_depth(depth, intrinsics=K, world_from_camera=pose)
    cpu.tick()
    assert cpu.backend == "cpu" and cpu.fallback_reason is None
    # The backends give bit-identical maps and meshes.
    assert e.content_digest() == cpu.content_digest()
    assert all(np.array_equal(a, b) for a, b in zip(e.merged_mesh(), cpu.merged_mesh()))


def test_gpu_fallback_when_no_adapter_matches(monkeypatch):
    monkeypatch.delenv("OCCLUDE_ADAPTER", raising=False)
    e = occlude.Engine(backend="gpu", adapter="no-such-adapter-anywhere")
    assert e.backend == "cpu" and "no-such-adapter-anywhere" in e.fallback_reason


def test_threads_share_one_engine():
    e = occlude.Engine()
    depth = plane_depth(wall_pose(), NZ, WALL_Z)
    errors = []

    def worker(cam):
        try:
            for i in range(5):
                pose = wall_pose(0.02 * i)
                e.submit_depth(depth, intrinsics=K, world_from_camera=pose, camera_id=cam)
                e.tick()
                e.memory()
                e.drain_events()
        except Exception as ex:  # pragma: no cover - reported below
            errors.append(ex)

    threads = [threading.Thread(target=worker, args=(c,)) for c in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors and not any(t.is_alive() for t in threads)
    assert e.ticks == 15 and e.totals()["frames_fused"] + e.totals()["frames_dropped"] == 15


def test_sphere_from_many_views():
    e = occlude.Engine(voxel_size=VOXEL)
    centre, radius = np.array([0.0, 0.0, 0.0]), 0.4
    for i, a in enumerate(np.linspace(0.0, 2 * np.pi, 6, endpoint=False)):
        pose = look_at((1.3 * np.sin(a), 0.3, -1.3 * np.cos(a)), centre)
        e.submit_depth(sphere_depth(pose, centre, radius), intrinsics=K, world_from_camera=pose, camera_id=i)
    r = e.tick()
    assert r["frames_fused"] == 6
    v, f, _ = e.merged_mesh()
    err = np.abs(np.linalg.norm(v - centre, axis=1) - radius)
    assert len(f) > 1000 and np.median(err) < 0.1 * VOXEL


def test_example_runs(tmp_path):
    example = pathlib.Path(__file__).resolve().parents[1] / "examples" / "engine_live.py"
    out = tmp_path / "live.ply"
    run = subprocess.run([sys.executable, str(example), str(out)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "triangles" in run.stdout and out.read_bytes().startswith(b"ply\n")


def same_surface(engine, recon):
    """The engine's merged mesh (border vertices duplicated) and the reconstruction's
    welded mesh hold the same triangles."""
    ev, ef, _ = engine.merged_mesh()
    rv, rf, _ = recon.mesh()
    assert len(ef) == len(rf) > 0
    tri = lambda v, f: np.sort(v[f].reshape(len(f), 9), axis=0)  # noqa: E731
    assert np.array_equal(tri(ev, ef), tri(rv, rf))


def test_engine_and_reconstruction_agree():
    e, r = occlude.Engine(voxel_size=VOXEL), occlude.Reconstruction(voxel_size=VOXEL)
    centre = np.zeros(3)
    for i, a in enumerate(np.linspace(0.0, 2 * np.pi, 4, endpoint=False)):
        pose = look_at((1.3 * np.sin(a), 0.3, -1.3 * np.cos(a)), centre)
        depth = sphere_depth(pose, centre, 0.4)
        e.submit_depth(depth, intrinsics=K, world_from_camera=pose, camera_id=i)
        r.integrate_depth(depth, intrinsics=K, world_from_camera=pose)
    e.tick()
    r.update_mesh()
    assert e.content_digest() != 0
    same_surface(e, r)


def test_7scenes_frames_under_a_budget():
    if not DATA.is_dir():
        pytest.skip(f"skipping: {DATA} missing")
    Image = pytest.importorskip("PIL.Image")
    k = np.loadtxt(DATA / "camera-intrinsics.txt")
    # A queue long enough that no frame is dropped while a budgeted tick leaves some queued
    # (or one half-fused), so the engine ends with exactly the frames the reconstruction got.
    e = occlude.Engine(voxel_size=0.02, back_pressure="drop_oldest", queue_limit=16)
    r = occlude.Reconstruction(voxel_size=0.02)
    seen = {}
    for png in sorted(DATA.glob("frame-*.depth.png"))[:10]:
        depth = np.array(Image.open(png))
        pose = np.loadtxt(str(png).replace("depth.png", "pose.txt"))
        e.submit_depth(depth, intrinsics=k, world_from_camera=pose, depth_scale=0.001)
        r.integrate_depth(depth, intrinsics=k, world_from_camera=pose, depth_scale=0.001)
        e.tick(8.0)
        for ev in e.drain_events():
            assert ev.version == seen.get(ev.key, 0) + 1
            seen[ev.key] = ev.version
    e.tick()  # the rest of the deferred meshing
    for ev in e.drain_events():
        seen[ev.key] = ev.version
    r.update_mesh()
    assert e.totals()["frames_fused"] == 10 and len(seen) > 5
    assert len(e.merged_mesh()[1]) > 10000
    same_surface(e, r)
