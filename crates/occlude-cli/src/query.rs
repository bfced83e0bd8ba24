//! `occlude query`: hit tests and signed distances against a saved map file (the
//! engine's save format), printed as one JSON document on stdout. Beyond the truncation
//! band, distances can come from an ESDF over the points' surroundings (`--esdf-cell`).

use anyhow::{Context, Result};
use clap::Args;
use occlude_core::keys::BRICK_VOXELS;
use occlude_core::query::Esdf;
use occlude_core::{FusionConfig, MapQuery, TsdfMap};
use occlude_engine::{codec, persist};
use serde_json::json;
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub struct QueryArgs {
    /// Map file written by the engine (`Engine::save`).
    #[arg(long)]
    map: PathBuf,
    /// A ray `ox,oy,oz,dx,dy,dz` (world frame, metres; any non-zero direction length).
    /// Repeatable.
    #[arg(long = "ray", value_parser = floats::<6>, allow_hyphen_values = true)]
    rays: Vec<[f32; 6]>,
    /// A point `x,y,z` for a signed distance (inside the truncation band). Repeatable.
    #[arg(long = "point", value_parser = floats::<3>, allow_hyphen_values = true)]
    points: Vec<[f32; 3]>,
    /// How far rays reach, metres (0 to 10000).
    #[arg(long, default_value_t = 10.0, value_parser = crate::args::f32_in(0.0, 1e4))]
    max_distance: f32,
    /// Voxels with less accumulated weight count as unknown (0 to 255; default: the
    /// map's `min_weight_for_mesh`).
    #[arg(long, value_parser = crate::args::f32_in(0.0, 255.0))]
    min_weight: Option<f32>,
    /// Answer `--point`s beyond the truncation band from an ESDF with cells of this size,
    /// metres (0.01 to 1), over the points' bounding box grown by `--esdf-margin`.
    #[arg(long, value_parser = crate::args::f32_in(0.01, 1.0))]
    esdf_cell: Option<f32>,
    /// How far the ESDF's box reaches past the points, metres (0 to 50): surfaces
    /// farther than this from every point are not seen.
    #[arg(long, default_value_t = 2.0, value_parser = crate::args::f32_in(0.0, 50.0))]
    esdf_margin: f32,
}

/// `N` comma-separated numbers. NaN and infinities parse, so that the query itself
/// reports them (with the ray's index) like every other front end.
fn floats<const N: usize>(s: &str) -> Result<[f32; N], String> {
    let v: Vec<f32> = s
        .split(',')
        .map(|x| x.trim().parse::<f32>().map_err(|_| format!("'{x}' is not a number")))
        .collect::<Result<_, _>>()?;
    v.try_into().map_err(|v: Vec<f32>| format!("expected {N} comma-separated numbers, got {}", v.len()))
}

/// The voxels of a map file as a [`TsdfMap`], with the fusion config it was built with.
pub fn load_map(path: &Path) -> Result<(TsdfMap, FusionConfig)> {
    let (header, records) = persist::read_map_file(path).with_context(|| format!("reading map {}", path.display()))?;
    let mut map = TsdfMap::new(header.map).context("map file header")?;
    for (_, blob) in &records {
        let sector = codec::decode(blob)?;
        for (key, voxels) in sector.bricks.iter().zip(sector.voxels.chunks_exact(BRICK_VOXELS)) {
            let (slot, _) = map.allocate(*key);
            map.slot_voxels_mut(slot).copy_from_slice(voxels);
        }
    }
    Ok((map, header.fusion))
}

pub fn run(a: QueryArgs) -> Result<()> {
    if a.rays.is_empty() && a.points.is_empty() {
        anyhow::bail!("nothing to query: give at least one --ray or --point");
    }
    let (map, fusion) = load_map(&a.map)?;
    let q = MapQuery::new(&map, fusion.truncation_voxels)?;
    let min_weight = a.min_weight.unwrap_or(fusion.min_weight_for_mesh);
    let rays: Vec<_> =
        a.rays.iter().map(|r| (glam::Vec3::new(r[0], r[1], r[2]), glam::Vec3::new(r[3], r[4], r[5]))).collect();
    let hits = q.raycast_batch(&rays, a.max_distance, min_weight)?;
    let points: Vec<_> = a.points.iter().map(|p| glam::Vec3::from_array(*p)).collect();
    let dists = q.distance_batch(&points, min_weight)?;
    // Points outside the band, answered from an ESDF when asked for.
    let mut esdf_json = serde_json::Value::Null;
    let mut far = vec![None; points.len()];
    if let Some(cell) = a.esdf_cell.filter(|_| dists.iter().any(Option::is_none)) {
        let lo = points.iter().fold(glam::Vec3::INFINITY, |m, p| m.min(*p)) - a.esdf_margin;
        let hi = points.iter().fold(glam::Vec3::NEG_INFINITY, |m, p| m.max(*p)) + a.esdf_margin;
        // A box of one point with no margin still needs a cell.
        let mut esdf = Esdf::new(lo, hi.max(lo + cell), cell)
            .and_then(|e| e.with_min_weight(min_weight))
            .context("--esdf-cell / --esdf-margin")?;
        let stats = esdf.update(&q)?;
        for ((p, d), f) in points.iter().zip(&dists).zip(far.iter_mut()) {
            if d.is_none() {
                if let Some(dist) = esdf.distance(*p)? {
                    *f = Some((dist, esdf.gradient(*p)?));
                }
            }
        }
        esdf_json = json!({
            "min": lo.to_array(), "cell_m": cell, "dims": esdf.dims(), "build_ms": stats.ms,
        });
    }
    let rays_json: Vec<_> = rays
        .iter()
        .zip(&hits)
        .map(|((o, d), h)| match h {
            Some(h) => json!({
                "origin": o.to_array(), "direction": d.to_array(), "hit": true,
                "position": h.position.to_array(), "normal": h.normal.to_array(),
                "distance_m": h.distance_m, "sector": h.sector.0.to_array(),
            }),
            None => json!({ "origin": o.to_array(), "direction": d.to_array(), "hit": false }),
        })
        .collect();
    let points_json: Vec<_> = points
        .iter()
        .zip(&dists)
        .zip(&far)
        .map(|((p, s), f)| match (s, f) {
            (Some(s), _) => json!({
                "point": p.to_array(), "known": true, "distance_m": s.distance_m, "gradient": s.gradient.to_array(),
            }),
            (None, Some((d, g))) => json!({
                "point": p.to_array(), "known": true, "source": "esdf", "distance_m": d,
                "gradient": g.map(|g| g.to_array()),
            }),
            (None, None) => json!({ "point": p.to_array(), "known": false }),
        })
        .collect();
    let out = json!({
        "map": a.map.display().to_string(),
        "voxel_size_m": map.voxel_size_m(),
        "bricks": map.brick_count(),
        "max_distance_m": a.max_distance,
        "min_weight": min_weight,
        "rays": rays_json,
        "points": points_json,
        "esdf": esdf_json,
    });
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}
