//! Python bindings for Occlude: `occlude.Reconstruction` over
//! [`occlude_core::Reconstruction`], `occlude.Engine` over [`occlude_engine::Engine`]
//! (see `engine.rs`), numpy arrays in and out, and a Python exception hierarchy carrying
//! the Rust error messages.
//!
//! Input arrays are read in place through `PyReadonlyArray` (any strides, no
//! Python-side copy) whenever their dtype is one the core takes (`uint16` or `float32`
//! depth, `float32`/`float64` points); other dtypes are converted once with
//! `numpy.asarray`. Output arrays take ownership of the Rust vectors without copying.

use glam::Vec3;
use numpy::{PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use occlude_core::{
    export, DepthData, DepthSamples, DepthView, Error, FusionConfig, MapConfig, PointCloud, SectorKey, Weighting,
};
use occlude_gpu::{BackendPreference, DeviceConfig};
use pyo3::exceptions::{PyException, PyUserWarning};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};

pyo3::create_exception!(occlude, OccludeError, PyException, "Base class of every error raised by occlude.");
pyo3::create_exception!(occlude, InvalidPose, OccludeError, "A pose was not a finite rigid 4x4 transform.");
pyo3::create_exception!(occlude, InvalidIntrinsics, OccludeError, "Intrinsics were unusable (focal length, size).");
pyo3::create_exception!(occlude, BufferSizeError, OccludeError, "An array had the wrong shape or size.");
pyo3::create_exception!(occlude, NoValidDepth, OccludeError, "A depth frame had no usable depth at all.");
pyo3::create_exception!(occlude, InvalidConfig, OccludeError, "A configuration value was out of range.");
pyo3::create_exception!(occlude, InvalidPointCloud, OccludeError, "A point cloud had non-finite values.");
pyo3::create_exception!(occlude, IoError, OccludeError, "Reading or writing a file failed.");
pyo3::create_exception!(occlude, FormatError, OccludeError, "A map file or stored sector is corrupt or incompatible.");
pyo3::create_exception!(occlude, BackendError, OccludeError, "The fusion backend failed (e.g. a GPU device was lost).");
pyo3::create_exception!(
    occlude,
    PoseWarning,
    PyUserWarning,
    "The depth agrees better with the poses inverted: they look like camera_from_world."
);
pyo3::create_exception!(
    occlude,
    IntrinsicsWarning,
    PyUserWarning,
    "The principal point is far from the depth array's centre (transposed array or another resolution?)."
);

mod engine;
mod input;
mod queries;

use input::*;

/// Map a core error to its Python exception; the message is the Rust `Display` text and
/// structured fields become attributes (`what`/`got`/`expected`, `pixels`, `path`,
/// `backend`).
fn to_py(e: Error) -> PyErr {
    let msg = e.to_string();
    Python::attach(|py| {
        let err = match &e {
            Error::InvalidPose(_) => InvalidPose::new_err(msg),
            Error::InvalidIntrinsics(_) => InvalidIntrinsics::new_err(msg),
            Error::BufferSize { .. } => BufferSizeError::new_err(msg),
            Error::NoValidDepth { .. } => NoValidDepth::new_err(msg),
            Error::InvalidConfig(_) => InvalidConfig::new_err(msg),
            Error::InvalidPointCloud(_) => InvalidPointCloud::new_err(msg),
            Error::Io { .. } => IoError::new_err(msg),
            Error::InvalidSector(_) => FormatError::new_err(msg),
            Error::Device { .. } | Error::Backend { .. } => BackendError::new_err(msg),
        };
        let value = err.value(py);
        // Attribute setting on a fresh exception instance cannot fail in practice; if it
        // did, the exception still carries the message.
        let _ = match &e {
            Error::BufferSize { what, got, expected } => value
                .setattr("what", *what)
                .and_then(|_| value.setattr("got", *got))
                .and_then(|_| value.setattr("expected", *expected)),
            Error::NoValidDepth { pixels } => value.setattr("pixels", *pixels),
            Error::Io { path, .. } => value.setattr("path", path.as_str()),
            Error::Device { backend, .. } | Error::Backend { backend, .. } => value.setattr("backend", *backend),
            _ => Ok(()),
        };
        err
    })
}

