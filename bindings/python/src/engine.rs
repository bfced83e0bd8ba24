//! `occlude.Engine` over [`occlude_engine::Engine`]: a bounded input queue, `tick(budget)`
//! that fuses, re-meshes by priority and moves sectors between memory tiers, mesh events,
//! save / load.
//!
//! The Rust engine is `Send` but not `Sync`, so it lives in a `Mutex` (uncontended: one
//! Python object, one lock). Every call locks it with the GIL released and never holds it
//! while taking the GIL, so threads cannot deadlock. Each call into the engine runs under
//! `catch_unwind`: a panic never crosses into Python; it becomes `OccludeError` and the
//! engine (whose state may then be half-updated) refuses further calls.

use crate::{
    check_image, depth_scale_hint, map_fusion_items, mesh_arrays, parse_intrinsics, parse_pose, read_depth,
    read_points, to_py, BackendError, FormatError, InvalidConfig, IoError, OccludeError, PoseCheckMode, PoseGuard,
};
use glam::IVec3;
use numpy::{PyArray1, PyArray2, PyArrayMethods};
use occlude_core::keys::SectorKey;
use occlude_core::{export, DynamicConfig, FusionConfig, Intrinsics, MapConfig, Mesh, PointCloud, Weighting};
use occlude_engine::{BackPressure, CameraView, DeviceConfig, EngineConfig, EngineError, LodConfig, MeshEventKind};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};
use pyo3::IntoPyObjectExt;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::Mutex;

mod config;

use config::*;

const MIB: f64 = (1u64 << 20) as f64;

/// Why a call into the engine did not return normally.
enum Failure {
    /// The engine panicked (now or in an earlier call); its state cannot be trusted.
    Poisoned(String),
    /// `close()` has run.
    Closed,
}

fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

impl From<Failure> for PyErr {
    fn from(f: Failure) -> PyErr {
        match f {
            Failure::Poisoned(m) => OccludeError::new_err(m),
            Failure::Closed => OccludeError::new_err("the Engine is closed"),
        }
    }
}

/// Map an engine error to its Python exception (core errors as in `Reconstruction`).
fn engine_err(e: EngineError, store_path: Option<&PathBuf>) -> PyErr {
    let msg = e.to_string();
    match e {
        EngineError::Core(c) => to_py(c),
        EngineError::InvalidConfig(_) => InvalidConfig::new_err(msg),
        EngineError::Io { path, .. } => Python::attach(|py| {
            let err = IoError::new_err(msg);
            let _ = err.value(py).setattr("path", path.display().to_string());
            err
        }),
        EngineError::Store(_) => Python::attach(|py| {
            let err = IoError::new_err(msg);
            let path = store_path.map(|p| p.display().to_string()).unwrap_or_default();
            let _ = err.value(py).setattr("path", path);
            err
        }),
        EngineError::Format { what, .. } => Python::attach(|py| {
            let err = FormatError::new_err(msg);
            let _ = err.value(py).setattr("what", what);
            err
        }),
        EngineError::Backend { backend, .. } | EngineError::Device { backend, .. } => Python::attach(|py| {
            let err = BackendError::new_err(msg);
            let _ = err.value(py).setattr("backend", backend);
            err
        }),
    }
}

/// Run `f` without the GIL and under `catch_unwind`.
fn guarded<R: Send>(py: Python<'_>, f: impl FnOnce() -> R + Send) -> Result<R, Failure> {
    py.detach(|| {
        catch_unwind(AssertUnwindSafe(f)).map_err(|p| {
            Failure::Poisoned(format!("internal error (the engine is unusable now): {}", panic_message(&*p)))
        })
    })
}

fn key_of(k: (i32, i32, i32)) -> SectorKey {
    SectorKey(IVec3::new(k.0, k.1, k.2))
}

fn key_tuple(k: SectorKey) -> (i32, i32, i32) {
    (k.0.x, k.0.y, k.0.z)
}

