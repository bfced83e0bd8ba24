//! The engine's C ABI through its Rust symbols: sized structs, strided depth, tick
//! reports, events read in place (incl. evictions), draw lists, save/load round trip,
//! errors, and the GPU backend's fallback reason and fail-over (lavapipe in CI).
#![allow(clippy::unwrap_used)] // tests may unwrap

use occlude::*;
use std::ffi::CString;
use std::ptr::{null, null_mut};

const W: u32 = 64;
const H: u32 = 48;
const K: OccludeIntrinsics = OccludeIntrinsics { width: W, height: H, fx: 50.0, fy: 50.0, cx: 31.5, cy: 23.5 };

/// Camera at (x, 0, -1) looking along +z at the wall z = 0.
fn pose_at(x: f64) -> [f64; 16] {
    [1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, 1.0]
}

fn last_error() -> String {
    let mut buf = vec![0u8; 1024];
    let mut len = 0usize;
    // SAFETY: buffer valid for its length.
    unsafe { occlude_last_error(buf.as_mut_ptr().cast(), buf.len(), &mut len) };
    String::from_utf8_lossy(&buf[..len.min(1023)]).into_owned()
}

fn sized<T>() -> u32 {
    std::mem::size_of::<T>() as u32
}

fn default_config() -> OccludeEngineConfig {
    // SAFETY: zeroed is a valid bit pattern (ints, floats, null pointers); size set.
    unsafe {
        let mut c: OccludeEngineConfig = std::mem::zeroed();
        c.struct_size = sized::<OccludeEngineConfig>();
        assert_eq!(occlude_engine_config_default(&mut c), OccludeStatus::Ok);
        c.sector_bricks = 2; // small sectors: several per frame
        c.cost_model_learning = 0;
        c
    }
}

fn create(c: &OccludeEngineConfig) -> *mut OccludeEngine {
    let mut e = null_mut();
    // SAFETY: valid pointers.
    let s = unsafe { occlude_engine_create(c, &mut e) };
    assert_eq!(s, OccludeStatus::Ok, "{}", last_error());
    e
}

fn tick(e: *mut OccludeEngine, budget: f64) -> OccludeTickReport {
    let mut r = OccludeTickReport { struct_size: sized::<OccludeTickReport>(), ..Default::default() };
    // SAFETY: valid pointers.
    assert_eq!(unsafe { occlude_engine_tick(e, budget, &mut r) }, OccludeStatus::Ok, "{}", last_error());
    r
}

/// Submit the wall seen from x as a u16 image whose rows are padded to `stride` bytes.
fn submit_strided(e: *mut OccludeEngine, x: f64, stride: usize) -> OccludeStatus {
    let per_row = stride / 2;
    let mut buf = vec![0xffffu16; per_row * H as usize];
    for y in 0..H as usize {
        buf[y * per_row..y * per_row + W as usize].fill(1000); // 1 m; padding stays garbage
    }
    let pose = pose_at(x);
    // SAFETY: buffer valid for its byte length.
    unsafe { occlude_engine_submit_depth_u16(e, buf.as_ptr(), 2 * buf.len(), stride, &K, 0.001, pose.as_ptr(), 0.0, 0) }
}

fn drain(e: *mut OccludeEngine) -> Vec<OccludeEngineEvent> {
    let (mut p, mut n) = (null(), 0usize);
    // SAFETY: valid out pointers; the array is read before the next drain.
    unsafe {
        assert_eq!(occlude_engine_drain_events(e, &mut p, &mut n), OccludeStatus::Ok);
        if n == 0 {
            return Vec::new();
        }
        std::slice::from_raw_parts(p, n).to_vec()
    }
}

fn mesh_slices(m: &OccludeMeshView) -> (&[f32], &[f32], &[u32]) {
    if m.vertex_count == 0 {
        return (&[], &[], &[]);
    }
    // SAFETY: the view's pointers are valid for its counts until the next call of its kind.
    unsafe {
        (
            std::slice::from_raw_parts(m.positions, 3 * m.vertex_count),
            std::slice::from_raw_parts(m.normals, 3 * m.vertex_count),
            std::slice::from_raw_parts(m.indices, m.index_count),
        )
    }
}

