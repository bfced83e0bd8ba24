//! The C ABI through its Rust symbols: status codes, last-error messages, null handling,
#![allow(clippy::unwrap_used)] // tests may unwrap
//! mesh events and copy-out.

use occlude::*;
use std::ptr::{null, null_mut};

const W: u32 = 64;
const H: u32 = 48;
const K: OccludeIntrinsics = OccludeIntrinsics { width: W, height: H, fx: 50.0, fy: 50.0, cx: 31.5, cy: 23.5 };
const POSE: [f64; 16] = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, 1.0];

fn last_error() -> String {
    let mut buf = vec![0u8; 512];
    let mut len = 0usize;
    // SAFETY: buffer valid for its length.
    unsafe { occlude_last_error(buf.as_mut_ptr().cast(), buf.len(), &mut len) };
    String::from_utf8_lossy(&buf[..len.min(511)]).into_owned()
}

fn create() -> *mut OccludeReconstruction {
    let mut h = null_mut();
    // SAFETY: valid out pointer.
    assert_eq!(unsafe { occlude_create(null(), &mut h) }, OccludeStatus::Ok);
    h
}

#[test]
fn fuse_events_and_copy_out() {
    let h = create();
    let depth = vec![1.0f32; (W * H) as usize];
    let mut stats = OccludeIntegrateStats::default();
    // SAFETY: all buffers sized as declared.
    unsafe {
        assert_eq!(
            occlude_integrate_depth_f32(h, depth.as_ptr(), 4 * depth.len(), 0, &K, POSE.as_ptr(), 0.0, 0, &mut stats),
            OccludeStatus::Ok
        );
        assert_eq!(stats.valid, u64::from(W * H));
        let mut n = 0;
        assert_eq!(occlude_update_mesh(h, &mut n), OccludeStatus::Ok);
        assert!(n > 0);
        let mut small = vec![std::mem::zeroed::<OccludeMeshEvent>(); n - 1];
        let mut written = 7;
        assert_eq!(occlude_mesh_events(h, small.as_mut_ptr(), n - 1, &mut written), OccludeStatus::BufferSize);
        assert_eq!(written, 0);
        let mut events = vec![std::mem::zeroed::<OccludeMeshEvent>(); n];
        assert_eq!(occlude_mesh_events(h, events.as_mut_ptr(), n, &mut written), OccludeStatus::Ok);
        assert!(events.iter().all(|e| e.kind == OccludeMeshEventKind::Added && e.triangle_count > 0));
        let mut tri = 0u64;
        for e in &events {
            let (mut nv, mut ni) = (0, 0);
            assert_eq!(occlude_sector_mesh_size(h, e.key, &mut nv, &mut ni), OccludeStatus::Ok);
            assert_eq!(ni, 3 * e.triangle_count as usize);
            tri += u64::from(e.triangle_count);
        }
        let (mut nv, mut ni) = (0, 0);
        assert_eq!(occlude_merged_mesh_size(h, &mut nv, &mut ni), OccludeStatus::Ok);
        assert_eq!(ni as u64, 3 * tri);
        let (mut pos, mut nrm, mut idx) = (vec![0f32; 3 * nv], vec![0f32; 3 * nv], vec![0u32; ni]);
        let (mut vw, mut iw) = (0, 0);
        let st =
            occlude_copy_merged_mesh(h, pos.as_mut_ptr(), nrm.as_mut_ptr(), nv, idx.as_mut_ptr(), ni, &mut vw, &mut iw);
        assert_eq!((st, vw, iw), (OccludeStatus::Ok, nv, ni));
        assert!(pos.chunks(3).all(|p| p[2].abs() < 0.002), "vertices on the wall z = 0");
        assert!(nrm.chunks(3).all(|n| n[2] < -0.9), "normals towards the camera");
        // Same frame again: existing sectors are updated, not added.
        occlude_integrate_depth_f32(h, depth.as_ptr(), 4 * depth.len(), 0, &K, POSE.as_ptr(), 0.1, 0, null_mut());
        occlude_update_mesh(h, &mut n);
        occlude_mesh_events(h, events.as_mut_ptr(), events.len(), &mut written);
        assert!(events[..written].iter().all(|e| e.kind == OccludeMeshEventKind::Updated));
        let mut t = OccludeTiming::default();
        assert_eq!(occlude_timing(h, c"fusion".as_ptr(), &mut t), OccludeStatus::Ok);
        assert_eq!(t.count, 2);
        let path = std::env::temp_dir().join(format!("occlude-c-{}.ply", std::process::id()));
        let cpath = std::ffi::CString::new(path.to_str().unwrap()).unwrap();
        assert_eq!(occlude_save_mesh(h, cpath.as_ptr()), OccludeStatus::Ok);
        assert!(std::fs::read(&path).unwrap().starts_with(b"ply"));
        let _ = std::fs::remove_file(&path);
        assert_eq!(occlude_save_mesh(h, c"/nonexistent-dir/x.ply".as_ptr()), OccludeStatus::Io);
        assert!(last_error().contains("nonexistent-dir"));
        assert_eq!(occlude_destroy(h), OccludeStatus::Ok);
    }
}