/// A shared mesh copied into new numpy arrays `(vertices, faces, normals)`.
fn mesh_copy<'py>(py: Python<'py>, m: &Mesh) -> PyResult<Bound<'py, PyTuple>> {
    let nv = m.positions.len();
    let nt = m.indices.len() / 3;
    let v: Bound<'py, PyArray2<f32>> =
        PyArray1::from_slice(py, bytemuck::cast_slice::<_, f32>(&m.positions)).reshape([nv, 3])?;
    let f: Bound<'py, PyArray2<u32>> = PyArray1::from_slice(py, &m.indices).reshape([nt, 3])?;
    let n: Bound<'py, PyArray2<f32>> =
        PyArray1::from_slice(py, bytemuck::cast_slice::<_, f32>(&m.normals)).reshape([nv, 3])?;
    PyTuple::new(py, [v.into_any(), f.into_any(), n.into_any()])
}

/// A serde value (report structs) as Python dicts, lists and scalars.
fn json_to_py<'py>(py: Python<'py>, v: &serde_json::Value) -> PyResult<Bound<'py, PyAny>> {
    use serde_json::Value;
    Ok(match v {
        Value::Null => py.None().into_bound(py),
        Value::Bool(b) => b.into_bound_py_any(py)?,
        Value::Number(n) => match (n.as_u64(), n.as_i64()) {
            (Some(u), _) => u.into_bound_py_any(py)?,
            (None, Some(i)) => i.into_bound_py_any(py)?,
            _ => n.as_f64().unwrap_or(f64::NAN).into_bound_py_any(py)?,
        },
        Value::String(s) => s.into_bound_py_any(py)?,
        Value::Array(a) => {
            let l = PyList::empty(py);
            for x in a {
                l.append(json_to_py(py, x)?)?;
            }
            l.into_any()
        }
        Value::Object(o) => {
            let d = PyDict::new(py);
            for (k, x) in o {
                d.set_item(k, json_to_py(py, x)?)?;
            }
            d.into_any()
        }
    })
}

fn to_dict<'py>(py: Python<'py>, s: &impl serde::Serialize) -> PyResult<Bound<'py, PyAny>> {
    let v = serde_json::to_value(s).map_err(|e| OccludeError::new_err(format!("internal error: report: {e}")))?;
    json_to_py(py, &v)
}

/// One sector mesh change, as produced by `Engine.tick` and taken by `Engine.drain_events`.
#[pyclass(module = "occlude", frozen, get_all)]
#[derive(Debug)]
struct MeshEvent {
    /// `"added"` (first mesh, or again after removal / eviction), `"updated"` (replaced)
    /// or `"removed"` (gone: emptied, or evicted when `evicted` is true).
    kind: &'static str,
    /// Sector key `(x, y, z)`.
    key: (i32, i32, i32),
    /// Mesh revision of this sector, strictly increasing over the engine's life.
    version: u64,
    /// Map version of the sector the mesh was built from.
    map_version: u64,
    /// Level of detail (0 = full resolution).
    lod: u8,
    /// Sector box `((xmin, ymin, zmin), (xmax, ymax, zmax))`, metres.
    bounds: ((f32, f32, f32), (f32, f32, f32)),
    /// Triangles in the mesh (0 for removed).
    triangles: usize,
    /// For removed: the sector left for the RAM / disk tier (it comes back later).
    evicted: bool,
    /// Nx3 float32 vertices (`None` for removed).
    vertices: Option<Py<PyAny>>,
    /// Mx3 uint32 faces (`None` for removed).
    faces: Option<Py<PyAny>>,
    /// Nx3 float32 unit normals (`None` for removed).
    normals: Option<Py<PyAny>>,
}

#[pymethods]
impl MeshEvent {
    /// `(vertices, faces, normals)`, or `None` for removed.
    #[getter]
    fn mesh<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyTuple>>> {
        match (&self.vertices, &self.faces, &self.normals) {
            (Some(v), Some(f), Some(n)) => {
                Ok(Some(PyTuple::new(py, [v.clone_ref(py), f.clone_ref(py), n.clone_ref(py)])?))
            }
            _ => Ok(None),
        }
    }

