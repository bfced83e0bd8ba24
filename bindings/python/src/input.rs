//! Arguments in: intrinsics, poses, vectors, depth and colour arrays, point clouds read
//! in place where the dtype allows; the pose-convention guard; and the arrays and dicts
//! that go back out.

use crate::*;
use glam::Vec3;
use numpy::{
    PyArray1, PyArray2, PyArrayDescrMethods, PyArrayMethods, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods,
};
use occlude_core::{
    DepthData, DepthFrame, DepthView, Error, FusionConfig, IntegrateStats, Intrinsics, MapConfig, Mesh, Pose,
    SectorKey, Weighting,
};
use pyo3::exceptions::PyTypeError;
use pyo3::types::{PyDict, PyTuple};

/// Intrinsics as the caller gave them: focal lengths and principal point, and the image
/// size when the form carries one (Open3D's `PinholeCameraIntrinsic`, a 6-tuple).
#[derive(Copy, Clone, Debug)]
pub(crate) struct ParsedIntrinsics {
    pub(crate) k: [f64; 4],
    /// `(width, height)`.
    pub(crate) size: Option<(usize, usize)>,
}

/// Map a persistence error: I/O and format problems to `IoError` / `FormatError` (with the
/// path), configuration problems as core errors.
pub(crate) fn persist_to_py(e: occlude_core::persist::PersistError) -> PyErr {
    use occlude_core::persist::PersistError as P;
    let msg = e.to_string();
    match e {
        P::Io { path, .. } => Python::attach(|py| {
            let err = IoError::new_err(msg);
            let _ = err.value(py).setattr("path", path.display().to_string());
            err
        }),
        P::Format { what, .. } => Python::attach(|py| {
            let err = FormatError::new_err(msg);
            let _ = err.value(py).setattr("what", what);
            err
        }),
        P::Core(c) => to_py(c),
    }
}

/// Parse `(fx, fy, cx, cy)`, `(width, height, fx, fy, cx, cy)` (Open3D's constructor
/// order), a 3x3 K (no skew), or an object with `width`, `height` and `intrinsic_matrix`
/// (Open3D's `PinholeCameraIntrinsic`).
pub(crate) fn parse_intrinsics(py: Python<'_>, k: &Bound<'_, PyAny>) -> PyResult<ParsedIntrinsics> {
    if k.hasattr("intrinsic_matrix")? && k.hasattr("width")? && k.hasattr("height")? {
        let w: usize = k.getattr("width")?.extract()?;
        let h: usize = k.getattr("height")?.extract()?;
        let m = parse_intrinsics(py, &k.getattr("intrinsic_matrix")?)?;
        return Ok(ParsedIntrinsics { k: m.k, size: Some((w, h)) });
    }
    let np = py.import("numpy")?;
    let arr = np.call_method1("asarray", (k, "float64")).map_err(|e| {
        InvalidIntrinsics::new_err(format!(
            "intrinsics must be (fx, fy, cx, cy), (width, height, fx, fy, cx, cy) or a 3x3 K matrix: {e}"
        ))
    })?;
    let arr: Bound<'_, numpy::PyArrayDyn<f64>> =
        arr.cast_into().map_err(|_| InvalidIntrinsics::new_err("intrinsics must be numeric"))?;
    let ro = arr.readonly();
    let v = ro.as_array();
    let k = match v.shape() {
        [4] => [v[[0]], v[[1]], v[[2]], v[[3]]],
        [6] => {
            let (w, h) = (v[[0]], v[[1]]);
            if !(w >= 1.0 && h >= 1.0 && w.fract() == 0.0 && h.fract() == 0.0 && w <= 1e6 && h <= 1e6) {
                return Err(InvalidIntrinsics::new_err(format!(
                    "(width, height, fx, fy, cx, cy): width and height must be whole pixel counts, got {w} x {h}"
                )));
            }
            return Ok(ParsedIntrinsics { k: [v[[2]], v[[3]], v[[4]], v[[5]]], size: Some((w as usize, h as usize)) });
        }
        [3, 3] => {
            let bottom = [v[[2, 0]], v[[2, 1]], v[[2, 2]]];
            if bottom != [0.0, 0.0, 1.0] || v[[1, 0]] != 0.0 {
                return Err(InvalidIntrinsics::new_err(format!(
                    "K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]; got bottom row {bottom:?}, K[1,0] = {}",
                    v[[1, 0]]
                )));
            }
            if v[[0, 1]] != 0.0 {
                return Err(InvalidIntrinsics::new_err(format!("skew K[0,1] = {} is not supported", v[[0, 1]])));
            }
            [v[[0, 0]], v[[1, 1]], v[[0, 2]], v[[1, 2]]]
        }
        s => {
            return Err(InvalidIntrinsics::new_err(format!(
            "intrinsics must be (fx, fy, cx, cy), (width, height, fx, fy, cx, cy) or a 3x3 K matrix, got shape {s:?}"
        )))
        }
    };
    Ok(ParsedIntrinsics { k, size: None })
}

