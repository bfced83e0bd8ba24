//! The real-time `occlude_engine::Engine` behind an opaque, internally locked handle.
//!
//! Threading: every call locks the handle's mutex, so calls on one handle from several
//! threads serialize (a submit from a camera thread waits for a running tick). Arrays
//! and mesh views the library returns stay valid until the same call is made again on
//! the handle (or the handle is destroyed), so read them on the thread that asked.
//! Lifetimes per call: `occlude_engine_drain_events` → next drain; `draw_list` → next
//! draw list; `merged_mesh` → next merged mesh; `sector_mesh` → next sector mesh.

use crate::engine_types::{
    OccludeDrawItem, OccludeEngineConfig, OccludeEngineEvent, OccludeSaveReport, OccludeTickReport,
};
use crate::ffi::{
    depth_samples, put, read_intrinsics, read_path, read_pose, read_sized, slice, write_sized, OccludeIntrinsics,
    OccludeMeshView, OccludeSectorKey, OccludeVec3,
};
use crate::reconstruction::OccludeMeshEventKind;
use crate::status::{copy_string_out, guard, invalid, panic_message, set_last_error, Fail, OccludeStatus};
use glam::Vec3;
use occlude_core::{export, DepthData, DepthFrame, Intrinsics, Mesh, PointCloud, SectorKey};
use occlude_engine::{CameraView, DeviceConfig, Engine, MeshEventKind};
use std::ffi::{c_char, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::sync::{Arc, Mutex};

/// Opaque engine handle: create with `occlude_engine_create` or `occlude_engine_load`,
/// free with `occlude_engine_destroy`. Internally locked (see the module docs).
pub struct OccludeEngine {
    inner: Mutex<EngineState>,
}

impl std::fmt::Debug for OccludeEngine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OccludeEngine").finish_non_exhaustive()
    }
}

/// Everything behind the lock: the engine and the arrays handed out to the caller
/// (with the meshes they point into, kept alive until the next call of the same kind).
pub(crate) struct EngineState {
    pub(crate) engine: Engine,
    poisoned: bool,
    /// Fallback reason of a GPU engine loaded from a file (the engine keeps the others).
    pub(crate) load_fallback: Option<String>,
    /// The configuration as asked for (backend, adapter), with its strings kept alive
    /// for `occlude_engine_config`.
    pub(crate) requested: OccludeEngineConfig,
    pub(crate) store_path: Option<CString>,
    pub(crate) adapter: Option<CString>,
    tick_errors: String,
    events: Vec<OccludeEngineEvent>,
    event_meshes: Vec<Arc<Mesh>>,
    draw: Vec<OccludeDrawItem>,
    draw_meshes: Vec<Arc<Mesh>>,
    merged: Mesh,
    sector: Option<Arc<Mesh>>,
}

// SAFETY: the raw pointers in `events` and `draw` are views into meshes this struct owns
// (`event_meshes`, `draw_meshes`: immutable `Arc<Mesh>`); Rust never dereferences them,
// and the struct is only reached through the handle's mutex. Everything else is `Send`.
unsafe impl Send for EngineState {}

impl EngineState {
    fn new(
        engine: Engine,
        load_fallback: Option<String>,
        requested: OccludeEngineConfig,
        device: Option<&DeviceConfig>,
    ) -> Self {
        let c = |s: Option<&str>| s.and_then(|s| CString::new(s).ok());
        EngineState {
            store_path: c(engine.config().store_path.as_ref().and_then(|p| p.to_str())),
            adapter: c(device.and_then(|d| d.adapter.as_deref())),
            engine,
            poisoned: false,
            load_fallback,
            requested,
            tick_errors: String::new(),
            events: Vec::new(),
            event_meshes: Vec::new(),
            draw: Vec::new(),
            draw_meshes: Vec::new(),
            merged: Mesh::default(),
            sector: None,
        }
    }
}