#[test]
fn lod_mesh_is_coarser_away_from_the_viewpoint() {
    let h = create();
    let depth = vec![1.0f32; (W * H) as usize];
    // SAFETY: all buffers sized as declared (or deliberately null).
    unsafe {
        occlude_integrate_depth_f32(h, depth.as_ptr(), 4 * depth.len(), 0, &K, POSE.as_ptr(), 0.0, 0, null_mut());
        let mut n = 0;
        occlude_update_mesh(h, &mut n);
        let (mut nv, mut ni) = (0, 0);
        occlude_merged_mesh_size(h, &mut nv, &mut ni);
        let eye = [0.0f32, 0.0, -1.0];
        let copy = |nv: usize, ni: usize| {
            let (mut pos, mut idx) = (vec![0f32; 3 * nv], vec![0u32; ni]);
            let (mut vw, mut iw) = (0, 0);
            let st = occlude_copy_lod_mesh(h, pos.as_mut_ptr(), null_mut(), nv, idx.as_mut_ptr(), ni, &mut vw, &mut iw);
            assert_eq!((st, vw, iw), (OccludeStatus::Ok, nv, ni));
            (pos, idx)
        };
        // Nothing built yet: an empty mesh.
        assert_eq!(copy(0, 0).1.len(), 0);
        // Every sector nearer than the first distance: the merged mesh.
        let (mut lv, mut li) = (0, 0);
        assert_eq!(occlude_build_lod_mesh(h, eye.as_ptr(), 100.0, 200.0, &mut lv, &mut li), OccludeStatus::Ok);
        assert_eq!((lv, li), (nv, ni));
        // Coarser from 0.5 m on (the wall is 1 m away): fewer triangles, on the wall.
        assert_eq!(occlude_build_lod_mesh(h, eye.as_ptr(), 0.5, 0.8, &mut lv, &mut li), OccludeStatus::Ok);
        assert!(li > 0 && li < ni / 2, "{li} vs {ni}");
        let (pos, idx) = copy(lv, li);
        assert!(pos.chunks(3).all(|p| p[2].abs() < 0.01) && idx.iter().all(|&i| (i as usize) < lv));
        let mut small = 0;
        let st = occlude_copy_lod_mesh(h, null_mut(), null_mut(), 0, null_mut(), 0, &mut small, null_mut());
        assert_eq!(st, OccludeStatus::BufferSize);
        // Bad distances or viewpoint are config errors; a null viewpoint an argument error.
        assert_eq!(occlude_build_lod_mesh(h, eye.as_ptr(), 2.0, 1.0, &mut lv, &mut li), OccludeStatus::InvalidConfig);
        assert!(last_error().contains("distances"), "{}", last_error());
        let nan = [f32::NAN, 0.0, 0.0];
        assert_eq!(occlude_build_lod_mesh(h, nan.as_ptr(), 0.5, 0.8, &mut lv, &mut li), OccludeStatus::InvalidConfig);
        assert_eq!(occlude_build_lod_mesh(h, null(), 0.5, 0.8, &mut lv, &mut li), OccludeStatus::InvalidArgument);
        occlude_destroy(h);
    }
}