#[test]
fn strided_frames_tick_into_events_read_in_place() {
    let c = default_config();
    let e = create(&c);
    // Rows padded to 80 samples, as an XRCpuImage plane may be.
    assert_eq!(submit_strided(e, 0.0, 160), OccludeStatus::Ok, "{}", last_error());
    let mut queued = 0;
    // SAFETY: valid pointers throughout.
    unsafe { occlude_engine_counters(e, null_mut(), &mut queued) };
    assert_eq!(queued, 1);
    let r = tick(e, f64::INFINITY);
    assert_eq!((r.tick, r.frames_fused, r.error_count), (1, 1, 0));
    assert!(r.sectors_meshed > 0 && r.triangles_meshed > 0);
    assert_eq!(r.struct_size, sized::<OccludeTickReport>());
    let events = drain(e);
    assert_eq!(events.len() as u64, r.events);
    let mut tris = 0;
    for ev in &events {
        assert_eq!(ev.kind, OccludeMeshEventKind::Added);
        assert!(ev.version >= 1);
        let (pos, nrm, idx) = mesh_slices(&ev.mesh);
        assert_eq!(idx.len() as u64, 3 * ev.triangle_count);
        assert!(idx.iter().all(|&i| (i as usize) < ev.mesh.vertex_count));
        for (p, n) in pos.chunks(3).zip(nrm.chunks(3)) {
            assert!(p[2].abs() < 0.002, "vertex on the wall z = 0: {p:?}");
            assert!(n[2] < -0.9, "normal towards the camera: {n:?}");
            let inside = |i: usize, v: f32| {
                let (lo, hi) = (
                    [ev.bounds_min.x, ev.bounds_min.y, ev.bounds_min.z],
                    [ev.bounds_max.x, ev.bounds_max.y, ev.bounds_max.z],
                );
                // A sector's cells reach one voxel into its neighbours.
                v >= lo[i] - 0.0201 && v <= hi[i] + 0.0201
            };
            assert!((0..3).all(|i| inside(i, p[i])), "vertex {p:?} inside its sector box");
        }
        tris += ev.triangle_count;
    }
    assert_eq!(tris, r.triangles_meshed);
    assert!(drain(e).is_empty(), "each event is returned once");

    // The same frame packed gives updates of the same sectors.
    let depth = vec![1000u16; (W * H) as usize];
    let pose = pose_at(0.0);
    // SAFETY: valid buffers.
    unsafe {
        let s =
            occlude_engine_submit_depth_u16(e, depth.as_ptr(), 2 * depth.len(), 0, &K, 0.001, pose.as_ptr(), 0.1, 0);
        assert_eq!(s, OccludeStatus::Ok);
    }
    tick(e, f64::INFINITY);
    let again = drain(e);
    assert!(!again.is_empty() && again.iter().all(|ev| ev.kind == OccludeMeshEventKind::Updated));

    // Draw list from the camera: every meshed sector, nearest first.
    let (mut items, mut n) = (null(), 0usize);
    let mut meshed = 0usize;
    let mut merged = OccludeMeshView { vertex_count: 1, ..unsafe { std::mem::zeroed() } };
    // SAFETY: valid out pointers.
    unsafe {
        assert_eq!(occlude_engine_draw_list(e, &K, pose.as_ptr(), 0.0, &mut items, &mut n), OccludeStatus::Ok);
        assert_eq!(occlude_engine_meshed_sectors(e, null_mut(), 0, &mut meshed), OccludeStatus::BufferSize);
        assert_eq!(n, meshed);
        let items = std::slice::from_raw_parts(items, n);
        assert!(items.windows(2).all(|w| w[0].distance_m <= w[1].distance_m));
        let mut keys = vec![OccludeSectorKey::default(); meshed];
        assert_eq!(occlude_engine_meshed_sectors(e, keys.as_mut_ptr(), meshed, &mut meshed), OccludeStatus::Ok);
        let mut sector = merged;
        assert_eq!(occlude_engine_sector_mesh(e, keys[0], &mut sector), OccludeStatus::Ok);
        assert!(sector.index_count > 0);
        assert_eq!(occlude_engine_merged_mesh(e, &mut merged), OccludeStatus::Ok);
        let total: usize = items.iter().map(|i| i.mesh.index_count).sum();
        assert_eq!(merged.index_count, total);
        let mut mem = OccludeEngineMemory { struct_size: sized::<OccludeEngineMemory>(), ..Default::default() };
        assert_eq!(occlude_engine_memory(e, &mut mem), OccludeStatus::Ok);
        assert!(mem.mesh_bytes > 0 && mem.resident_sectors as usize >= meshed);
        let mut t = OccludeEngineTotals { struct_size: sized::<OccludeEngineTotals>(), ..Default::default() };
        assert_eq!(occlude_engine_totals(e, &mut t), OccludeStatus::Ok);
        assert_eq!(t.frames_fused, 2);
        let mut timing = OccludeTiming::default();
        assert_eq!(occlude_engine_tick_timing(e, &mut timing), OccludeStatus::Ok);
        assert_eq!(timing.count, 2);
        assert_eq!(occlude_engine_destroy(e), OccludeStatus::Ok);
    }
}