/// Run an export body on a locked engine; a panic poisons the handle.
///
/// # Safety
/// `handle` must be null or a live pointer from `occlude_engine_create` / `_load`.
pub(crate) unsafe fn with_engine(
    handle: *mut OccludeEngine,
    f: impl FnOnce(&mut EngineState) -> Result<(), Fail>,
) -> OccludeStatus {
    // SAFETY: the caller guarantees `handle` is null or valid; only shared access here.
    let Some(h) = (unsafe { handle.as_ref() }) else {
        set_last_error("engine handle is null".into());
        return OccludeStatus::InvalidArgument;
    };
    guard(|| {
        let mut st = h
            .inner
            .lock()
            .map_err(|_| Fail(OccludeStatus::Panic, "engine lock poisoned by an earlier panic; destroy it".into()))?;
        if st.poisoned {
            return Err(Fail(
                OccludeStatus::Panic,
                "engine is unusable after an internal error (panic); destroy it".into(),
            ));
        }
        match catch_unwind(AssertUnwindSafe(|| f(&mut st))) {
            Ok(r) => r,
            Err(p) => {
                st.poisoned = true;
                Err(Fail(OccludeStatus::Panic, format!("internal error (panic): {}", panic_message(&*p))))
            }
        }
    })
}

/// Build an engine (fresh or from a map file) and hand out its handle.
///
/// # Safety
/// `out` null or writable; `cfg` strings valid.
unsafe fn build(cfg: &OccludeEngineConfig, load: Option<&Path>, out: *mut *mut OccludeEngine) -> Result<(), Fail> {
    // SAFETY: caller's contract.
    let (config, device) = unsafe { cfg.to_rust() }?;
    let (engine, load_fallback) = match (&device, load) {
        (None, None) => (Engine::cpu(config)?, None),
        (Some(dev), None) => (Engine::gpu(config, dev)?.0, None),
        (None, Some(path)) => (Engine::load_cpu(path, config)?, None),
        (Some(dev), Some(path)) => {
            let (backend, reason) = occlude_engine::open_backend(&config, dev)?;
            (Engine::load(path, config, backend)?, reason)
        }
    };
    let state = EngineState::new(engine, load_fallback, *cfg, device.as_ref());
    let handle = Box::new(OccludeEngine { inner: Mutex::new(state) });
    // SAFETY: `out` checked non-null by the callers.
    unsafe { *out = Box::into_raw(handle) };
    Ok(())
}

/// Fill `*config` with the defaults (`EngineConfig::default()`, CPU backend). Set
/// `config->struct_size = sizeof *config` first; at most that many bytes are written.
///
/// # Safety
/// `config` null or valid for `config->struct_size` bytes.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_config_default(config: *mut OccludeEngineConfig) -> OccludeStatus {
    // SAFETY: caller's contract.
    guard(|| unsafe { write_sized(config, OccludeEngineConfig::defaults(), "config") })
}

/// Replace the map and fusion fields of `*config` (voxel size, sector size, truncation,
/// weights, depth range, weighting, allocation stride, carving, dynamic) by those a map
/// file was saved with; the other fields are kept. For `occlude_engine_load`.
///
/// # Safety
/// `path` a NUL-terminated string; `config` valid for `config->struct_size` bytes.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_config_from_map_file(
    path: *const c_char,
    config: *mut OccludeEngineConfig,
) -> OccludeStatus {
    guard(|| {
        // SAFETY: caller's contract.
        unsafe {
            let path = read_path(path, "path")?;
            let mut c = read_sized(config, OccludeEngineConfig::defaults(), "config")?;
            let (header, _) = occlude_engine::persist::read_map_file(&path)?;
            c.set_map(&header.map, &header.fusion);
            write_sized(config, c, "config")
        }
    })
}

/// Create an engine. `config` may be NULL for the defaults. With `backend = GPU` and no
/// usable adapter the engine runs on the CPU (see `occlude_engine_fallback_reason`).
/// On failure `*out` is NULL.
///
/// # Safety
/// `config` null or valid for its `struct_size`; `out` writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_create(
    config: *const OccludeEngineConfig,
    out: *mut *mut OccludeEngine,
) -> OccludeStatus {
    guard(|| {
        if out.is_null() {
            return Err(invalid("out is null"));
        }
        // SAFETY: caller's contract.
        unsafe {
            *out = std::ptr::null_mut();
            let cfg = if config.is_null() {
                OccludeEngineConfig::defaults()
            } else {
                read_sized(config, OccludeEngineConfig::defaults(), "config")?
            };
            build(&cfg, None, out)
        }
    })
}