    /// This event's mesh as a `trimesh.Trimesh`; `ValueError` for removed events.
    fn to_trimesh<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let mesh = self.mesh(py)?.ok_or_else(|| {
            pyo3::exceptions::PyValueError::new_err("a removed event has no mesh (check ev.kind first)")
        })?;
        crate::convert(py, "to_trimesh", mesh)
    }

    /// This event's mesh as an `open3d.geometry.TriangleMesh`; `ValueError` for removed events.
    fn to_open3d<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let mesh = self.mesh(py)?.ok_or_else(|| {
            pyo3::exceptions::PyValueError::new_err("a removed event has no mesh (check ev.kind first)")
        })?;
        crate::convert(py, "to_open3d", mesh)
    }

    fn __repr__(&self) -> String {
        format!(
            "MeshEvent(kind={:?}, key={:?}, version={}, lod={}, triangles={}{})",
            self.kind,
            self.key,
            self.version,
            self.lod,
            self.triangles,
            if self.evicted { ", evicted=True" } else { "" }
        )
    }
}

/// The real-time engine: submit depth frames and point clouds from any number of cameras,
/// `tick(budget_ms)` once per frame, consume mesh events.
///
/// Configuration is keyword-only and mirrors the Rust defaults (`EngineConfig::default()`,
/// see `Engine.defaults()`).
#[pyclass(name = "Engine", module = "occlude")]
#[derive(Debug)]
struct PyEngine {
    /// `None` once `close()` has run.
    inner: Mutex<Option<occlude_engine::Engine>>,
    /// Watches submitted depth frames for `camera_from_world` poses.
    pose_guard: Mutex<PoseGuard>,
    /// Requested backend and device (for `config()`).
    requested: String,
    device: DeviceConfig,
    fallback_reason: Option<String>,
}

impl PyEngine {
    /// Lock the engine and run `f` without the GIL and under `catch_unwind`.
    fn with<R: Send>(&self, py: Python<'_>, f: impl FnOnce(&mut occlude_engine::Engine) -> R + Send) -> PyResult<R> {
        let inner = &self.inner;
        let r = guarded(py, || {
            let mut g = inner.lock().map_err(|_| {
                Failure::Poisoned("the engine is unusable after an earlier internal error (a panic)".into())
            })?;
            match g.as_mut() {
                Some(engine) => Ok::<R, Failure>(f(engine)),
                None => Err(Failure::Closed),
            }
        })?;
        Ok(r?)
    }

    fn err(&self, py: Python<'_>, e: EngineError) -> PyErr {
        let path = self.with(py, |e| e.config().store_path.clone()).ok().flatten();
        engine_err(e, path.as_ref())
    }

    fn build(py: Python<'_>, kw: &Kw, config: EngineConfig, load: Option<PathBuf>) -> PyResult<Self> {
        let device = kw.gpu()?;
        let store = config.store_path.clone();
        let made = guarded(py, move || -> Result<(occlude_engine::Engine, Option<String>), EngineError> {
            match (device, load) {
                (None, None) => Ok((occlude_engine::Engine::cpu(config)?, None)),
                (Some(dev), None) => occlude_engine::Engine::gpu(config, &dev),
                (None, Some(path)) => Ok((occlude_engine::Engine::load_cpu(&path, config)?, None)),
                (Some(dev), Some(path)) => {
                    let (backend, reason) = occlude_engine::open_backend(&config, &dev)?;
                    Ok((occlude_engine::Engine::load(&path, config, backend)?, reason))
                }
            }
        })?;
        let (engine, fallback_reason) = made.map_err(|e| engine_err(e, store.as_ref()))?;
        Ok(PyEngine {
            inner: Mutex::new(Some(engine)),
            pose_guard: Mutex::new(PoseGuard::new(kw.pose_check)),
            requested: kw.backend.clone(),
            device: kw.gpu()?.unwrap_or_default(),
            fallback_reason,
        })
    }
}