/// Check a `w × h` depth array against the intrinsics meant for it. With a known image
/// size (from the intrinsics or `image_size`) the shape must match exactly; without one,
/// a principal point outside the array is an error and one far from its centre a
/// warning, since that is what a transposed array or another resolution looks like.
pub(crate) fn check_image(
    py: Python<'_>,
    k: &ParsedIntrinsics,
    image_size: Option<(usize, usize)>,
    w: usize,
    h: usize,
) -> PyResult<()> {
    if let (Some(a), Some(b)) = (k.size, image_size) {
        if a != b {
            return Err(InvalidIntrinsics::new_err(format!(
                "image_size {b:?} disagrees with the intrinsics' own size {a:?} (width, height)"
            )));
        }
    }
    let [fx, fy, cx, cy] = k.k;
    if let Some((ew, eh)) = image_size.or(k.size) {
        if (ew, eh) != (w, h) {
            let hint = if (ew, eh) == (h, w) { " (is the array transposed?)" } else { "" };
            return Err(BufferSizeError::new_err(format!(
                "depth array has shape (H, W) = ({h}, {w}) but the intrinsics are for a {ew}x{eh} image{hint}"
            )));
        }
        return Ok(());
    }
    if ![fx, fy, cx, cy].iter().all(|v| v.is_finite()) || fx <= 0.0 || fy <= 0.0 {
        return Ok(()); // the core rejects these intrinsics with its own message
    }
    if cx < -0.5 || cy < -0.5 || cx > w as f64 || cy > h as f64 {
        return Err(InvalidIntrinsics::new_err(format!(
            "principal point ({cx}, {cy}) lies outside the depth array of shape (H, W) = ({h}, {w}): is the array \
             transposed, or are the intrinsics for another resolution? Pass image_size=(width, height) to check exactly"
        )));
    }
    let off = ((cx - w as f64 / 2.0).abs() / w as f64).max((cy - h as f64 / 2.0).abs() / h as f64);
    if off > 0.15 {
        let msg = format!(
            "principal point ({cx}, {cy}) is far from the centre of the depth array of shape (H, W) = ({h}, {w}): \
             is the array transposed, or are the intrinsics for another resolution? Pass image_size=(width, height) \
             to check exactly"
        );
        let warnings = py.import("warnings")?;
        warnings.call_method1("warn", (msg, py.get_type::<IntrinsicsWarning>(), 1))?;
    }
    Ok(())
}

/// What to do when the depth says the poses are `camera_from_world`.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub(crate) enum PoseCheckMode {
    Off,
    Warn,
    Error,
}

impl PoseCheckMode {
    pub(crate) fn parse(s: &str) -> PyResult<Self> {
        match s {
            "off" => Ok(PoseCheckMode::Off),
            "warn" => Ok(PoseCheckMode::Warn),
            "error" => Ok(PoseCheckMode::Error),
            other => Err(InvalidConfig::new_err(format!("pose_check must be 'warn', 'error' or 'off', got {other:?}"))),
        }
    }
    pub(crate) fn name(self) -> &'static str {
        match self {
            PoseCheckMode::Off => "off",
            PoseCheckMode::Warn => "warn",
            PoseCheckMode::Error => "error",
        }
    }
}

