//! Spatial queries on `Reconstruction`: batched hit tests and signed distances over
//! [`occlude_core::query`], numpy in and numpy out. Misses and unknown distances are NaN
//! in the value arrays and `False` in the mask, so `positions[hit]` selects the hits.

use super::{read_points, BufferSizeError, OccludeError};
use glam::Vec3;
use numpy::{PyArray1, PyArray2, PyArrayMethods};
use occlude_core::QueryError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

pyo3::create_exception!(
    occlude,
    InvalidQuery,
    OccludeError,
    "A query had a non-finite or zero ray, a non-finite point, or a parameter out of range."
);

/// Add the query exception to the module.
pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("InvalidQuery", m.py().get_type::<InvalidQuery>())
}

/// `InvalidQuery` with the Rust message and, for a bad ray or point, its row `index`.
fn to_py(e: QueryError) -> PyErr {
    let err = InvalidQuery::new_err(e.to_string());
    if let QueryError::InvalidRay { index, .. } | QueryError::InvalidPoint { index, .. } = e {
        Python::attach(|py| {
            // Setting an attribute on a fresh exception cannot fail in practice; the
            // message carries the index anyway.
            let _ = err.value(py).setattr("index", index);
        });
    }
    err
}

/// Nx3 rows, or one 3-vector repeated `n` times (a shared ray origin).
fn read_rows(py: Python<'_>, a: &Bound<'_, PyAny>, n: Option<usize>, what: &str) -> PyResult<Vec<Vec3>> {
    let arr = py.import("numpy")?.call_method1("asarray", (a,))?;
    let ndim: usize = arr.getattr("ndim")?.extract()?;
    let mut out = Vec::new();
    if ndim == 1 {
        if let Some(n) = n {
            let v = super::parse_vec3(py, &arr, what)?;
            out.resize(n, v);
            return Ok(out);
        }
    }
    read_points(py, &arr, &mut out).map_err(|_| {
        BufferSizeError::new_err(format!(
            "{what} must be an Nx3 array{}",
            if n.is_some() { " or one 3-vector" } else { "" }
        ))
    })?;
    if let Some(n) = n {
        if out.len() != n {
            return Err(BufferSizeError::new_err(format!("{what} has {} rows, directions has {n}", out.len())));
        }
    }
    Ok(out)
}

fn vec3_array<'py>(py: Python<'py>, v: Vec<Vec3>) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let n = v.len();
    PyArray1::from_vec(py, bytemuck::cast_vec::<Vec3, f32>(v)).reshape([n, 3])
}

/// `Reconstruction.raycast`: see the stub for the contract.
pub(crate) fn raycast<'py>(
    py: Python<'py>,
    recon: &occlude_core::Reconstruction,
    origins: &Bound<'py, PyAny>,
    directions: &Bound<'py, PyAny>,
    max_distance: f32,
    min_weight: Option<f32>,
) -> PyResult<Bound<'py, PyDict>> {
    let dirs = read_rows(py, directions, None, "directions")?;
    let origins = read_rows(py, origins, Some(dirs.len()), "origins")?;
    let min_weight = min_weight.unwrap_or(recon.fusion_config().min_weight_for_mesh);
    let rays: Vec<(Vec3, Vec3)> = origins.into_iter().zip(dirs).collect();
    let q = recon.query();
    let hits = py.detach(|| q.raycast_batch(&rays, max_distance, min_weight)).map_err(to_py)?;
    let n = hits.len();
    let nan = Vec3::splat(f32::NAN);
    let mut mask = Vec::with_capacity(n);
    let (mut pos, mut nrm, mut dist, mut sec) =
        (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n * 3));
    for h in &hits {
        mask.push(h.is_some());
        pos.push(h.map_or(nan, |h| h.position));
        nrm.push(h.map_or(nan, |h| h.normal));
        dist.push(h.map_or(f32::NAN, |h| h.distance_m));
        sec.extend_from_slice(&h.map_or([0; 3], |h| h.sector.0.to_array()));
    }
    let d = PyDict::new(py);
    d.set_item("hit", PyArray1::from_vec(py, mask))?;
    d.set_item("positions", vec3_array(py, pos)?)?;
    d.set_item("normals", vec3_array(py, nrm)?)?;
    d.set_item("distances", PyArray1::from_vec(py, dist))?;
    d.set_item("sectors", PyArray1::from_vec(py, sec).reshape([n, 3])?)?;
    Ok(d)
}

/// `Reconstruction.distance`: see the stub for the contract.
pub(crate) fn distance<'py>(
    py: Python<'py>,
    recon: &occlude_core::Reconstruction,
    points: &Bound<'py, PyAny>,
    min_weight: Option<f32>,
) -> PyResult<Bound<'py, PyDict>> {
    let points = read_rows(py, points, None, "points")?;
    let min_weight = min_weight.unwrap_or(recon.fusion_config().min_weight_for_mesh);
    let q = recon.query();
    let samples = py.detach(|| q.distance_batch(&points, min_weight)).map_err(to_py)?;
    let known: Vec<bool> = samples.iter().map(Option::is_some).collect();
    let dist: Vec<f32> = samples.iter().map(|s| s.map_or(f32::NAN, |s| s.distance_m)).collect();
    let grad: Vec<Vec3> = samples.iter().map(|s| s.map_or(Vec3::splat(f32::NAN), |s| s.gradient)).collect();
    let d = PyDict::new(py);
    d.set_item("known", PyArray1::from_vec(py, known))?;
    d.set_item("distances", PyArray1::from_vec(py, dist))?;
    d.set_item("gradients", vec3_array(py, grad)?)?;
    Ok(d)
}