#[pymethods]
impl PyEngine {
    #[new]
    #[pyo3(signature = (*, voxel_size=0.02, sector_bricks=8, truncation_voxels=4.0, max_weight=64.0,
        min_weight_for_mesh=1.0, max_depth=5.0, min_depth=0.1, depth_weighting=false, allocation_stride=4,
        carve_weight=0.0, dynamic=false, back_pressure="coalesce_per_camera", queue_limit=2,
        active_range=8.0, range_hysteresis=1.0, near_range=3.0, ram_budget_mb=1024.0, gpu_budget_mb=1024.0,
        ram_cache_mb=64.0, store_path=None, max_residency_moves_per_tick=16, cost_ewma_alpha=0.25,
        initial_mesh_ms_per_brick=0.02, cost_model_learning=true, budget_margin=0.1, slice_fusion=true,
        fusion_share=0.7, fail_over_to_cpu=true, gpu_mirror_every_ticks=8, lod=false,
        lod_distances=(3.0, 6.0), lod_leave_factor=0.9, backend="cpu", adapter=None,
        forbid_cpu_adapter=false, pose_check="warn"))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        voxel_size: f32,
        sector_bricks: i32,
        truncation_voxels: f32,
        max_weight: f32,
        min_weight_for_mesh: f32,
        max_depth: f32,
        min_depth: f32,
        depth_weighting: bool,
        allocation_stride: u32,
        carve_weight: f32,
        dynamic: bool,
        back_pressure: &str,
        queue_limit: usize,
        active_range: f32,
        range_hysteresis: f32,
        near_range: f32,
        ram_budget_mb: f64,
        gpu_budget_mb: f64,
        ram_cache_mb: f64,
        store_path: Option<PathBuf>,
        max_residency_moves_per_tick: usize,
        cost_ewma_alpha: f64,
        initial_mesh_ms_per_brick: f64,
        cost_model_learning: bool,
        budget_margin: f64,
        slice_fusion: bool,
        fusion_share: f64,
        fail_over_to_cpu: bool,
        gpu_mirror_every_ticks: u32,
        lod: bool,
        lod_distances: (f32, f32),
        lod_leave_factor: f32,
        backend: &str,
        adapter: Option<String>,
        forbid_cpu_adapter: bool,
        pose_check: &str,
    ) -> PyResult<Self> {
        let kw = Kw {
            voxel_size: Some(voxel_size),
            sector_bricks: Some(sector_bricks),
            truncation_voxels: Some(truncation_voxels),
            max_weight: Some(max_weight),
            min_weight_for_mesh: Some(min_weight_for_mesh),
            max_depth: Some(max_depth),
            min_depth: Some(min_depth),
            depth_weighting: Some(depth_weighting),
            allocation_stride: Some(allocation_stride),
            carve_weight: Some(carve_weight),
            dynamic: Some(dynamic),
            back_pressure: back_pressure.to_string(),
            queue_limit,
            active_range,
            range_hysteresis,
            near_range,
            ram_budget_mb,
            gpu_budget_mb,
            ram_cache_mb,
            store_path,
            max_residency_moves_per_tick,
            cost_ewma_alpha,
            initial_mesh_ms_per_brick,
            cost_model_learning,
            budget_margin,
            slice_fusion,
            fusion_share,
            fail_over_to_cpu,
            gpu_mirror_every_ticks,
            lod,
            lod_distances,
            lod_leave_factor,
            backend: backend.to_string(),
            adapter,
            forbid_cpu_adapter,
            pose_check: PoseCheckMode::parse(pose_check)?,
        };
        let config = kw.config(MapConfig::default(), FusionConfig::default())?;
        Self::build(py, &kw, config, None)
    }

    /// Load a map file written by `save` into a fresh engine. Map and fusion settings left
    /// as `None` come from the file (a `voxel_size` / `sector_bricks` different from the
    /// file's raises `InvalidConfig`); the others default as in the constructor. Sectors
    /// arrive in the cold tiers and come back (on `tick`) as cameras approach them: call
    /// `set_camera` or `submit_depth`.
    #[staticmethod]
    #[pyo3(signature = (path, *, voxel_size=None, sector_bricks=None, truncation_voxels=None, max_weight=None,
        min_weight_for_mesh=None, max_depth=None, min_depth=None, depth_weighting=None, allocation_stride=None,
        carve_weight=None, dynamic=None, back_pressure="coalesce_per_camera", queue_limit=2,
        active_range=8.0, range_hysteresis=1.0, near_range=3.0, ram_budget_mb=1024.0, gpu_budget_mb=1024.0,
        ram_cache_mb=64.0, store_path=None, max_residency_moves_per_tick=16, cost_ewma_alpha=0.25,
        initial_mesh_ms_per_brick=0.02, cost_model_learning=true, budget_margin=0.1, slice_fusion=true,
        fusion_share=0.7, fail_over_to_cpu=true, gpu_mirror_every_ticks=8, lod=false,
        lod_distances=(3.0, 6.0), lod_leave_factor=0.9, backend="cpu", adapter=None,
        forbid_cpu_adapter=false, pose_check="warn"))]
    #[allow(clippy::too_many_arguments)]
    fn load(
        py: Python<'_>,
        path: PathBuf,
        voxel_size: Option<f32>,
        sector_bricks: Option<i32>,
        truncation_voxels: Option<f32>,
        max_weight: Option<f32>,
        min_weight_for_mesh: Option<f32>,
        max_depth: Option<f32>,
        min_depth: Option<f32>,
        depth_weighting: Option<bool>,
        allocation_stride: Option<u32>,
        carve_weight: Option<f32>,
        dynamic: Option<bool>,
        back_pressure: &str,
        queue_limit: usize,
        active_range: f32,
        range_hysteresis: f32,
        near_range: f32,
        ram_budget_mb: f64,
        gpu_budget_mb: f64,
        ram_cache_mb: f64,
        store_path: Option<PathBuf>,
        max_residency_moves_per_tick: usize,
        cost_ewma_alpha: f64,
        initial_mesh_ms_per_brick: f64,
        cost_model_learning: bool,
        budget_margin: f64,
        slice_fusion: bool,
        fusion_share: f64,
        fail_over_to_cpu: bool,
        gpu_mirror_every_ticks: u32,
        lod: bool,
        lod_distances: (f32, f32),
        lod_leave_factor: f32,
        backend: &str,
        adapter: Option<String>,
        forbid_cpu_adapter: bool,
        pose_check: &str,
    ) -> PyResult<Self> {
        let kw = Kw {
            voxel_size,
            sector_bricks,
            truncation_voxels,
            max_weight,
            min_weight_for_mesh,
            max_depth,
            min_depth,
            depth_weighting,
            allocation_stride,
            carve_weight,
            dynamic,
            back_pressure: back_pressure.to_string(),
            queue_limit,
            active_range,
            range_hysteresis,
            near_range,
            ram_budget_mb,
            gpu_budget_mb,
            ram_cache_mb,
            store_path,
            max_residency_moves_per_tick,
            cost_ewma_alpha,
            initial_mesh_ms_per_brick,
            cost_model_learning,
            budget_margin,
            slice_fusion,
            fusion_share,
            fail_over_to_cpu,
            gpu_mirror_every_ticks,
            lod,
            lod_distances,
            lod_leave_factor,
            backend: backend.to_string(),
            adapter,
            forbid_cpu_adapter,
            pose_check: PoseCheckMode::parse(pose_check)?,
        };
        // Settings left as None come from the file's header (the loader reads and verifies
        // the file again before it builds anything).
        let (map, fusion) = if kw.map_fusion_complete() {
            (MapConfig::default(), FusionConfig::default())
        } else {
            let header_path = path.clone();
            let header = guarded(py, move || occlude_engine::persist::read_map_header(&header_path))?
                .map_err(|e| engine_err(e.into(), None))?;
            (header.map, header.fusion)
        };
        let config = kw.config(map, fusion)?;
        Self::build(py, &kw, config, Some(path))
    }

    /// The Rust defaults (`EngineConfig::default()`, `DeviceConfig::default()`, the CPU
    /// backend) under the constructor's keyword names; budgets in MiB.
    #[staticmethod]
    fn defaults(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
        config_dict(py, &EngineConfig::default(), "cpu", &DeviceConfig::default(), PoseCheckMode::Warn)
    }

    /// `EngineConfig::default()` as serde writes it (Rust field names), for the test that
    /// checks every Rust field has a keyword.
    #[staticmethod]
    fn _rust_default_config(py: Python<'_>) -> PyResult<Bound<'_, PyAny>> {
        to_dict(py, &EngineConfig::default())
    }

    /// The effective configuration under the constructor's keyword names (`backend` is the
    /// one asked for; the `backend` property says which one runs).
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let c = self.with(py, |e| e.config().clone())?;
        let mode = self.pose_guard.lock().map(|g| g.mode).unwrap_or(PoseCheckMode::Warn);
        config_dict(py, &c, &self.requested, &self.device, mode)
    }

    /// Queue one z-depth image (HxW `uint16` with `depth_scale` metres per unit, default
    /// 0.001, or `float32` metres; other dtypes are converted) from camera `camera_id`
    /// with `world_from_camera` (4x4). `intrinsics` and `image_size` as in
    /// `Reconstruction.integrate_depth`. Validated here: on error nothing is queued and the
    /// engine is unchanged. The camera's pose takes effect at once (activation, priorities).
    #[pyo3(signature = (depth, intrinsics, world_from_camera, depth_scale=None, *, camera_id=0, timestamp=0.0,
        image_size=None))]
    #[allow(clippy::too_many_arguments)]
    fn submit_depth(
        &self,
        py: Python<'_>,
        depth: &Bound<'_, PyAny>,
        intrinsics: &Bound<'_, PyAny>,
        world_from_camera: &Bound<'_, PyAny>,
        depth_scale: Option<f32>,
        camera_id: u32,
        timestamp: f64,
        image_size: Option<(usize, usize)>,
    ) -> PyResult<()> {
        let k = parse_intrinsics(py, intrinsics)?;
        let pose = parse_pose(py, world_from_camera)?;
        // The queue keeps the frame until a tick fuses it, so its samples are copied
        // once into a buffer the frame owns.
        let (data, w, h, _) = read_depth(py, depth, depth_scale, &mut Vec::new(), &mut Vec::new())?;
        check_image(py, &k, image_size, w, h)?;
        let frame = crate::depth_frame(data, w, h, k.k, pose, timestamp, camera_id)?;
        {
            let mut guard = self
                .pose_guard
                .lock()
                .map_err(|_| OccludeError::new_err("the pose check is unusable after an earlier panic"))?;
            guard.observe(py, &frame.view())?;
        }
        // Queued frames are validated on submit, so "no valid depth" surfaces here.
        self.with(py, move |e| e.submit(frame))?
            .map_err(|e| self.err(py, e))
            .map_err(|e| depth_scale_hint(e, py, depth_scale))
    }

    /// Close the engine: the store's writer thread finishes its queued writes and the
    /// files close. Every later call raises `OccludeError`; closing twice is harmless.
    /// `with occlude.Engine(...) as e:` closes on leaving the block.
    fn close(&self, py: Python<'_>) -> PyResult<()> {
        let inner = &self.inner;
        guarded(py, || {
            // A poisoned lock still holds the engine: take it so its threads and files close.
            let mut g = inner.lock().unwrap_or_else(|p| p.into_inner());
            drop(g.take());
        })?;
        Ok(())
    }

    /// True once `close()` has run.
    #[getter]
    fn closed(&self) -> bool {
        self.inner.lock().map(|g| g.is_none()).unwrap_or(false)
    }

    fn __enter__(slf: Py<Self>) -> Py<Self> {
        slf
    }

    #[pyo3(signature = (*_exc))]
    fn __exit__(&self, py: Python<'_>, _exc: &Bound<'_, PyTuple>) -> PyResult<bool> {
        self.close(py)?;
        Ok(false)
    }

    /// The merged mesh as a `trimesh.Trimesh` (needs `pip install trimesh`).
    fn to_trimesh<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let mesh = self.merged_mesh(py)?;
        crate::convert(py, "to_trimesh", mesh)
    }

    /// The merged mesh as an `open3d.geometry.TriangleMesh` (needs `pip install open3d`).
    fn to_open3d<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let mesh = self.merged_mesh(py)?;
        crate::convert(py, "to_open3d", mesh)
    }

    /// Queue an Nx3 point cloud (world frame, metres) measured from the sensor `origin`,
    /// as sensor `camera_id` (its origin drives activation like a camera's position).
    #[pyo3(signature = (points, origin, *, camera_id=0, timestamp=0.0))]
    fn submit_points(
        &self,
        py: Python<'_>,
        points: &Bound<'_, PyAny>,
        origin: &Bound<'_, PyAny>,
        camera_id: u32,
        timestamp: f64,
    ) -> PyResult<()> {
        let origin = crate::parse_vec3(py, origin, "origin")?;
        let mut pts = Vec::new();
        read_points(py, points, &mut pts)?;
        let cloud = PointCloud { points: pts, origin, timestamp_s: timestamp };
        self.with(py, move |e| e.submit_points(cloud, camera_id))?.map_err(|e| self.err(py, e))
    }

    /// Register or move a camera that does not submit frames (e.g. a render-only eye):
    /// it takes part in activation, meshing priority and residency. `image_size` is
    /// `(width, height)`; `far` (metres) defaults to the fusion range.
    #[pyo3(signature = (camera_id, *, intrinsics, image_size, world_from_camera, far=None))]
    fn set_camera(
        &self,
        py: Python<'_>,
        camera_id: u32,
        intrinsics: &Bound<'_, PyAny>,
        image_size: (u32, u32),
        world_from_camera: &Bound<'_, PyAny>,
        far: Option<f32>,
    ) -> PyResult<()> {
        let [fx, fy, cx, cy] = parse_intrinsics(py, intrinsics)?.k;
        let intrinsics = Intrinsics {
            width: image_size.0,
            height: image_size.1,
            fx: fx as f32,
            fy: fy as f32,
            cx: cx as f32,
            cy: cy as f32,
        };
        intrinsics.validate().map_err(to_py)?;
        let pose = parse_pose(py, world_from_camera)?;
        let far_m = match far {
            None => f32::NAN, // the engine substitutes its fusion range
            Some(f) if f.is_finite() && f > 0.0 => f,
            Some(f) => {
                return Err(InvalidConfig::new_err(format!("invalid config: far must be finite and > 0, got {f}")))
            }
        };
        self.with(py, move |e| e.set_camera(CameraView { camera_id, intrinsics, pose, far_m }))
    }

    /// Forget a camera (or point sensor).
    fn remove_camera(&self, py: Python<'_>, camera_id: u32) -> PyResult<()> {
        self.with(py, move |e| e.remove_camera(camera_id))
    }

    /// One frame of engine work under `budget_ms` (`math.inf`: all queued work): fuse the
    /// queued frames, enforce memory budgets, re-mesh dirty sectors by priority while the
    /// predicted cost fits, move sectors between tiers. Returns the report as a dict
    /// (the fields of the Rust `TickReport`; `memory` and `lod` nested). Frames replaced by
    /// coalescing count as `frames_dropped`.
    #[pyo3(signature = (budget_ms=f64::INFINITY))]
    fn tick<'py>(&self, py: Python<'py>, budget_ms: f64) -> PyResult<Bound<'py, PyAny>> {
        if budget_ms.is_nan() || budget_ms < 0.0 {
            return Err(InvalidConfig::new_err(format!(
                "invalid config: budget_ms must be >= 0 (or math.inf), got {budget_ms}"
            )));
        }
        let r = self.with(py, move |e| e.tick(budget_ms))?;
        let d = to_dict(py, &r)?;
        d.set_item("budget_ms", budget_ms)?; // JSON has no infinity
        Ok(d)
    }

    /// Take the mesh events produced so far, oldest first (each is returned once).
    /// Meshes are copied into new numpy arrays.
    fn drain_events<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let events = self.with(py, |e| e.drain_events())?;
        let out = PyList::empty(py);
        for ev in events {
            let (vertices, faces, normals) = match &ev.mesh {
                Some(m) => {
                    let t = mesh_copy(py, m)?;
                    (Some(t.get_item(0)?.unbind()), Some(t.get_item(1)?.unbind()), Some(t.get_item(2)?.unbind()))
                }
                None => (None, None, None),
            };
            let b = ev.bounds;
            let e = MeshEvent {
                kind: match ev.kind {
                    MeshEventKind::Added => "added",
                    MeshEventKind::Updated => "updated",
                    MeshEventKind::Removed => "removed",
                },
                key: key_tuple(ev.key),
                version: ev.version,
                map_version: ev.map_version,
                lod: ev.lod,
                bounds: ((b.min.x, b.min.y, b.min.z), (b.max.x, b.max.y, b.max.z)),
                triangles: ev.triangles,
                evicted: ev.evicted,
                vertices,
                faces,
                normals,
            };
            out.append(Bound::new(py, e)?)?;
        }
        Ok(out)
    }

    /// Every current sector mesh merged, in sector order (border vertices are duplicated,
    /// not welded): `(vertices Nx3 float32, faces Mx3 uint32, normals Nx3 float32)`.
    fn merged_mesh<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        let m = self.with(py, |e| e.merged_mesh())?;
        mesh_arrays(py, m)
    }

    /// One sector's current mesh (copied), or `None` when it has none.
    fn sector_mesh<'py>(&self, py: Python<'py>, key: (i32, i32, i32)) -> PyResult<Option<Bound<'py, PyTuple>>> {
        match self.with(py, move |e| e.sector_mesh(key_of(key)))? {
            Some(m) => Ok(Some(mesh_copy(py, &m)?)),
            None => Ok(None),
        }
    }

    /// Keys of the sectors that currently have a mesh, sorted.
    fn meshed_sectors(&self, py: Python<'_>) -> PyResult<Vec<(i32, i32, i32)>> {
        Ok(self.with(py, |e| e.meshed_sectors())?.into_iter().map(key_tuple).collect())
    }

    /// Keys of the sectors evicted to the compressed RAM tier or the disk store, sorted.
    fn cold_sectors(&self, py: Python<'_>) -> PyResult<Vec<(i32, i32, i32)>> {
        Ok(self.with(py, |e| e.cold_sectors())?.into_iter().map(key_tuple).collect())
    }

    /// Write the merged mesh; format from the extension (`.ply`, `.obj`, `.glb`).
    fn export(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        self.with(py, move |e| export::save(&e.merged_mesh(), &path))?.map_err(to_py)
    }

    /// Save the whole map (every tier) to a versioned, checksummed file, atomically.
    /// Queued frames are not part of the map: tick first. Returns `{"sectors", "bytes"}`.
    fn save<'py>(&self, py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyAny>> {
        let r = self.with(py, move |e| e.save(&path))?.map_err(|e| self.err(py, e))?;
        to_dict(py, &r)
    }

    /// Bytes by kind and sectors per tier (the Rust `EngineMemory`).
    fn memory<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let m = self.with(py, |e| e.memory())?;
        to_dict(py, &m)
    }

    /// Totals over the engine's life (the Rust `EngineTotals`).
    fn totals<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let t = self.with(py, |e| e.totals())?;
        to_dict(py, &t)
    }

    /// Percentiles of the last 4096 tick durations, ms: `{"p50", "p95", "p99", "max", "count"}`.
    fn tick_timings<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let p = self.with(py, |e| e.tick_percentiles())?;
        let d = PyDict::new(py);
        d.set_item("p50", p.p50)?;
        d.set_item("p95", p.p95)?;
        d.set_item("p99", p.p99)?;
        d.set_item("max", p.max)?;
        d.set_item("count", p.count)?;
        Ok(d)
    }

    /// Order-independent digest of the whole map (all tiers): equal digests mean
    /// bit-identical maps.
    fn content_digest(&self, py: Python<'_>) -> PyResult<u64> {
        self.with(py, |e| e.content_digest())?.map_err(|e| self.err(py, e))
    }

    /// The backend that runs: `"cpu"` or `"gpu"`.
    #[getter]
    fn backend(&self, py: Python<'_>) -> PyResult<&'static str> {
        self.with(py, |e| e.backend().name())
    }
    /// Why `backend="gpu"` runs on the CPU backend (`None`: it does not, or none was asked).
    #[getter]
    fn fallback_reason(&self) -> Option<String> {
        self.fallback_reason.clone()
    }
    /// Ticks run so far.
    #[getter]
    fn ticks(&self, py: Python<'_>) -> PyResult<u64> {
        self.with(py, |e| e.ticks())
    }
    /// Inputs waiting for the next tick.
    #[getter]
    fn queued(&self, py: Python<'_>) -> PyResult<usize> {
        self.with(py, |e| e.queued())
    }
    /// Voxel edge, metres.
    #[getter]
    fn voxel_size(&self, py: Python<'_>) -> PyResult<f32> {
        self.with(py, |e| e.config().map.voxel_size_m)
    }

    /// Test hook: panic inside the engine lock (checks that no panic reaches Python).
    fn _panic_for_tests(&self, py: Python<'_>) -> PyResult<()> {
        self.with(py, |_| panic!("panic requested by a test"))
    }

    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        let (name, vs, ticks, sectors) =
            self.with(py, |e| (e.backend().name(), e.config().map.voxel_size_m, e.ticks(), e.meshed_sectors().len()))?;
        Ok(format!("Engine(backend={name:?}, voxel_size={vs}, ticks={ticks}, meshed_sectors={sectors})"))
    }
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyEngine>()?;
    m.add_class::<MeshEvent>()?;
    Ok(())
}