/// A TSDF reconstruction: fuse depth frames or point clouds, then mesh.
///
/// All configuration is keyword-only and mirrors the Rust defaults
/// (`MapConfig::default()`, `FusionConfig::default()`).
#[pyclass(module = "occlude")]
struct Reconstruction {
    inner: occlude_core::Reconstruction,
    /// The backend asked for (`config()`), and why a GPU request runs on the CPU.
    requested: BackendPreference,
    /// The adapter name substring asked for (`config()`).
    adapter: Option<String>,
    fallback_reason: Option<String>,
    /// Reused depth buffers, so steady-state frames do not allocate.
    u16_buf: Vec<u16>,
    f32_buf: Vec<f32>,
    points_buf: Vec<Vec3>,
    colour_buf: Vec<u8>,
    /// Watches depth frames for `camera_from_world` poses.
    pose_guard: PoseGuard,
}

impl std::fmt::Debug for Reconstruction {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Reconstruction").field("frames", &self.inner.frames()).finish_non_exhaustive()
    }
}

/// Depth extracted from a numpy array.
enum Depth {
    U16,
    F32,
}

/// The backend `backend` (and `adapter`) ask for, through the one GPU-or-CPU rule.
fn open_recon_backend(
    map: MapConfig,
    fusion: FusionConfig,
    backend: &str,
    adapter: Option<String>,
) -> PyResult<(BackendPreference, Box<dyn occlude_core::Backend>, Option<String>)> {
    let pref: BackendPreference = backend.parse().map_err(to_py)?;
    let device = DeviceConfig { adapter, ..Default::default() };
    let (b, reason) = occlude_gpu::open_backend(map, fusion, pref, &device).map_err(to_py)?;
    Ok((pref, b, reason))
}