/// Load a map file written by `occlude_engine_save` into a new engine. `config` NULL:
/// the defaults with the file's map and fusion settings; otherwise its map settings
/// must equal the file's (`occlude_engine_config_from_map_file` fills them) or the call
/// fails with `INVALID_CONFIG`. A corrupt or incompatible file is `FORMAT`. Sectors
/// arrive in the cold tiers and come back on `tick` as cameras approach them.
///
/// # Safety
/// `path` a NUL-terminated string; `config` null or valid; `out` writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_load(
    path: *const c_char,
    config: *const OccludeEngineConfig,
    out: *mut *mut OccludeEngine,
) -> OccludeStatus {
    guard(|| {
        if out.is_null() {
            return Err(invalid("out is null"));
        }
        // SAFETY: caller's contract.
        unsafe {
            *out = std::ptr::null_mut();
            let path = read_path(path, "path")?;
            let cfg = if config.is_null() {
                let (header, _) = occlude_engine::persist::read_map_file(&path)?;
                let mut c = OccludeEngineConfig::defaults();
                c.set_map(&header.map, &header.fusion);
                c
            } else {
                read_sized(config, OccludeEngineConfig::defaults(), "config")?
            };
            build(&cfg, Some(&path), out)
        }
    })
}

/// Destroy an engine (NULL is ignored): closes its store. Every array and mesh view it
/// returned becomes invalid. No other call may be running on it.
///
/// # Safety
/// `handle` null or from `occlude_engine_create` / `_load`, not destroyed before.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_destroy(handle: *mut OccludeEngine) -> OccludeStatus {
    guard(|| {
        if !handle.is_null() {
            // SAFETY: the pointer came from Box::into_raw in `build`.
            drop(unsafe { Box::from_raw(handle) });
        }
        Ok(())
    })
}

/// Build a depth frame the engine's queue owns (strided rows are packed).
///
/// # Safety
/// As the submit calls.
#[allow(clippy::too_many_arguments)]
unsafe fn frame<T: Copy>(
    depth: *const T,
    depth_bytes: usize,
    row_stride_bytes: usize,
    intrinsics: *const OccludeIntrinsics,
    world_from_camera: *const f64,
    timestamp_s: f64,
    camera_id: u32,
    wrap: impl FnOnce(Vec<T>) -> DepthData,
) -> Result<DepthFrame, Fail> {
    // SAFETY: caller's contract.
    unsafe {
        let k = read_intrinsics(intrinsics)?;
        let world_from_camera = read_pose(world_from_camera)?;
        let mut scratch = Vec::new();
        let data = depth_samples(depth, depth_bytes, row_stride_bytes, &k, &mut scratch)?.to_vec();
        Ok(DepthFrame { intrinsics: k, depth: wrap(data), world_from_camera, timestamp_s, camera_id })
    }
}

/// Queue a `uint16` z-depth image from camera `camera_id` (metres = value ×
/// `depth_scale_m`, 0 = invalid; layout as `occlude_integrate_depth_u16`: `depth_bytes`
/// readable, rows `row_stride_bytes` apart, 0 = packed). It is validated and copied
/// here (the buffer may be reused on return); on error nothing is queued. The camera's
/// pose takes effect at once (activation, priorities); the frame is fused by `tick`.
///
/// # Safety
/// `depth` valid for `depth_bytes` bytes, `world_from_camera` for 16 doubles.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn occlude_engine_submit_depth_u16(
    handle: *mut OccludeEngine,
    depth: *const u16,
    depth_bytes: usize,
    row_stride_bytes: usize,
    intrinsics: *const OccludeIntrinsics,
    depth_scale_m: f32,
    world_from_camera: *const f64,
    timestamp_s: f64,
    camera_id: u32,
) -> OccludeStatus {
    // SAFETY: caller's contract, forwarded.
    unsafe {
        with_engine(handle, |st| {
            let f = frame(
                depth,
                depth_bytes,
                row_stride_bytes,
                intrinsics,
                world_from_camera,
                timestamp_s,
                camera_id,
                |d| DepthData::U16 { data: d, scale_m: depth_scale_m },
            )?;
            Ok(st.engine.submit(f)?)
        })
    }
}

/// Queue a `float` z-depth image in metres (0, NaN, ±inf = invalid); rows
/// `row_stride_bytes` apart (0 = packed). Otherwise as `occlude_engine_submit_depth_u16`.
///
/// # Safety
/// As `occlude_engine_submit_depth_u16`.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn occlude_engine_submit_depth_f32(
    handle: *mut OccludeEngine,
    depth: *const f32,
    depth_bytes: usize,
    row_stride_bytes: usize,
    intrinsics: *const OccludeIntrinsics,
    world_from_camera: *const f64,
    timestamp_s: f64,
    camera_id: u32,
) -> OccludeStatus {
    // SAFETY: caller's contract, forwarded.
    unsafe {
        with_engine(handle, |st| {
            let f = frame(
                depth,
                depth_bytes,
                row_stride_bytes,
                intrinsics,
                world_from_camera,
                timestamp_s,
                camera_id,
                DepthData::F32,
            )?;
            Ok(st.engine.submit(f)?)
        })
    }
}