/// The pose-convention check of one object (see `occlude_core::pose_check`).
#[derive(Debug)]
pub(crate) struct PoseGuard {
    pub(crate) mode: PoseCheckMode,
    pub(crate) check: occlude_core::PoseConventionCheck,
    pub(crate) flagged: bool,
}

impl PoseGuard {
    pub(crate) fn new(mode: PoseCheckMode) -> Self {
        PoseGuard { mode, check: occlude_core::PoseConventionCheck::new(), flagged: false }
    }
    /// Look at a frame before it is fused: warns once, or (mode "error") refuses this and
    /// every later frame once the depth has shown the poses to be inverted.
    pub(crate) fn observe(&mut self, py: Python<'_>, view: &DepthView<'_>) -> PyResult<()> {
        if self.mode == PoseCheckMode::Off || view.validate().is_err() {
            return Ok(()); // invalid frames get the core's own error
        }
        if self.flagged && self.mode == PoseCheckMode::Error {
            if let Some(v) = self.check.verdict() {
                return Err(InvalidPose::new_err(v.message()));
            }
        }
        let Some(verdict) = self.check.observe(view) else { return Ok(()) };
        if !verdict.looks_inverted() || (self.flagged && self.mode == PoseCheckMode::Warn) {
            return Ok(());
        }
        self.flagged = true;
        let msg = format!("{} (pose_check='off' silences this check)", verdict.message());
        match self.mode {
            PoseCheckMode::Error => Err(InvalidPose::new_err(msg)),
            _ => {
                let warnings = py.import("warnings")?;
                warnings.call_method1("warn", (msg, py.get_type::<PoseWarning>(), 1))?;
                Ok(())
            }
        }
    }
}

/// Add a hint to "no valid depth" when the scale looks like Open3D's (units per metre)
/// instead of ours (metres per unit).
pub(crate) fn depth_scale_hint(e: PyErr, py: Python<'_>, depth_scale: Option<f32>) -> PyErr {
    match depth_scale {
        Some(s) if s >= 1.0 && e.is_instance_of::<NoValidDepth>(py) => NoValidDepth::new_err(format!(
            "{}; depth_scale is metres per unit (0.001 for millimetre depth) and {s} looks like units per metre \
             (Open3D's convention): pass depth_scale={}",
            e.value(py),
            1.0 / s
        )),
        _ => e,
    }
}

/// Parse a 4x4 `world_from_camera` array-like into a validated pose.
pub(crate) fn parse_pose(py: Python<'_>, m: &Bound<'_, PyAny>) -> PyResult<Pose> {
    let np = py.import("numpy")?;
    let arr = np
        .call_method1("asarray", (m, "float64"))
        .map_err(|e| InvalidPose::new_err(format!("world_from_camera must be a 4x4 numeric matrix: {e}")))?;
    let arr: Bound<'_, numpy::PyArrayDyn<f64>> =
        arr.cast_into().map_err(|_| InvalidPose::new_err("world_from_camera must be numeric"))?;
    let ro = arr.readonly();
    let v = ro.as_array();
    if v.shape() != [4, 4] {
        return Err(InvalidPose::new_err(format!("world_from_camera must be 4x4, got shape {:?}", v.shape())));
    }
    let mut rm = [0.0f64; 16];
    for (i, x) in v.iter().enumerate() {
        rm[i] = *x; // logical (row-major) order whatever the strides
    }
    Pose::from_row_major(&rm).map_err(to_py)
}

/// Parse a 3-vector.
pub(crate) fn parse_vec3(py: Python<'_>, o: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec3> {
    let np = py.import("numpy")?;
    let arr = np.call_method1("asarray", (o, "float64"))?;
    let arr: Bound<'_, numpy::PyArrayDyn<f64>> =
        arr.cast_into().map_err(|_| PyTypeError::new_err(format!("{what} must be numeric")))?;
    let ro = arr.readonly();
    let v = ro.as_array();
    if v.shape() != [3] {
        return Err(BufferSizeError::new_err(format!("{what} must have 3 elements, got shape {:?}", v.shape())));
    }
    Ok(Vec3::new(v[[0]] as f32, v[[1]] as f32, v[[2]] as f32))
}