#[test]
fn sized_structs_are_checked_never_overrun() {
    // SAFETY: valid pointers; sizes deliberately wrong.
    unsafe {
        let mut c: OccludeEngineConfig = std::mem::zeroed();
        c.struct_size = 8;
        assert_eq!(occlude_engine_config_default(&mut c), OccludeStatus::StructSize);
        assert!(last_error().contains("sizeof(OccludeEngineConfig)"), "{}", last_error());
        assert_eq!(c.voxel_size_m, 0.0, "nothing written");
        let mut e = null_mut();
        assert_eq!(occlude_engine_create(&c, &mut e), OccludeStatus::StructSize);
        assert!(e.is_null());

        // A caller built against a newer header (bigger struct) is served the fields
        // this library knows; the size field says how many bytes were filled.
        #[repr(C)]
        struct Newer {
            base: OccludeEngineConfig,
            extra: u64,
        }
        let mut n = Newer { base: std::mem::zeroed(), extra: 7 };
        n.base.struct_size = sized::<Newer>();
        assert_eq!(occlude_engine_config_default(&mut n.base), OccludeStatus::Ok);
        assert_eq!((n.base.struct_size, n.extra, n.base.voxel_size_m), (sized::<OccludeEngineConfig>(), 7, 0.02));
        n.base.struct_size = sized::<Newer>();
        let e = create(&n.base);

        let mut r = OccludeTickReport { struct_size: 4, ..Default::default() };
        assert_eq!(occlude_engine_tick(e, 1.0, &mut r), OccludeStatus::StructSize);
        let mut ticks = 0;
        occlude_engine_counters(e, &mut ticks, null_mut());
        assert_eq!(ticks, 0, "a refused report loses no work");
        let mut mem = OccludeEngineMemory::default();
        assert_eq!(occlude_engine_memory(e, &mut mem), OccludeStatus::StructSize);
        assert_eq!(occlude_engine_tick(e, f64::NAN, null_mut()), OccludeStatus::InvalidArgument);
        assert_eq!(occlude_engine_tick(e, 5.0, null_mut()), OccludeStatus::Ok);

        // The effective config reads back what was asked for.
        let mut got: OccludeEngineConfig = std::mem::zeroed();
        got.struct_size = sized::<OccludeEngineConfig>();
        assert_eq!(occlude_engine_config(e, &mut got), OccludeStatus::Ok);
        assert_eq!((got.voxel_size_m, got.sector_bricks, got.backend), (0.02, 8, OccludeBackend::Cpu as u32));
        assert!(got.store_path.is_null() && got.adapter.is_null());

        // Enum-valued fields are range-checked.
        let mut bad = default_config();
        bad.backend = 7;
        assert_eq!(occlude_engine_create(&bad, &mut null_mut()), OccludeStatus::InvalidArgument);
        assert!(last_error().contains("OccludeBackend"));
        let mut bad = default_config();
        bad.active_range_m = 1.0; // below max_depth_m
        assert_eq!(occlude_engine_create(&bad, &mut null_mut()), OccludeStatus::InvalidConfig);
        assert!(last_error().contains("active_range_m"));
        occlude_engine_destroy(e);
    }
}