#[test]
fn errors_are_categorised_and_leave_the_map_alone() {
    let h = create();
    let depth = vec![1000u16; (W * H) as usize];
    // SAFETY: buffers sized as declared (or deliberately null).
    unsafe {
        let mut before = OccludeMemory::default();
        occlude_memory(h, &mut before);
        let mut nan = POSE;
        nan[3] = f64::NAN;
        let call = |k: &OccludeIntrinsics, pose: &[f64; 16], len: usize, scale: f32| {
            occlude_integrate_depth_u16(h, depth.as_ptr(), 2 * len, 0, k, scale, pose.as_ptr(), 0.0, 0, null_mut())
        };
        assert_eq!(call(&K, &nan, depth.len(), 0.001), OccludeStatus::InvalidPose);
        assert!(last_error().starts_with("invalid pose"), "{}", last_error());
        let zero_f = OccludeIntrinsics { fx: 0.0, ..K };
        assert_eq!(call(&zero_f, &POSE, depth.len(), 0.001), OccludeStatus::InvalidIntrinsics);
        assert_eq!(call(&K, &POSE, depth.len() - 1, 0.001), OccludeStatus::BufferSize);
        assert!(last_error().contains("expected 6144"), "{}", last_error());
        assert_eq!(call(&K, &POSE, depth.len(), 0.0), OccludeStatus::InvalidConfig);
        assert_eq!(call(&K, &POSE, depth.len(), 1.0), OccludeStatus::NoValidDepth); // 1000 m: out of range
        let ok =
            occlude_integrate_depth_u16(h, null(), 2 * depth.len(), 0, &K, 0.001, POSE.as_ptr(), 0.0, 0, null_mut());
        assert_eq!(ok, OccludeStatus::InvalidArgument);
        let pts = [0.0f32, f32::NAN, 1.0];
        let origin = [0.0f32; 3];
        let st = occlude_integrate_points(h, pts.as_ptr(), 1, origin.as_ptr(), 0.0, null_mut());
        assert_eq!(st, OccludeStatus::InvalidPointCloud);
        let mut after = OccludeMemory::default();
        occlude_memory(h, &mut after);
        assert_eq!(before, after);
        assert_eq!(occlude_memory(null_mut(), &mut after), OccludeStatus::InvalidArgument);
        assert_eq!(occlude_memory(h, null_mut()), OccludeStatus::InvalidArgument);
        occlude_destroy(h);
        occlude_destroy(null_mut());
    }
}

#[test]
fn config_defaults_and_validation() {
    // SAFETY: valid out pointers; struct_size set before each call.
    unsafe {
        let mut c: OccludeConfig = std::mem::zeroed();
        assert_eq!(occlude_config_default(&mut c), OccludeStatus::StructSize, "struct_size 0 is refused");
        assert!(last_error().contains("sizeof(OccludeConfig)"), "{}", last_error());
        assert_eq!(c.voxel_size_m, 0.0, "nothing written");
        c.struct_size = std::mem::size_of::<OccludeConfig>() as u32;
        assert_eq!(occlude_config_default(&mut c), OccludeStatus::Ok);
        assert_eq!((c.voxel_size_m, c.sector_bricks, c.allocation_stride_px), (0.02, 8, 4));
        c.voxel_size_m = 0.0;
        let mut h = std::ptr::NonNull::<OccludeReconstruction>::dangling().as_ptr();
        assert_eq!(occlude_create(&c, &mut h), OccludeStatus::InvalidConfig);
        assert!(h.is_null());
        assert!(last_error().contains("voxel_size_m"));
        assert_eq!(occlude_create(null(), null_mut()), OccludeStatus::InvalidArgument);
    }
}

#[test]
fn last_error_truncates_and_reports_length() {
    let mut h = null_mut();
    // SAFETY: valid pointers.
    unsafe {
        let bad = OccludeConfig {
            struct_size: std::mem::size_of::<OccludeConfig>() as u32,
            sector_bricks: 0,
            ..std::mem::zeroed()
        };
        occlude_create(&bad, &mut h);
        let mut len = 0;
        assert_eq!(occlude_last_error(null_mut(), 0, &mut len), OccludeStatus::BufferSize);
        assert!(len > 10);
        let mut buf = [1u8; 8];
        assert_eq!(occlude_last_error(buf.as_mut_ptr().cast(), 8, &mut len), OccludeStatus::BufferSize);
        assert_eq!(buf[7], 0);
    }
}