impl Reconstruction {
    fn wrap(
        inner: occlude_core::Reconstruction,
        requested: BackendPreference,
        adapter: Option<String>,
        fallback_reason: Option<String>,
        pose_guard: PoseGuard,
    ) -> Self {
        Reconstruction {
            inner,
            requested,
            adapter,
            fallback_reason,
            u16_buf: Vec::new(),
            f32_buf: Vec::new(),
            points_buf: Vec::new(),
            colour_buf: Vec::new(),
            pose_guard,
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn integrate_depth_inner<'py>(
        &mut self,
        py: Python<'py>,
        depth: &Bound<'py, PyAny>,
        intrinsics: &Bound<'py, PyAny>,
        world_from_camera: &Bound<'py, PyAny>,
        depth_scale: Option<f32>,
        timestamp: f64,
        camera_id: u32,
        image_size: Option<(usize, usize)>,
        colour: Option<PyReadonlyArray3<'py, u8>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let mut colour_buf = std::mem::take(&mut self.colour_buf);
        let result = self.integrate_depth_colour(
            py,
            depth,
            intrinsics,
            world_from_camera,
            depth_scale,
            timestamp,
            camera_id,
            image_size,
            read_colour(&colour, &mut colour_buf)?,
        );
        self.colour_buf = colour_buf;
        result
    }

    #[allow(clippy::too_many_arguments)]
    fn integrate_depth_colour<'py>(
        &mut self,
        py: Python<'py>,
        depth: &Bound<'py, PyAny>,
        intrinsics: &Bound<'py, PyAny>,
        world_from_camera: &Bound<'py, PyAny>,
        depth_scale: Option<f32>,
        timestamp: f64,
        camera_id: u32,
        image_size: Option<(usize, usize)>,
        colour: Option<(&[u8], u32, u32)>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let parsed = parse_intrinsics(py, intrinsics)?;
        let [fx, fy, cx, cy] = parsed.k;
        let pose = parse_pose(py, world_from_camera)?;
        // Zero-copy: a C-contiguous uint16 array, or float32 metres without a scale, is
        // fused straight from numpy's buffer (fusion converts to metres in its one pass
        // anyway). Do not write to the array from another thread during the call.
        // Intrinsics from the array's shape (validated with the frame by the fusion).
        let header = |w: usize, h: usize| {
            check_image(py, &parsed, image_size, w, h)?;
            depth_frame(DepthData::F32(Vec::new()), w, h, [fx, fy, cx, cy], pose, timestamp, camera_id)
        };
        // (`as_slice` also accepts Fortran order, which is not row-major: check C order.)
        if let Ok(a) = depth.extract::<PyReadonlyArray2<'py, u16>>().map_err(|_| ()).and_then(c_order) {
            if let Ok(data) = a.as_slice() {
                let f = header(a.shape()[1], a.shape()[0])?;
                let view =
                    DepthView { depth: DepthSamples::U16 { data, scale_m: depth_scale.unwrap_or(0.001) }, ..f.view() };
                self.pose_guard.observe(py, &view)?;
                let inner = &mut self.inner;
                let stats = py.detach(|| fuse_view(inner, view, colour)).map_err(to_py)?;
                return stats_dict(py, &stats, false, false);
            }
        }
        if depth_scale.is_none() {
            if let Ok(a) = depth.extract::<PyReadonlyArray2<'py, f32>>().map_err(|_| ()).and_then(c_order) {
                if let Ok(data) = a.as_slice() {
                    let f = header(a.shape()[1], a.shape()[0])?;
                    let view = DepthView { depth: DepthSamples::F32(data), ..f.view() };
                    self.pose_guard.observe(py, &view)?;
                    let inner = &mut self.inner;
                    let stats = py.detach(|| fuse_view(inner, view, colour)).map_err(to_py)?;
                    return stats_dict(py, &stats, false, false);
                }
            }
        }
        // Strided or scaled input is gathered once into a reused buffer; other dtypes are
        // converted first.
        let (data, w, h, converted) = read_depth(py, depth, depth_scale, &mut self.u16_buf, &mut self.f32_buf)?;
        check_image(py, &parsed, image_size, w, h)?;
        let frame = depth_frame(data, w, h, [fx, fy, cx, cy], pose, timestamp, camera_id)?;
        let checked = self.pose_guard.observe(py, &frame.view());
        let result = match checked {
            Ok(()) => {
                let inner = &mut self.inner;
                py.detach(|| fuse_view(inner, frame.view(), colour)).map_err(to_py)
            }
            Err(e) => Err(e),
        };
        match frame.depth {
            DepthData::U16 { data, .. } => self.u16_buf = data,
            DepthData::F32(data) => self.f32_buf = data,
        }
        stats_dict(py, &result?, converted, true)
    }
}