/// A colour image as tightly packed RGB bytes: an HxWx3 `uint8` array (read in place
/// when C-contiguous, else gathered into `buf`). Returns `(bytes, width, height)`.
pub(crate) fn read_colour<'a>(
    colour: &'a Option<PyReadonlyArray3<'_, u8>>,
    buf: &'a mut Vec<u8>,
) -> PyResult<Option<(&'a [u8], u32, u32)>> {
    let Some(a) = colour else { return Ok(None) };
    let shape = a.shape();
    if shape[2] != 3 {
        return Err(BufferSizeError::new_err(format!("colour must be HxWx3 uint8 (RGB), got shape {shape:?}")));
    }
    let (h, w) = (shape[0] as u32, shape[1] as u32);
    if a.is_c_contiguous() {
        if let Ok(s) = a.as_slice() {
            return Ok(Some((s, w, h)));
        }
    }
    buf.clear();
    buf.extend(a.as_array().iter().copied());
    Ok(Some((buf.as_slice(), w, h)))
}

/// Fuse `view`, with the colour image when there is one.
pub(crate) fn fuse_view(
    inner: &mut occlude_core::Reconstruction,
    view: DepthView<'_>,
    colour: Option<(&[u8], u32, u32)>,
) -> Result<IntegrateStats, Error> {
    match colour {
        None => inner.integrate(view),
        Some((rgb, width, height)) => {
            inner.integrate_with_colour(view, &occlude_core::ColourView { width, height, rgb, camera: None })
        }
    }
}