#[test]
fn strided_depth_fuses_like_packed() {
    let (a, b) = (create(), create());
    let packed = vec![1.0f32; (W * H) as usize];
    // Rows of 70 floats, the last 6 of each row garbage that must be ignored.
    let stride = 70usize;
    let mut strided = vec![f32::NAN; stride * H as usize];
    for y in 0..H as usize {
        strided[y * stride..y * stride + W as usize].fill(1.0);
    }
    // SAFETY: buffers sized as declared.
    unsafe {
        let st =
            occlude_integrate_depth_f32(a, packed.as_ptr(), 4 * packed.len(), 0, &K, POSE.as_ptr(), 0.0, 0, null_mut());
        assert_eq!(st, OccludeStatus::Ok);
        // The buffer may end right after the last row's samples.
        let bytes = 4 * (stride * (H as usize - 1) + W as usize);
        let mut stats = OccludeIntegrateStats::default();
        let st =
            occlude_integrate_depth_f32(b, strided.as_ptr(), bytes, 4 * stride, &K, POSE.as_ptr(), 0.0, 0, &mut stats);
        assert_eq!(st, OccludeStatus::Ok, "{}", last_error());
        assert_eq!(stats.valid, u64::from(W * H), "padding is not read as depth");
        let st = occlude_integrate_depth_f32(
            b,
            strided.as_ptr(),
            bytes - 1,
            4 * stride,
            &K,
            POSE.as_ptr(),
            0.0,
            0,
            null_mut(),
        );
        assert_eq!(st, OccludeStatus::BufferSize);
        let (mut na, mut ia, mut nb, mut ib) = (0, 0, 0, 0);
        occlude_update_mesh(a, null_mut());
        occlude_update_mesh(b, null_mut());
        occlude_merged_mesh_size(a, &mut na, &mut ia);
        occlude_merged_mesh_size(b, &mut nb, &mut ib);
        assert!(ia > 0);
        assert_eq!((na, ia), (nb, ib));
        occlude_destroy(a);
        occlude_destroy(b);
    }
}