#[pymethods]
impl Reconstruction {
    #[new]
    #[pyo3(signature = (*, voxel_size=0.02, sector_bricks=8, truncation_voxels=4.0, max_weight=64.0,
        min_weight_for_mesh=1.0, max_depth=5.0, min_depth=0.1, depth_weighting=false, allocation_stride=4,
        carve_weight=0.0, pose_check="warn", backend="cpu", adapter=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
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
        pose_check: &str,
        backend: &str,
        adapter: Option<String>,
    ) -> PyResult<Self> {
        let pose_guard = PoseGuard::new(PoseCheckMode::parse(pose_check)?);
        let map = MapConfig { voxel_size_m: voxel_size, sector_bricks };
        let fusion = FusionConfig {
            truncation_voxels,
            max_weight,
            min_weight_for_mesh,
            max_depth_m: max_depth,
            min_depth_m: min_depth,
            weighting: if depth_weighting { Weighting::InverseDepthSquared } else { Weighting::Constant },
            allocation_stride_px: allocation_stride,
            carve_weight,
            ..Default::default()
        };
        let (requested, b, reason) = open_recon_backend(map, fusion, backend, adapter.clone())?;
        let inner = occlude_core::Reconstruction::with_backend(b).map_err(to_py)?;
        Ok(Self::wrap(inner, requested, adapter, reason, pose_guard))
    }

    /// Fuse one z-depth image (HxW `uint16` with `depth_scale` metres per unit, default
    /// 0.001, or `float32` metres; other dtypes are converted). `intrinsics` is
    /// `(fx, fy, cx, cy)`, `(width, height, fx, fy, cx, cy)`, a 3x3 K or an Open3D
    /// `PinholeCameraIntrinsic`; `image_size=(width, height)` checks the array's shape.
    /// `colour`: an HxWx3 `uint8` RGB image registered to the depth (same size and
    /// intrinsics); the first one creates the colour layer and meshes get vertex colours.
    /// Validated first: on error the map is unchanged. Returns a dict of stats.
    #[pyo3(signature = (depth, intrinsics, world_from_camera, depth_scale=None, *, timestamp=0.0, camera_id=0,
        image_size=None, colour=None))]
    #[allow(clippy::too_many_arguments)]
    fn integrate_depth<'py>(
        &mut self,
        py: Python<'py>,
        depth: &Bound<'py, PyAny>,
        intrinsics: &Bound<'py, PyAny>,
        world_from_camera: &Bound<'py, PyAny>,
        depth_scale: Option<f32>,
        timestamp: f64,
        camera_id: u32,
        image_size: Option<(usize, usize)>,
        colour: Option<PyReadonlyArray3<'py, u8>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        self.integrate_depth_inner(
            py,
            depth,
            intrinsics,
            world_from_camera,
            depth_scale,
            timestamp,
            camera_id,
            image_size,
            colour,
        )
        .map_err(|e| depth_scale_hint(e, py, depth_scale))
    }

    /// Fuse an Nx3 point cloud (world frame, metres; float32 read in place, float64
    /// converted per element) along rays from the sensor `origin`.
    #[pyo3(signature = (points, origin, *, timestamp=0.0))]
    fn integrate_points<'py>(
        &mut self,
        py: Python<'py>,
        points: &Bound<'py, PyAny>,
        origin: &Bound<'py, PyAny>,
        timestamp: f64,
    ) -> PyResult<Bound<'py, PyDict>> {
        let origin = parse_vec3(py, origin, "origin")?;
        let converted = read_points(py, points, &mut self.points_buf)?;
        let cloud = PointCloud { points: std::mem::take(&mut self.points_buf), origin, timestamp_s: timestamp };
        let inner = &mut self.inner;
        let result = py.detach(|| inner.integrate_points(&cloud));
        self.points_buf = cloud.points;
        let stats = result.map_err(to_py)?;
        stats_dict(py, &stats, converted, true)
    }

    /// Re-mesh the sectors dirtied since the last call. Returns
    /// `{"updated": [(x, y, z), ...], "removed": [...], "ms": float}` (sorted sector keys).
    fn update_mesh<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let inner = &mut self.inner;
        let up = py.detach(|| inner.update_mesh()).map_err(to_py)?;
        let d = PyDict::new(py);
        let updated = PyList::empty(py);
        for k in &up.updated {
            updated.append(key_tuple(py, *k)?)?;
        }
        let removed = PyList::empty(py);
        for k in &up.removed {
            removed.append(key_tuple(py, *k)?)?;
        }
        d.set_item("updated", updated)?;
        d.set_item("removed", removed)?;
        d.set_item("ms", up.ms)?;
        Ok(d)
    }

    /// The merged mesh, welded across sector borders: `(vertices Nx3 float32,
    /// faces Mx3 uint32, normals Nx3 float32)`. With `lod_viewpoint` (a world point,
    /// metres) sectors are meshed with level of detail: cells of 2 voxels from
    /// `lod_distances[0]` metres away, 4 voxels from `lod_distances[1]`, crack-free at
    /// level borders (rebuilt from the map on each call). Raises `InvalidConfig` for
    /// distances that are not finite, >= 0 and increasing, or a non-finite viewpoint.
    /// With `colours=True` a fourth array follows: vertex colours Nx3 `uint8` RGB (raises
    /// `InvalidConfig` when no colour was fused).
    #[pyo3(signature = (*, lod_viewpoint=None, lod_distances=(3.0, 6.0), colours=false))]
    fn mesh<'py>(
        &mut self,
        py: Python<'py>,
        lod_viewpoint: Option<&Bound<'py, PyAny>>,
        lod_distances: (f32, f32),
        colours: bool,
    ) -> PyResult<Bound<'py, PyTuple>> {
        if colours && self.inner.colour().is_none() {
            return Err(InvalidConfig::new_err(
                "mesh(colours=True): no colour was fused (integrate_depth(colour=...))",
            ));
        }
        let inner = &mut self.inner;
        let mesh = match lod_viewpoint {
            None => py.detach(|| inner.mesh()),
            Some(v) => {
                let eye = parse_vec3(py, v, "lod_viewpoint")?;
                let cfg =
                    occlude_core::LodConfig { distances_m: [lod_distances.0, lod_distances.1], ..Default::default() };
                py.detach(|| inner.mesh_lod(&cfg, eye)).map_err(to_py)?
            }
        };
        if colours {
            let nv = mesh.colours.len();
            let c: Bound<'py, PyArray2<u8>> = PyArray1::from_vec(py, mesh.colours.concat()).reshape([nv, 3])?;
            let t = mesh_arrays(py, mesh)?;
            return PyTuple::new(py, [t.get_item(0)?, t.get_item(1)?, t.get_item(2)?, c.into_any()]);
        }
        mesh_arrays(py, mesh)
    }

    /// Hit tests: the first surface each ray meets (free space to inside), on the
    /// trilinear zero crossing of the TSDF. `origins` Nx3 (or one 3-vector for all rays),
    /// `directions` Nx3 (any length, not zero); rays reach `max_distance` metres through
    /// voxels with at least `min_weight` (default: `min_weight_for_mesh`). Returns a dict
    /// of arrays: `hit` (N bool), `positions` and `normals` (Nx3 float32, normals into
    /// free space), `distances` (N float32, metres along the unit direction), `sectors`
    /// (Nx3 int32); misses are NaN (sector 0). Raises `InvalidQuery` (with `index`) for a
    /// NaN/infinite/zero ray or a bad parameter; an empty map gives no hits.
    #[pyo3(signature = (origins, directions, *, max_distance=10.0, min_weight=None))]
    fn raycast<'py>(
        &mut self,
        py: Python<'py>,
        origins: &Bound<'py, PyAny>,
        directions: &Bound<'py, PyAny>,
        max_distance: f32,
        min_weight: Option<f32>,
    ) -> PyResult<Bound<'py, PyDict>> {
        self.inner.sync_map().map_err(to_py)?;
        queries::raycast(py, &self.inner, origins, directions, max_distance, min_weight)
    }

    /// Signed distance to the surface (metres, positive in free space) and its unit
    /// gradient at Nx3 `points` inside the truncation band. Returns a dict: `known`
    /// (N bool), `distances` (N float32), `gradients` (Nx3 float32); NaN where unknown
    /// (unobserved, under `min_weight`, or beyond the band). Raises `InvalidQuery` for a
    /// non-finite point.
    #[pyo3(signature = (points, *, min_weight=None))]
    fn distance<'py>(
        &mut self,
        py: Python<'py>,
        points: &Bound<'py, PyAny>,
        min_weight: Option<f32>,
    ) -> PyResult<Bound<'py, PyDict>> {
        self.inner.sync_map().map_err(to_py)?;
        queries::distance(py, &self.inner, points, min_weight)
    }

    /// The merged mesh as a `trimesh.Trimesh` (needs `pip install trimesh`).
    fn to_trimesh<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let inner = &self.inner;
        let mesh = mesh_arrays(py, py.detach(|| inner.mesh()))?;
        convert(py, "to_trimesh", mesh)
    }

    /// The merged mesh as an `open3d.geometry.TriangleMesh` (needs `pip install open3d`).
    fn to_open3d<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let inner = &self.inner;
        let mesh = mesh_arrays(py, py.detach(|| inner.mesh()))?;
        convert(py, "to_open3d", mesh)
    }

    /// One sector's mesh as `(vertices, faces, normals)`, or `None` when it has none.
    fn sector_mesh<'py>(&self, py: Python<'py>, key: (i32, i32, i32)) -> PyResult<Option<Bound<'py, PyTuple>>> {
        let key = SectorKey(glam::IVec3::new(key.0, key.1, key.2));
        match self.inner.meshes().sector_mesh(key) {
            Some(m) => Ok(Some(mesh_arrays(py, m.clone())?)),
            None => Ok(None),
        }
    }

    /// Keys of the sectors that have a mesh, sorted.
    fn sector_keys(&self) -> Vec<(i32, i32, i32)> {
        self.inner.meshes().sector_keys().into_iter().map(|k| (k.0.x, k.0.y, k.0.z)).collect()
    }

    /// Save the map (voxels and configuration) atomically to a map file, the same format
    /// `Engine.save` writes and `Engine.load` reads. Returns `{"sectors", "bytes"}`.
    fn save<'py>(&self, py: Python<'py>, path: std::path::PathBuf) -> PyResult<Bound<'py, PyDict>> {
        let inner = &self.inner;
        let rep = py.detach(|| inner.save(&path)).map_err(persist_to_py)?;
        let d = PyDict::new(py);
        d.set_item("sectors", rep.sectors)?;
        d.set_item("bytes", rep.bytes)?;
        Ok(d)
    }

    /// Load a map file written by `Reconstruction.save` or `Engine.save`; map and fusion
    /// settings come from the file. The whole file is verified before anything is built;
    /// call `update_mesh()` to mesh it.
    #[staticmethod]
    #[pyo3(signature = (path, *, pose_check="warn", backend="cpu", adapter=None))]
    fn load(
        py: Python<'_>,
        path: std::path::PathBuf,
        pose_check: &str,
        backend: &str,
        adapter: Option<String>,
    ) -> PyResult<Self> {
        let pose_guard = PoseGuard::new(PoseCheckMode::parse(pose_check)?);
        let requested: BackendPreference = backend.parse().map_err(to_py)?;
        let mut opened = None;
        let asked = adapter.clone();
        let inner = py
            .detach(|| {
                occlude_core::Reconstruction::load_with(&path, |map, fusion| {
                    let device = DeviceConfig { adapter, ..Default::default() };
                    let (b, reason) = occlude_gpu::open_backend(map, fusion, requested, &device)?;
                    opened = reason;
                    Ok(b)
                })
            })
            .map_err(persist_to_py)?;
        Ok(Self::wrap(inner, requested, asked, opened, pose_guard))
    }

    /// Write the merged mesh; format from the extension (`.ply`, `.obj`, `.glb`).
    fn save_mesh(&self, py: Python<'_>, path: std::path::PathBuf) -> PyResult<()> {
        let inner = &self.inner;
        py.detach(|| export::save(&inner.mesh(), &path)).map_err(to_py)
    }

    /// Bytes held, by kind, plus brick and sector counts.
    fn memory<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let m = self.inner.memory();
        let d = PyDict::new(py);
        d.set_item("voxels_bytes", m.voxels_bytes)?;
        d.set_item("live_voxels_bytes", m.live_voxels_bytes)?;
        d.set_item("mesh_bytes", m.mesh_bytes)?;
        d.set_item("overhead_bytes", m.overhead_bytes)?;
        d.set_item("total_bytes", m.voxels_bytes + m.mesh_bytes + m.overhead_bytes)?;
        d.set_item("bricks", self.inner.brick_count())?;
        d.set_item("sectors", self.inner.sector_keys().len())?;
        Ok(d)
    }

    /// Per-stage timing percentiles in ms:
    /// `{stage: {"p50", "p95", "p99", "max", "count"}}`.
    fn timings<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for (stage, p) in self.inner.all_times().summary() {
            let s = PyDict::new(py);
            s.set_item("p50", p.p50)?;
            s.set_item("p95", p.p95)?;
            s.set_item("p99", p.p99)?;
            s.set_item("max", p.max)?;
            s.set_item("count", p.count)?;
            d.set_item(stage, s)?;
        }
        Ok(d)
    }

    /// Bricks allocated in the map.
    #[getter]
    fn brick_count(&self) -> usize {
        self.inner.brick_count()
    }
    /// Frames (and point clouds) integrated.
    #[getter]
    fn frames(&self) -> usize {
        self.inner.frames()
    }
    /// Triangles in the current sector meshes.
    #[getter]
    fn triangle_count(&self) -> usize {
        self.inner.meshes().triangle_count()
    }
    /// Voxel edge, metres.
    #[getter]
    fn voxel_size(&self) -> f32 {
        self.inner.map_config().voxel_size_m
    }
    /// The backend that runs: `"cpu"` or `"gpu"`.
    #[getter]
    fn backend(&self) -> &'static str {
        self.inner.backend().name()
    }
    /// Why `backend="auto"` runs on the CPU (`None`: it does not, or the CPU was asked for).
    #[getter]
    fn fallback_reason(&self) -> Option<String> {
        self.fallback_reason.clone()
    }
    /// Order-independent digest of the map's voxel contents (changes whenever any voxel
    /// does; on the GPU backend the voxels are read back first).
    fn content_digest(&mut self) -> PyResult<u64> {
        Ok(self.inner.sync_map().map_err(to_py)?.content_digest())
    }
    /// The effective configuration, with the constructor's keyword names (`backend` as
    /// asked for; the `backend` attribute says what runs).
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let m = self.inner.map_config();
        let f = self.inner.fusion_config();
        let d = PyDict::new(py);
        map_fusion_items(&d, &m, f)?;
        d.set_item("pose_check", self.pose_guard.mode.name())?;
        d.set_item("backend", self.requested.name())?;
        d.set_item("adapter", self.adapter.as_deref())?;
        Ok(d)
    }

    fn __repr__(&self) -> String {
        format!(
            "Reconstruction(voxel_size={}, frames={}, bricks={}, triangles={}, backend={:?})",
            self.inner.map_config().voxel_size_m,
            self.inner.frames(),
            self.inner.brick_count(),
            self.inner.meshes().triangle_count(),
            self.inner.backend().name()
        )
    }
}

/// The native module; `occlude/__init__.py` re-exports it.
#[pymodule]
#[pyo3(name = "_occlude")]
fn occlude_py(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add_class::<Reconstruction>()?;
    m.add("OccludeError", py.get_type::<OccludeError>())?;
    m.add("InvalidPose", py.get_type::<InvalidPose>())?;
    m.add("InvalidIntrinsics", py.get_type::<InvalidIntrinsics>())?;
    m.add("BufferSizeError", py.get_type::<BufferSizeError>())?;
    m.add("NoValidDepth", py.get_type::<NoValidDepth>())?;
    m.add("InvalidConfig", py.get_type::<InvalidConfig>())?;
    m.add("InvalidPointCloud", py.get_type::<InvalidPointCloud>())?;
    m.add("IoError", py.get_type::<IoError>())?;
    m.add("FormatError", py.get_type::<FormatError>())?;
    m.add("BackendError", py.get_type::<BackendError>())?;
    m.add("PoseWarning", py.get_type::<PoseWarning>())?;
    m.add("IntrinsicsWarning", py.get_type::<IntrinsicsWarning>())?;
    engine::register(m)?;
    queries::register(m)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