/// Queue `point_count` world points (`xyz`: 3 floats each, metres) measured from the
/// sensor at `origin` (3 floats), as sensor `camera_id` (its origin drives activation).
///
/// # Safety
/// `xyz` valid for `3 * point_count` floats, `origin` for 3.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_submit_points(
    handle: *mut OccludeEngine,
    xyz: *const f32,
    point_count: usize,
    origin: *const f32,
    timestamp_s: f64,
    camera_id: u32,
) -> OccludeStatus {
    // SAFETY: caller's contract, forwarded.
    unsafe {
        with_engine(handle, |st| {
            let n = point_count.checked_mul(3).ok_or_else(|| invalid("point_count overflows"))?;
            let src = slice(xyz, n, "xyz")?;
            let o = slice(origin, 3, "origin")?;
            let points = src.chunks_exact(3).map(|p| Vec3::new(p[0], p[1], p[2])).collect();
            let cloud = PointCloud { points, origin: Vec3::new(o[0], o[1], o[2]), timestamp_s };
            Ok(st.engine.submit_points(cloud, camera_id)?)
        })
    }
}

/// A camera view from C arguments (`far_m` 0 = the engine's fusion range).
///
/// # Safety
/// `intrinsics` null or readable, `world_from_camera` null or 16 doubles.
unsafe fn camera_view(
    camera_id: u32,
    intrinsics: *const OccludeIntrinsics,
    world_from_camera: *const f64,
    far_m: f32,
) -> Result<CameraView, Fail> {
    // SAFETY: caller's contract.
    let (intrinsics, pose): (Intrinsics, _) = unsafe { (read_intrinsics(intrinsics)?, read_pose(world_from_camera)?) };
    let far_m = match far_m {
        0.0 => f32::NAN, // the engine substitutes its fusion range
        f if f.is_finite() && f > 0.0 => f,
        f => return Err(invalid(format!("far_m must be 0 (default) or finite and > 0, got {f}"))),
    };
    Ok(CameraView { camera_id, intrinsics, pose, far_m })
}

/// Register or move a camera that does not submit frames (a render-only eye): it takes
/// part in activation, meshing priority and residency. `far_m` 0 = the fusion range.
///
/// # Safety
/// `intrinsics` readable, `world_from_camera` 16 doubles.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_set_camera(
    handle: *mut OccludeEngine,
    camera_id: u32,
    intrinsics: *const OccludeIntrinsics,
    world_from_camera: *const f64,
    far_m: f32,
) -> OccludeStatus {
    // SAFETY: caller's contract, forwarded.
    unsafe {
        with_engine(handle, |st| {
            st.engine.set_camera(camera_view(camera_id, intrinsics, world_from_camera, far_m)?);
            Ok(())
        })
    }
}

/// Forget a camera or point sensor (unknown ids are ignored).
///
/// # Safety
/// `handle` valid.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_remove_camera(handle: *mut OccludeEngine, camera_id: u32) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_engine(handle, |st| {
            st.engine.remove_camera(camera_id);
            Ok(())
        })
    }
}

/// One frame of engine work under `budget_ms` (`INFINITY`: all queued work): fuse
/// queued frames, enforce memory budgets, re-mesh dirty sectors by priority while the
/// predicted cost fits, move sectors between tiers. `report` may be NULL; otherwise set
/// its `struct_size` first. Problems that do not stop the tick (a frame with no valid
/// depth, a store error) are counted in `error_count` and read with
/// `occlude_engine_tick_errors`; a fail-over sets `failed_over`.
///
/// # Safety
/// `report` null or valid for its `struct_size`.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_tick(
    handle: *mut OccludeEngine,
    budget_ms: f64,
    report: *mut OccludeTickReport,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_engine(handle, |st| {
            if budget_ms.is_nan() || budget_ms < 0.0 {
                return Err(invalid(format!("budget_ms must be >= 0 (or INFINITY), got {budget_ms}")));
            }
            // Check the report before ticking, so a bad struct_size loses no work.
            if !report.is_null() {
                write_sized(report, OccludeTickReport::default(), "report")?;
            }
            let r = st.engine.tick(budget_ms);
            st.tick_errors = r.errors.iter().map(ToString::to_string).collect::<Vec<_>>().join("\n");
            if !report.is_null() {
                write_sized(report, OccludeTickReport::from(&r), "report")?;
            }
            Ok(())
        })
    }
}