#[test]
fn reconstruction_saves_and_loads_map_files() {
    let dir = std::env::temp_dir().join(format!("occlude-c-map-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = std::ffi::CString::new(dir.join("wall.occl").to_str().unwrap()).unwrap();
    let bad = std::ffi::CString::new(dir.join("bad.occl").to_str().unwrap()).unwrap();
    let missing = std::ffi::CString::new(dir.join("missing.occl").to_str().unwrap()).unwrap();
    let h = create();
    let depth = vec![1.0f32; (W * H) as usize];
    let counts = |h| {
        let (mut n, mut nv, mut ni) = (0, 0, 0);
        // SAFETY: valid handle and out pointers.
        unsafe {
            assert_eq!(occlude_update_mesh(h, &mut n), OccludeStatus::Ok);
            assert_eq!(occlude_merged_mesh_size(h, &mut nv, &mut ni), OccludeStatus::Ok);
        }
        (nv, ni)
    };
    // SAFETY: buffers sized as declared; C strings NUL-terminated; handles from create/load.
    unsafe {
        let st =
            occlude_integrate_depth_f32(h, depth.as_ptr(), 4 * depth.len(), 0, &K, POSE.as_ptr(), 0.0, 0, null_mut());
        assert_eq!(st, OccludeStatus::Ok);
        let before = counts(h);
        assert!(before.1 > 0);
        assert_eq!(occlude_save(h, path.as_ptr()), OccludeStatus::Ok);
        let mut back = null_mut();
        assert_eq!(occlude_load(path.as_ptr(), &mut back), OccludeStatus::Ok);
        assert!(!back.is_null());
        assert_eq!(counts(back), before, "the loaded map meshes to the same mesh");
        occlude_destroy(back);

        let mut bytes = std::fs::read(dir.join("wall.occl")).unwrap();
        let mid = bytes.len() / 2;
        bytes[mid] ^= 0x10;
        std::fs::write(dir.join("bad.occl"), &bytes).unwrap();
        let mut out = std::ptr::dangling_mut::<OccludeReconstruction>();
        assert_eq!(occlude_load(bad.as_ptr(), &mut out), OccludeStatus::Format);
        assert!(out.is_null());
        assert!(last_error().contains("bad.occl"), "{}", last_error());
        assert_eq!(occlude_load(missing.as_ptr(), &mut out), OccludeStatus::Io);
        assert_eq!(occlude_load(null(), &mut out), OccludeStatus::InvalidArgument);
        assert_eq!(occlude_save(h, null()), OccludeStatus::InvalidArgument);
        occlude_destroy(h);
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn hit_tests_and_distances_on_a_wall() {
    let h = create();
    // A wall at z = 0 seen from z = -1 m.
    let depth = vec![1.0f32; (W * H) as usize];
    let mut stats = OccludeIntegrateStats::default();
    let origins = [0.05f32, -0.03, -1.0, 0.0, 0.0, -1.0, 0.0, 0.0, -1.0];
    let dirs = [0.0f32, 0.0, 2.0, 0.0, 0.0, -1.0, 0.0, 0.0, 1.0];
    let mut hits = [OccludeRayHit::default(); 3];
    // SAFETY: all buffers sized as declared.
    unsafe {
        // Before anything is fused: no hits, no error.
        assert_eq!(
            occlude_raycast(h, origins.as_ptr(), dirs.as_ptr(), 3, 5.0, 1.0, hits.as_mut_ptr()),
            OccludeStatus::Ok
        );
        assert!(hits.iter().all(|r| r.hit == 0));
        assert_eq!(
            occlude_integrate_depth_f32(h, depth.as_ptr(), 4 * depth.len(), 0, &K, POSE.as_ptr(), 0.0, 0, &mut stats),
            OccludeStatus::Ok
        );
        assert_eq!(
            occlude_raycast(h, origins.as_ptr(), dirs.as_ptr(), 3, 5.0, 1.0, hits.as_mut_ptr()),
            OccludeStatus::Ok
        );
    }
    // Ray 0 meets the wall 1 m ahead with the normal towards the camera; ray 1 looks
    // away; ray 2 hits straight on.
    assert_eq!(hits[0].hit, 1);
    assert!(hits[0].position.z.abs() < 1e-3 && (hits[0].distance_m - 1.0).abs() < 1e-3, "{:?}", hits[0]);
    assert!(hits[0].normal.z < -0.999, "{:?}", hits[0]);
    assert_eq!(hits[1], OccludeRayHit::default());
    assert_eq!(hits[2].hit, 1);
    let points = [0.0f32, 0.0, -0.03, 0.0, 0.0, -0.5];
    let mut dist = [OccludeDistance::default(); 2];
    // SAFETY: as above.
    unsafe {
        assert_eq!(occlude_distance(h, points.as_ptr(), 2, 1.0, dist.as_mut_ptr()), OccludeStatus::Ok);
    }
    assert_eq!(dist[0].known, 1);
    assert!((dist[0].distance_m - 0.03).abs() < 0.002 && dist[0].gradient.z < -0.99, "{:?}", dist[0]);
    assert_eq!(dist[1].known, 0, "outside the band is unknown");

    // Bad input: a zero direction names its ray and writes nothing; null buffers and
    // bad parameters are invalid arguments.
    let bad_dirs = [0.0f32, 0.0, 1.0, 0.0, 0.0, 0.0];
    let mut two = [OccludeRayHit { hit: 7, ..OccludeRayHit::default() }; 2];
    let nan_point = [f32::NAN, 0.0, 0.0];
    // SAFETY: as above; null pointers are the point of the test.
    unsafe {
        assert_eq!(
            occlude_raycast(h, origins.as_ptr(), bad_dirs.as_ptr(), 2, 5.0, 1.0, two.as_mut_ptr()),
            OccludeStatus::InvalidArgument
        );
        assert!(last_error().contains("ray 1"), "{}", last_error());
        assert!(two.iter().all(|r| r.hit == 7), "nothing written on error");
        assert_eq!(
            occlude_raycast(h, null(), dirs.as_ptr(), 1, 5.0, 1.0, hits.as_mut_ptr()),
            OccludeStatus::InvalidArgument
        );
        assert_eq!(
            occlude_raycast(h, origins.as_ptr(), dirs.as_ptr(), 1, 5.0, 1.0, null_mut()),
            OccludeStatus::InvalidArgument
        );
        assert_eq!(
            occlude_raycast(h, origins.as_ptr(), dirs.as_ptr(), 1, -1.0, 1.0, hits.as_mut_ptr()),
            OccludeStatus::InvalidArgument
        );
        assert_eq!(occlude_distance(h, nan_point.as_ptr(), 1, 1.0, dist.as_mut_ptr()), OccludeStatus::InvalidArgument);
        assert!(last_error().contains("point 0"), "{}", last_error());
        assert_eq!(
            occlude_raycast(null_mut(), origins.as_ptr(), dirs.as_ptr(), 1, 5.0, 1.0, hits.as_mut_ptr()),
            OccludeStatus::InvalidArgument
        );
        assert_eq!(occlude_destroy(h), OccludeStatus::Ok);
    }
}

/// `OccludeConfig::backend`: CPU by default and for callers whose `struct_size` predates
/// the field; GPU through the one GPU-or-CPU rule (with `OCCLUDE_REQUIRE_GPU=1` it must
/// open, otherwise a fallback names its reason), and the GPU reconstruction answers hit
/// tests from its read-back voxels like the CPU one.
#[test]
fn backend_choice_with_fallback_reason() {
    // SAFETY: valid pointers throughout; struct_size set before each call.
    unsafe {
        let mut c: OccludeConfig = std::mem::zeroed();
        c.struct_size = std::mem::size_of::<OccludeConfig>() as u32;
        assert_eq!(occlude_config_default(&mut c), OccludeStatus::Ok);
        assert_eq!(c.backend, OccludeBackend::Cpu as u32);
        // An older caller: the bytes past its struct_size are not read.
        let mut old = c;
        old.backend = 77;
        old.struct_size = std::mem::offset_of!(OccludeConfig, backend) as u32;
        let mut h = null_mut();
        assert_eq!(occlude_create(&old, &mut h), OccludeStatus::Ok);
        let mut b = OccludeBackend::Gpu;
        assert_eq!(occlude_backend(h, &mut b), OccludeStatus::Ok);
        assert_eq!(b, OccludeBackend::Cpu);
        let mut len = 9;
        assert_eq!(occlude_fallback_reason(h, null_mut(), 0, &mut len), OccludeStatus::Ok);
        assert_eq!(len, 0, "no fallback on the CPU");
        assert_eq!(occlude_destroy(h), OccludeStatus::Ok);
        old.struct_size = c.struct_size;
        assert_ne!(occlude_create(&old, &mut h), OccludeStatus::Ok, "77 is no backend");
        assert!(last_error().contains("OccludeBackend"), "{}", last_error());

        c.backend = OccludeBackend::Gpu as u32;
        assert_eq!(occlude_create(&c, &mut h), OccludeStatus::Ok);
        assert_eq!(occlude_backend(h, &mut b), OccludeStatus::Ok);
        let st = occlude_fallback_reason(h, null_mut(), 0, &mut len);
        assert_eq!(st, if len == 0 { OccludeStatus::Ok } else { OccludeStatus::BufferSize }, "the length is reported");
        let require = std::env::var("OCCLUDE_REQUIRE_GPU").is_ok_and(|v| v == "1");
        if b == OccludeBackend::Cpu {
            assert!(!require, "OCCLUDE_REQUIRE_GPU=1 but the reconstruction fell back");
            assert!(len > 0, "a fallback says why");
        } else {
            assert_eq!(len, 0);
        }
        let depth = vec![1.0f32; (W * H) as usize];
        let mut stats = OccludeIntegrateStats::default();
        assert_eq!(
            occlude_integrate_depth_f32(h, depth.as_ptr(), 4 * depth.len(), 0, &K, POSE.as_ptr(), 0.0, 0, &mut stats),
            OccludeStatus::Ok
        );
        let mut n = 0;
        assert_eq!(occlude_update_mesh(h, &mut n), OccludeStatus::Ok);
        assert!(n > 0, "{b:?}: sectors meshed");
        let (origins, dirs) = ([0.05f32, -0.03, -1.0], [0.0f32, 0.0, 1.0]);
        let mut hit = [OccludeRayHit::default()];
        assert_eq!(
            occlude_raycast(h, origins.as_ptr(), dirs.as_ptr(), 1, 5.0, 1.0, hit.as_mut_ptr()),
            OccludeStatus::Ok
        );
        assert_eq!(hit[0].hit, 1, "{b:?}");
        assert!(hit[0].position.z.abs() < 1e-3, "{b:?}: {:?}", hit[0]);
        assert_eq!(occlude_destroy(h), OccludeStatus::Ok);
    }
}