#[test]
fn bad_input_is_refused_and_queues_nothing() {
    let e = create(&default_config());
    let depth = vec![1000u16; (W * H) as usize];
    let mut nan = pose_at(0.0);
    nan[3] = f64::NAN;
    let mut queued = 9;
    // SAFETY: valid buffers (or deliberately short / null).
    unsafe {
        let sub = |pose: &[f64; 16], bytes: usize, stride: usize, scale: f32| {
            occlude_engine_submit_depth_u16(e, depth.as_ptr(), bytes, stride, &K, scale, pose.as_ptr(), 0.0, 0)
        };
        let ok = pose_at(0.0);
        assert_eq!(sub(&nan, 2 * depth.len(), 0, 0.001), OccludeStatus::InvalidPose);
        assert_eq!(sub(&ok, 2 * depth.len() - 1, 0, 0.001), OccludeStatus::BufferSize);
        assert!(last_error().contains("row stride"), "{}", last_error());
        assert_eq!(sub(&ok, 2 * depth.len(), 100, 0.001), OccludeStatus::InvalidArgument, "stride below a row");
        assert_eq!(sub(&ok, 2 * depth.len(), 129, 0.001), OccludeStatus::InvalidArgument, "odd stride");
        assert_eq!(sub(&ok, 2 * depth.len(), 0, 0.0), OccludeStatus::InvalidConfig);
        let s = occlude_engine_submit_depth_u16(e, null(), 10, 0, &K, 0.001, ok.as_ptr(), 0.0, 0);
        assert_eq!(s, OccludeStatus::InvalidArgument);
        let pts = [0.0f32, f32::NAN, 1.0];
        let s = occlude_engine_submit_points(e, pts.as_ptr(), 1, [0.0f32; 3].as_ptr(), 0.0, 1);
        assert_eq!(s, OccludeStatus::InvalidPointCloud);
        occlude_engine_counters(e, null_mut(), &mut queued);
        assert_eq!(queued, 0);
        let mut t = OccludeEngineTotals { struct_size: sized::<OccludeEngineTotals>(), ..Default::default() };
        occlude_engine_totals(e, &mut t);
        assert_eq!(t.frames_rejected, 2, "rejected by the engine (pose, scale); the rest before it");

        // A frame with no valid depth fails in the tick, not in the call.
        let zeros = vec![0u16; depth.len()];
        let s = occlude_engine_submit_depth_u16(e, zeros.as_ptr(), 2 * zeros.len(), 0, &K, 0.001, ok.as_ptr(), 0.0, 0);
        assert_eq!(s, OccludeStatus::Ok);
        let r = tick(e, f64::INFINITY);
        assert_eq!(r.frames_failed, 1);
        let mut len = 7;
        assert_eq!(occlude_engine_tick_errors(e, null_mut(), 0, &mut len), OccludeStatus::Ok);
        assert_eq!(len, 0, "no error texts: {} errors", r.error_count);
        assert_eq!(occlude_engine_tick(null_mut(), 1.0, null_mut()), OccludeStatus::InvalidArgument);
        occlude_engine_destroy(e);
        occlude_engine_destroy(null_mut());
    }
}