/// The error texts of the last tick, one per line (empty when there were none); copied
/// as `occlude_last_error` copies.
///
/// # Safety
/// `buffer` null or valid for `capacity` bytes; `length_out` null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_tick_errors(
    handle: *mut OccludeEngine,
    buffer: *mut c_char,
    capacity: usize,
    length_out: *mut usize,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe { with_engine(handle, |st| copy_string_out(&st.tick_errors, buffer, capacity, length_out)) }
}

/// Take the mesh events produced since the last drain, oldest first (each is returned
/// once). `*events_out` points to `*count_out` events owned by the engine, with their
/// meshes read in place; all of it stays valid until the next
/// `occlude_engine_drain_events` on this handle or its destruction. Copy what you keep.
///
/// # Safety
/// Out pointers writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_drain_events(
    handle: *mut OccludeEngine,
    events_out: *mut *const OccludeEngineEvent,
    count_out: *mut usize,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_engine(handle, |st| {
            if events_out.is_null() || count_out.is_null() {
                return Err(invalid("events_out and count_out must not be null"));
            }
            let drained = st.engine.drain_events();
            st.events.clear();
            st.event_meshes.clear();
            for ev in drained {
                let mesh = ev.mesh.as_deref().map_or(OccludeMeshView::EMPTY, OccludeMeshView::of);
                if let Some(m) = ev.mesh {
                    st.event_meshes.push(m); // keeps `mesh`'s pointers alive
                }
                st.events.push(OccludeEngineEvent {
                    kind: match ev.kind {
                        MeshEventKind::Added => OccludeMeshEventKind::Added,
                        MeshEventKind::Updated => OccludeMeshEventKind::Updated,
                        MeshEventKind::Removed => OccludeMeshEventKind::Removed,
                    },
                    key: OccludeSectorKey::of(ev.key),
                    lod: u32::from(ev.lod),
                    evicted: u32::from(ev.evicted),
                    version: ev.version,
                    map_version: ev.map_version,
                    triangle_count: ev.triangles as u64,
                    bounds_min: OccludeVec3::from(ev.bounds.min),
                    bounds_max: OccludeVec3::from(ev.bounds.max),
                    mesh,
                });
            }
            *events_out = if st.events.is_empty() { std::ptr::null() } else { st.events.as_ptr() };
            *count_out = st.events.len();
            Ok(())
        })
    }
}

/// The sector meshes visible from a view (frustum-culled, nearest first): `*items_out`
/// points to `*count_out` items owned by the engine, valid until the next
/// `occlude_engine_draw_list` on this handle. `far_m` 0 = the fusion range.
///
/// # Safety
/// `intrinsics` readable, `world_from_camera` 16 doubles; out pointers writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_draw_list(
    handle: *mut OccludeEngine,
    intrinsics: *const OccludeIntrinsics,
    world_from_camera: *const f64,
    far_m: f32,
    items_out: *mut *const OccludeDrawItem,
    count_out: *mut usize,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_engine(handle, |st| {
            if items_out.is_null() || count_out.is_null() {
                return Err(invalid("items_out and count_out must not be null"));
            }
            let mut view = camera_view(u32::MAX, intrinsics, world_from_camera, far_m)?;
            if !view.far_m.is_finite() {
                let c = st.engine.config();
                view.far_m = c.fusion.max_depth_m + c.fusion.truncation_m(&c.map);
            }
            let items = st.engine.draw_list(&view);
            st.draw.clear();
            st.draw_meshes.clear();
            for it in items {
                st.draw.push(OccludeDrawItem {
                    key: OccludeSectorKey::of(it.key),
                    lod: u32::from(it.lod),
                    version: it.version,
                    distance_m: it.distance_m,
                    reserved: 0,
                    mesh: OccludeMeshView::of(&it.mesh),
                });
                st.draw_meshes.push(it.mesh);
            }
            *items_out = if st.draw.is_empty() { std::ptr::null() } else { st.draw.as_ptr() };
            *count_out = st.draw.len();
            Ok(())
        })
    }
}

/// Every current sector mesh merged in sector order (border vertices duplicated), read
/// in place; valid until the next `occlude_engine_merged_mesh` on this handle.
///
/// # Safety
/// `out` writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_merged_mesh(
    handle: *mut OccludeEngine,
    out: *mut OccludeMeshView,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_engine(handle, |st| {
            if out.is_null() {
                return Err(invalid("out is null"));
            }
            st.merged = st.engine.merged_mesh();
            *out = OccludeMeshView::of(&st.merged);
            Ok(())
        })
    }
}