/// The array when it is C-contiguous (row-major in memory).
pub(crate) fn c_order<T: numpy::Element>(a: PyReadonlyArray2<'_, T>) -> Result<PyReadonlyArray2<'_, T>, ()> {
    if a.is_c_contiguous() {
        Ok(a)
    } else {
        Err(())
    }
}

/// Copy a 2-D array into `out` in row-major order, reading through any strides.
pub(crate) fn fill<T: numpy::Element + Copy>(a: &PyReadonlyArray2<'_, T>, out: &mut Vec<T>) {
    out.clear();
    // `as_slice` also succeeds for Fortran order (memory order, i.e. transposed), so
    // only C order is copied as one block; anything else is read in logical order.
    match a.as_slice() {
        Ok(s) if a.is_c_contiguous() => out.extend_from_slice(s),
        _ => out.extend(a.as_array().iter().copied()),
    }
}

/// Read an HxW depth array into `DepthData`: `uint16` (metres = value × `depth_scale`,
/// default 0.001) or `float32` metres are read in place through the buffer protocol (any
/// strides); other dtypes are converted once (`converted` = true). The samples land in
/// `u16_buf` / `f32_buf` (taken, so the caller can hand them back for reuse). Returns
/// `(depth, width, height, converted)`.
pub(crate) fn read_depth(
    py: Python<'_>,
    depth: &Bound<'_, PyAny>,
    depth_scale: Option<f32>,
    u16_buf: &mut Vec<u16>,
    f32_buf: &mut Vec<f32>,
) -> PyResult<(DepthData, usize, usize, bool)> {
    let np = py.import("numpy")?;
    let mut converted = false;
    // Borrow uint16/float32 arrays in place; convert anything else once.
    let mut arr = depth.clone();
    if !arr.is_instance_of::<numpy::PyUntypedArray>() {
        arr = np.call_method1("asarray", (&arr,))?;
        converted = true;
    }
    let untyped = arr.cast::<numpy::PyUntypedArray>().map_err(|e| PyTypeError::new_err(e.to_string()))?;
    if untyped.ndim() != 2 {
        return Err(BufferSizeError::new_err(format!(
            "depth must be a 2-D HxW array, got shape {:?}",
            untyped.shape()
        )));
    }
    let (h, w) = (untyped.shape()[0], untyped.shape()[1]);
    let kind = if arr.cast::<PyArray2<u16>>().is_ok() {
        Depth::U16
    } else if arr.cast::<PyArray2<f32>>().is_ok() {
        Depth::F32
    } else {
        let dt = untyped.dtype();
        let target = if dt.kind() == b'f' {
            "float32"
        } else if dt.kind() == b'u' || dt.kind() == b'i' {
            "uint16"
        } else {
            return Err(PyTypeError::new_err(format!(
                "depth dtype {dt} is not supported: use uint16 (with depth_scale) or float32 metres"
            )));
        };
        if target == "uint16" && untyped.len() == 0 {
            return Err(BufferSizeError::new_err(format!(
                "depth array of shape {:?} is empty: expected an HxW image",
                untyped.shape()
            )));
        }
        if target == "uint16" {
            let (lo, hi): (i64, i64) = (arr.call_method0("min")?.extract()?, arr.call_method0("max")?.extract()?);
            if lo < 0 || hi > u16::MAX as i64 {
                return Err(BufferSizeError::new_err(format!(
                    "integer depth values must lie in [0, 65535], got [{lo}, {hi}]"
                )));
            }
        }
        arr = arr.call_method1("astype", (target,))?;
        converted = true;
        if target == "uint16" {
            Depth::U16
        } else {
            Depth::F32
        }
    };
    let data = match kind {
        Depth::U16 => {
            let a: PyReadonlyArray2<'_, u16> = arr.extract()?;
            fill(&a, u16_buf);
            DepthData::U16 { data: std::mem::take(u16_buf), scale_m: depth_scale.unwrap_or(0.001) }
        }
        Depth::F32 => {
            let a: PyReadonlyArray2<'_, f32> = arr.extract()?;
            fill(&a, f32_buf);
            if let Some(s) = depth_scale {
                f32_buf.iter_mut().for_each(|d| *d *= s);
            }
            DepthData::F32(std::mem::take(f32_buf))
        }
    };
    Ok((data, w, h, converted))
}

/// A depth frame from read depth, `(fx, fy, cx, cy)` and a pose (not yet validated).
#[allow(clippy::too_many_arguments)]
pub(crate) fn depth_frame(
    depth: DepthData,
    w: usize,
    h: usize,
    k: [f64; 4],
    pose: Pose,
    timestamp: f64,
    camera_id: u32,
) -> PyResult<DepthFrame> {
    let to_u32 = |n: usize, what: &str| {
        u32::try_from(n).map_err(|_| BufferSizeError::new_err(format!("depth {what} {n} is too large")))
    };
    let [fx, fy, cx, cy] = k;
    Ok(DepthFrame {
        intrinsics: Intrinsics {
            width: to_u32(w, "width")?,
            height: to_u32(h, "height")?,
            fx: fx as f32,
            fy: fy as f32,
            cx: cx as f32,
            cy: cy as f32,
        },
        depth,
        world_from_camera: pose,
        timestamp_s: timestamp,
        camera_id,
    })
}

/// Read an Nx3 point array into `out` (float32 in place, float64 converted per element,
/// anything else converted once with `numpy.asarray`); returns whether it was converted.
pub(crate) fn read_points(py: Python<'_>, points: &Bound<'_, PyAny>, out: &mut Vec<Vec3>) -> PyResult<bool> {
    let mut converted = false;
    let mut arr = points.clone();
    if arr.cast::<PyArray2<f32>>().is_err() && arr.cast::<PyArray2<f64>>().is_err() {
        arr = py.import("numpy")?.call_method1("asarray", (&arr, "float64"))?;
        converted = true;
    }
    let shape = arr.cast::<numpy::PyUntypedArray>().map_err(|e| PyTypeError::new_err(e.to_string()))?.shape();
    if shape.len() != 2 || shape[1] != 3 {
        return Err(BufferSizeError::new_err(format!("points must be an Nx3 array, got shape {shape:?}")));
    }
    out.clear();
    if let Ok(a) = arr.extract::<PyReadonlyArray2<'_, f32>>() {
        match a.as_slice() {
            Ok(s) if a.is_c_contiguous() => out.extend_from_slice(bytemuck::cast_slice::<f32, Vec3>(s)),
            _ => {
                let v = a.as_array();
                out.extend(v.rows().into_iter().map(|r| Vec3::new(r[0], r[1], r[2])));
            }
        }
    } else {
        let a: PyReadonlyArray2<'_, f64> = arr.extract()?;
        let v = a.as_array();
        out.extend(v.rows().into_iter().map(|r| Vec3::new(r[0] as f32, r[1] as f32, r[2] as f32)));
    }
    Ok(converted)
}