#[test]
fn eviction_removes_with_empty_mesh_and_save_load_round_trips() {
    let mut c = default_config();
    c.max_depth_m = 2.0;
    c.active_range_m = 2.5;
    c.range_hysteresis_m = 0.1;
    c.max_residency_moves_per_tick = 1000;
    let e = create(&c);
    let dir = std::env::temp_dir().join(format!("occlude-c-engine-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let map = CString::new(dir.join("room.occmap").to_str().unwrap()).unwrap();
    // SAFETY: valid pointers throughout.
    unsafe {
        assert_eq!(submit_strided(e, 0.0, 128), OccludeStatus::Ok);
        tick(e, f64::INFINITY);
        let added = drain(e);
        assert!(!added.is_empty());
        let mut before = 0u64;
        assert_eq!(occlude_engine_content_digest(e, &mut before), OccludeStatus::Ok);

        // Walk away: every sector leaves the active range and is evicted.
        let far = pose_at(50.0);
        assert_eq!(occlude_engine_set_camera(e, 0, &K, far.as_ptr(), 0.0), OccludeStatus::Ok);
        assert_eq!(occlude_engine_set_camera(e, 0, &K, far.as_ptr(), -1.0), OccludeStatus::InvalidArgument);
        let r = tick(e, f64::INFINITY);
        // Every sector with bricks goes, meshed or not (some hold only the band).
        assert!(r.evicted as usize >= added.len());
        let removed = drain(e);
        assert_eq!(removed.len(), added.len());
        assert!(removed.iter().all(|ev| ev.kind == OccludeMeshEventKind::Removed
            && ev.evicted == 1
            && ev.mesh.vertex_count == 0
            && ev.mesh.positions.is_null()));
        let mut cold = 0;
        occlude_engine_cold_sectors(e, null_mut(), 0, &mut cold);
        assert_eq!(cold, r.evicted as usize);

        let mut rep = OccludeSaveReport::default();
        assert_eq!(occlude_engine_save(e, map.as_ptr(), &mut rep), OccludeStatus::Ok, "{}", last_error());
        assert_eq!(rep.sectors, r.evicted);
        assert!(rep.bytes > 0);
        let ply = CString::new(dir.join("room.ply").to_str().unwrap()).unwrap();
        assert_eq!(occlude_engine_export(e, ply.as_ptr()), OccludeStatus::Ok);
        occlude_engine_destroy(e);

        // Load with the file's settings: same map, bit for bit; it meshes again when
        // the camera comes back.
        let mut l = null_mut();
        assert_eq!(occlude_engine_load(map.as_ptr(), null(), &mut l), OccludeStatus::Ok, "{}", last_error());
        let mut after = 0u64;
        occlude_engine_content_digest(l, &mut after);
        assert_eq!(before, after);
        let near = pose_at(0.0);
        occlude_engine_set_camera(l, 0, &K, near.as_ptr(), 0.0);
        // Restored in one tick's residency phase, meshed by the next.
        let mut back = Vec::new();
        for _ in 0..4 {
            tick(l, f64::INFINITY);
            back.extend(drain(l));
        }
        // The same sectors have meshes again (a border sector may be re-meshed once its
        // neighbour is back: added, then updated).
        let mut keys: Vec<_> =
            back.iter().filter(|ev| ev.kind == OccludeMeshEventKind::Added).map(|ev| ev.key).collect();
        let mut want: Vec<_> = added.iter().map(|ev| ev.key).collect();
        keys.sort();
        want.sort();
        assert_eq!(keys, want);
        assert!(back.iter().all(|ev| ev.kind != OccludeMeshEventKind::Removed && ev.mesh.index_count > 0));
        occlude_engine_destroy(l);

        // A config from the file; a mismatching map config is refused.
        let mut c2 = default_config();
        c2.sector_bricks = 4;
        c2.max_depth_m = 5.0;
        assert_eq!(occlude_engine_config_from_map_file(map.as_ptr(), &mut c2), OccludeStatus::Ok);
        assert_eq!((c2.sector_bricks, c2.max_depth_m), (2, 2.0));
        c2.sector_bricks = 4;
        assert_eq!(occlude_engine_load(map.as_ptr(), &c2, &mut l), OccludeStatus::InvalidConfig);
        assert!(l.is_null());
        std::fs::write(dir.join("bad.occmap"), b"not a map").unwrap();
        let bad = CString::new(dir.join("bad.occmap").to_str().unwrap()).unwrap();
        assert_eq!(occlude_engine_load(bad.as_ptr(), null(), &mut l), OccludeStatus::Format);
        let missing = CString::new(dir.join("missing.occmap").to_str().unwrap()).unwrap();
        assert_eq!(occlude_engine_load(missing.as_ptr(), null(), &mut l), OccludeStatus::Io);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// With `OCCLUDE_REQUIRE_GPU=1` (CI, lavapipe) the GPU backend must open; without it a
/// missing adapter must give the CPU backend and a reason.
#[test]
fn gpu_backend_reports_fallback_or_fails_over() {
    let mut c = default_config();
    c.backend = OccludeBackend::Gpu as u32;
    let dir = std::env::temp_dir().join(format!("occlude-c-gpu-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let store = CString::new(dir.join("store.redb").to_str().unwrap()).unwrap();
    c.store_path = store.as_ptr();
    let e = create(&c);
    let mut got: OccludeEngineConfig = unsafe { std::mem::zeroed() };
    got.struct_size = sized::<OccludeEngineConfig>();
    // SAFETY: valid pointers; the returned string lives as long as the engine.
    unsafe {
        assert_eq!(occlude_engine_config(e, &mut got), OccludeStatus::Ok);
        assert_eq!(got.backend, OccludeBackend::Gpu as u32, "as asked for");
        assert_eq!(std::ffi::CStr::from_ptr(got.store_path), store.as_c_str());
    }
    let mut backend = OccludeBackend::Cpu;
    let mut len = 0;
    // SAFETY: valid pointers throughout.
    unsafe {
        occlude_engine_backend(e, &mut backend);
        occlude_engine_fallback_reason(e, null_mut(), 0, &mut len);
        let require = std::env::var("OCCLUDE_REQUIRE_GPU").is_ok_and(|v| v == "1");
        if backend == OccludeBackend::Cpu {
            assert!(!require, "OCCLUDE_REQUIRE_GPU=1 but the engine fell back: {len} bytes of reason");
            assert!(len > 0, "a fallback has a reason");
            eprintln!("no GPU adapter: fail-over not tested here");
            occlude_engine_destroy(e);
            let _ = std::fs::remove_dir_all(&dir);
            return;
        }
        assert_eq!(len, 0);
        assert_eq!(submit_strided(e, 0.0, 128), OccludeStatus::Ok);
        tick(e, f64::INFINITY);
        let first = drain(e);
        assert!(!first.is_empty());
        let mut injected = 0;
        assert_eq!(occlude_engine_inject_fault(e, OccludeFault::OutOfMemory as u32, &mut injected), OccludeStatus::Ok);
        assert_eq!(injected, 1);
        assert_eq!(occlude_engine_inject_fault(e, 9, &mut injected), OccludeStatus::InvalidArgument);
        assert_eq!(submit_strided(e, 0.05, 128), OccludeStatus::Ok);
        let r = tick(e, f64::INFINITY);
        assert_eq!((r.failed_over, r.sectors_lost), (1, 0), "out of memory: readback still works");
        occlude_engine_backend(e, &mut backend);
        assert_eq!(backend, OccludeBackend::Cpu);
        let mut buf = vec![0u8; 512];
        occlude_engine_fallback_reason(e, buf.as_mut_ptr().cast(), buf.len(), &mut len);
        assert!(String::from_utf8_lossy(&buf[..len]).contains("CPU backend"));
        let mut t = OccludeEngineTotals { struct_size: sized::<OccludeEngineTotals>(), ..Default::default() };
        occlude_engine_totals(e, &mut t);
        assert_eq!(t.fail_overs, 1);
        occlude_engine_destroy(e);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The handle is internally locked: a camera thread submits while another thread ticks.
#[test]
fn one_engine_from_two_threads() {
    struct Shared(*mut OccludeEngine);
    // SAFETY: the engine serializes calls itself (its documented contract).
    unsafe impl Send for Shared {}
    unsafe impl Sync for Shared {}
    let e = Shared(create(&default_config()));
    let frames = 40;
    std::thread::scope(|s| {
        let e = &e;
        let submitter = s.spawn(move || {
            for f in 0..frames {
                assert_eq!(submit_strided(e.0, 0.01 * f as f64, 128), OccludeStatus::Ok);
            }
        });
        let mut ticks = 0;
        while !submitter.is_finished() || ticks < 3 {
            tick(e.0, 2.0);
            drain(e.0);
            ticks += 1;
        }
        submitter.join().unwrap();
    });
    tick(e.0, f64::INFINITY);
    let mut t = OccludeEngineTotals { struct_size: sized::<OccludeEngineTotals>(), ..Default::default() };
    // SAFETY: valid pointers; no other thread uses the engine now.
    unsafe {
        assert_eq!(occlude_engine_totals(e.0, &mut t), OccludeStatus::Ok);
        let mut queued = 1;
        occlude_engine_counters(e.0, null_mut(), &mut queued);
        assert_eq!(queued, 0);
        assert_eq!(t.frames_fused + t.frames_dropped, frames as u64, "every frame fused or dropped, none lost");
        occlude_engine_destroy(e.0);
    }
}