/// One sector's current mesh, read in place (empty when it has none); valid until the
/// next `occlude_engine_sector_mesh` on this handle.
///
/// # Safety
/// `out` writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_sector_mesh(
    handle: *mut OccludeEngine,
    key: OccludeSectorKey,
    out: *mut OccludeMeshView,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_engine(handle, |st| {
            if out.is_null() {
                return Err(invalid("out is null"));
            }
            st.sector = st.engine.sector_mesh(key.core());
            *out = st.sector.as_deref().map_or(OccludeMeshView::EMPTY, OccludeMeshView::of);
            Ok(())
        })
    }
}

/// Copy sorted keys into a caller buffer; `BUFFER_SIZE` (nothing copied) when it is too
/// small, `*count_out` is the number of keys either way.
///
/// # Safety
/// `keys` valid for `capacity` writes; `count_out` null or writable.
unsafe fn copy_keys(
    v: Vec<SectorKey>,
    keys: *mut OccludeSectorKey,
    capacity: usize,
    count_out: *mut usize,
) -> Result<(), Fail> {
    // SAFETY: caller's contract.
    unsafe {
        put(count_out, v.len());
        if capacity < v.len() {
            return Err(Fail(OccludeStatus::BufferSize, format!("keys buffer holds {capacity}, need {}", v.len())));
        }
        if !v.is_empty() && keys.is_null() {
            return Err(invalid("keys is null"));
        }
        for (i, k) in v.into_iter().enumerate() {
            *keys.add(i) = OccludeSectorKey::of(k);
        }
    }
    Ok(())
}

/// Keys of the sectors that have a mesh, sorted (`keys` NULL with `capacity` 0 asks for
/// the count).
///
/// # Safety
/// `keys` valid for `capacity` writes; `count_out` null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_meshed_sectors(
    handle: *mut OccludeEngine,
    keys: *mut OccludeSectorKey,
    capacity: usize,
    count_out: *mut usize,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe { with_engine(handle, |st| copy_keys(st.engine.meshed_sectors(), keys, capacity, count_out)) }
}

/// Keys of the sectors evicted to the compressed RAM tier or the disk store, sorted.
///
/// # Safety
/// As `occlude_engine_meshed_sectors`.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_cold_sectors(
    handle: *mut OccludeEngine,
    keys: *mut OccludeSectorKey,
    capacity: usize,
    count_out: *mut usize,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe { with_engine(handle, |st| copy_keys(st.engine.cold_sectors(), keys, capacity, count_out)) }
}

/// Write the merged mesh; format from the extension (`.ply`, `.obj`, `.glb`).
///
/// # Safety
/// `path` a NUL-terminated string.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_export(handle: *mut OccludeEngine, path: *const c_char) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_engine(handle, |st| {
            let path = read_path(path, "path")?;
            Ok(export::save(&st.engine.merged_mesh(), &path)?)
        })
    }
}

/// Save the whole map (every tier) to a versioned, checksummed file, atomically. A frame
/// being fused in slices is finished first; queued frames are not part of the map (tick
/// first). `report` may be NULL.
///
/// # Safety
/// `path` a NUL-terminated string; `report` null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_save(
    handle: *mut OccludeEngine,
    path: *const c_char,
    report: *mut OccludeSaveReport,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_engine(handle, |st| {
            let path = read_path(path, "path")?;
            let r = st.engine.save(&path)?;
            put(report, OccludeSaveReport { sectors: r.sectors, bytes: r.bytes });
            Ok(())
        })
    }
}

// The handle may be shared between threads (the mutex serializes every call).
const _: fn() = || {
    fn shareable<T: Send + Sync>() {}
    shareable::<OccludeEngine>();
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn panic_poisons_engine() {
        let mut h = std::ptr::null_mut();
        // SAFETY: valid out pointer; handle used only here.
        unsafe {
            assert_eq!(occlude_engine_create(std::ptr::null(), &mut h), OccludeStatus::Ok);
            assert_eq!(with_engine(h, |_| panic!("inside")), OccludeStatus::Panic);
            assert!(crate::status::last_error_message().contains("inside"));
            let mut ticks = 0;
            assert_eq!(crate::occlude_engine_counters(h, &mut ticks, std::ptr::null_mut()), OccludeStatus::Panic);
            assert_eq!(occlude_engine_destroy(h), OccludeStatus::Ok);
        }
    }
}