pub(crate) fn stats_dict<'py>(
    py: Python<'py>,
    s: &IntegrateStats,
    converted: bool,
    copied: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("valid", s.valid)?;
    d.set_item("invalid", s.invalid)?;
    d.set_item("bricks_allocated", s.bricks_allocated)?;
    d.set_item("bricks_visited", s.bricks_visited)?;
    d.set_item("bricks_changed", s.bricks_changed)?;
    d.set_item("allocate_ms", s.allocate_ms)?;
    d.set_item("integrate_ms", s.integrate_ms)?;
    d.set_item("converted", converted)?;
    d.set_item("copied", copied)?;
    Ok(d)
}

pub(crate) fn key_tuple<'py>(py: Python<'py>, k: SectorKey) -> PyResult<Bound<'py, PyTuple>> {
    PyTuple::new(py, [k.0.x, k.0.y, k.0.z])
}

/// Turn a `(vertices, faces, normals)` tuple into another library's mesh through
/// `occlude._convert` (optional imports, with an install hint when missing).
pub(crate) fn convert<'py>(py: Python<'py>, func: &str, mesh: Bound<'py, PyTuple>) -> PyResult<Bound<'py, PyAny>> {
    py.import("occlude._convert")?.call_method1(func, (mesh,))
}

/// Hand a mesh to numpy without copying: the vectors become the arrays' buffers.
pub(crate) fn mesh_arrays<'py>(py: Python<'py>, mesh: Mesh) -> PyResult<Bound<'py, PyTuple>> {
    let nv = mesh.positions.len();
    let nt = mesh.indices.len() / 3;
    let positions: Vec<f32> = bytemuck::cast_vec(mesh.positions);
    let normals: Vec<f32> = bytemuck::cast_vec(mesh.normals);
    let v: Bound<'py, PyArray2<f32>> = PyArray1::from_vec(py, positions).reshape([nv, 3])?;
    let f: Bound<'py, PyArray2<u32>> = PyArray1::from_vec(py, mesh.indices).reshape([nt, 3])?;
    let n: Bound<'py, PyArray2<f32>> = PyArray1::from_vec(py, normals).reshape([nv, 3])?;
    PyTuple::new(py, [v.into_any(), f.into_any(), n.into_any()])
}

/// The map and fusion keywords shared by `Reconstruction.config()` and `Engine.config()`,
/// under the constructors' names.
pub(crate) fn map_fusion_items(d: &Bound<'_, PyDict>, m: &MapConfig, f: &FusionConfig) -> PyResult<()> {
    d.set_item("voxel_size", m.voxel_size_m)?;
    d.set_item("sector_bricks", m.sector_bricks)?;
    d.set_item("truncation_voxels", f.truncation_voxels)?;
    d.set_item("max_weight", f.max_weight)?;
    d.set_item("min_weight_for_mesh", f.min_weight_for_mesh)?;
    d.set_item("max_depth", f.max_depth_m)?;
    d.set_item("min_depth", f.min_depth_m)?;
    d.set_item("depth_weighting", f.weighting == Weighting::InverseDepthSquared)?;
    d.set_item("allocation_stride", f.allocation_stride_px)?;
    d.set_item("carve_weight", f.carve_weight)?;
    Ok(())
}
