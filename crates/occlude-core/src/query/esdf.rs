//! Euclidean signed distance field over a requested box, for distances beyond the
//! truncation band (robot and avatar clearance, "how far to the nearest wall").
//!
//! A dense grid of cells over the box is seeded from the TSDF: a cell whose centre lies
//! within one cell of the surface (observed, inside the band) is a site with its own
//! distance. Every cell then gets the exact Euclidean distance to the nearest site —
//! `sqrt(min_q |p - q|² + d_q²)` over sites `q` with surface distance `d_q` — from three
//! 1-D lower-envelope passes (Felzenszwalb & Huttenlocher), one per axis. It is negative
//! where the TSDF says the cell is behind a surface, positive elsewhere (unobserved cells
//! count as free: they have a distance, not a sign).
//!
//! Updates are incremental and exact: the map's sector versions say which sectors changed
//! since the last update, only their cells are re-seeded, and each pass recomputes only
//! the lines whose input changed, so an update equals a full rebuild bit for bit.

use super::sampler::{brick_of, floor, Corners, Sampler};
use super::{MapQuery, QueryError};
use crate::keys::{SectorKey, BRICK_SIDE};
use glam::{IVec3, Vec3};
use rayon::prelude::*;
use rustc_hash::FxHashMap;
use std::time::Instant;

/// Most cells an ESDF may hold (17 bytes each: ~140 MB).
pub const MAX_ESDF_CELLS: usize = 1 << 23;
/// Most cells along one axis (keeps the squared distances exact in `f32`).
pub const MAX_ESDF_AXIS_CELLS: usize = 4096;

/// What one [`Esdf::update`] did and cost.
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct EsdfStats {
    /// True when the whole grid was rebuilt (first update, or the map's geometry changed).
    pub full: bool,
    /// Map sectors in the box that changed since the previous update.
    pub sectors_changed: usize,
    /// Cells whose seed was recomputed from the TSDF.
    pub cells_reseeded: usize,
    /// Cells whose distance magnitude changed.
    pub cells_changed: usize,
    /// Cells whose sign (inside / outside) changed.
    pub signs_changed: usize,
    /// Wall time of the update, milliseconds.
    pub ms: f64,
    /// Of which re-seeding from the TSDF (the rest is propagation).
    pub seed_ms: f64,
}

/// A Euclidean signed distance field over an axis-aligned box, kept up to date from a
/// map with [`Esdf::update`].
#[derive(Clone, Debug)]
pub struct Esdf {
    origin: Vec3,
    cell_m: f32,
    dims: [usize; 3],
    min_weight: f32,
    /// Per cell (x fastest): squared distance to the surface in cells² at sites,
    /// infinity elsewhere.
    seed: Vec<f32>,
    /// After the x pass (x fastest).
    pass_x: Vec<f32>,
    /// After the y pass (x fastest).
    pass_y: Vec<f32>,
    /// Final squared distance, cells², z fastest (so the z pass writes whole columns).
    d2: Vec<f32>,
    /// Per cell (x fastest): observed behind a surface.
    inside: Vec<bool>,
    /// Voxel size, sector size and truncation of the map last seen.
    seen_map: Option<(f32, i32, f32)>,
    /// Version of each map sector (with bricks) in the box at the last update.
    versions: FxHashMap<SectorKey, u64>,
}

impl Esdf {
    /// An empty field over the box `[min, max]` with cubic cells of `cell_m` metres (the
    /// box is rounded up to whole cells). Only surfaces inside the box count, so make it
    /// reach past the space whose distances matter by the largest distance that matters.
    /// Voxels count as observed from a weight of 1;
    /// see [`Self::with_min_weight`]. Errors for a non-finite or empty box, a bad cell
    /// size, or more than [`MAX_ESDF_CELLS`] cells.
    pub fn new(min: Vec3, max: Vec3, cell_m: f32) -> Result<Self, QueryError> {
        let bad = |s: String| Err(QueryError::InvalidParameter(s));
        if !(min.is_finite() && max.is_finite()) {
            return bad(format!("ESDF box must be finite, got {min} .. {max}"));
        }
        if !(cell_m.is_finite() && cell_m > 0.0) {
            return bad(format!("ESDF cell size must be finite and > 0 m, got {cell_m}"));
        }
        let size = max - min;
        if size.min_element() <= 0.0 {
            return bad(format!("ESDF box is empty: {min} .. {max}"));
        }
        let mut dims = [0usize; 3];
        for (a, d) in dims.iter_mut().enumerate() {
            let n = (f64::from(size[a]) / f64::from(cell_m)).ceil();
            if n > MAX_ESDF_AXIS_CELLS as f64 {
                return bad(format!("ESDF box is {n} cells along axis {a}; at most {MAX_ESDF_AXIS_CELLS}"));
            }
            *d = (n as usize).max(1);
        }
        let cells = dims[0] * dims[1] * dims[2];
        if cells > MAX_ESDF_CELLS {
            return bad(format!("ESDF box has {cells} cells ({dims:?}); at most {MAX_ESDF_CELLS}"));
        }
        Ok(Esdf {
            origin: min,
            cell_m,
            dims,
            min_weight: 1.0,
            seed: vec![f32::INFINITY; cells],
            pass_x: vec![f32::INFINITY; cells],
            pass_y: vec![f32::INFINITY; cells],
            d2: vec![f32::INFINITY; cells],
            inside: vec![false; cells],
            seen_map: None,
            versions: FxHashMap::default(),
        })
    }

    /// The field reading only voxels with at least `min_weight` accumulated weight
    /// (0: any observed voxel). Takes effect at the next update, which rebuilds.
    pub fn with_min_weight(mut self, min_weight: f32) -> Result<Self, QueryError> {
        super::check_weight(min_weight)?;
        self.min_weight = min_weight;
        self.seen_map = None;
        Ok(self)
    }

    /// Cells per axis.
    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// Cell edge, metres.
    pub fn cell_m(&self) -> f32 {
        self.cell_m
    }

    /// Centre of cell `(x, y, z)`, metres.
    pub fn cell_centre(&self, x: usize, y: usize, z: usize) -> Vec3 {
        self.origin + (Vec3::new(x as f32, y as f32, z as f32) + 0.5) * self.cell_m
    }

    /// Signed distance at the centre of cell `(x, y, z)`, metres; `None` outside the grid
    /// or when the box holds no surface.
    pub fn cell_distance(&self, x: usize, y: usize, z: usize) -> Option<f32> {
        let [nx, ny, nz] = self.dims;
        if x >= nx || y >= ny || z >= nz {
            return None;
        }
        let d2 = self.d2[z + nz * (x + nx * y)];
        if d2 == f32::INFINITY {
            return None;
        }
        let d = d2.sqrt() * self.cell_m;
        Some(if self.inside[x + nx * (y + ny * z)] { -d } else { d })
    }

    /// Signed distance at a point, metres, trilinear between cell centres (clamped to
    /// the outer cells near the box faces). `Ok(None)` outside the box or when the box
    /// holds no surface.
    pub fn distance(&self, p: Vec3) -> Result<Option<f32>, QueryError> {
        super::check_point(0, p)?;
        Ok(self.corners(p).map(|c| c.value()))
    }

    /// Unit direction of increasing distance at a point (away from the nearest surface),
    /// from the trilinear field; `Ok(None)` where [`Self::distance`] is `None` or the
    /// field is flat.
    pub fn gradient(&self, p: Vec3) -> Result<Option<Vec3>, QueryError> {
        super::check_point(0, p)?;
        Ok(self.corners(p).and_then(|c| c.gradient().try_normalize()))
    }

    fn corners(&self, p: Vec3) -> Option<Corners> {
        let g = (p - self.origin) / self.cell_m;
        let size = Vec3::new(self.dims[0] as f32, self.dims[1] as f32, self.dims[2] as f32);
        if !(g.cmpge(Vec3::ZERO).all() && g.cmple(size).all()) {
            return None;
        }
        // Cell-centre coordinates, clamped so the 8 corners stay in the grid.
        let c = (g - 0.5).clamp(Vec3::ZERO, (size - 1.0).max(Vec3::ZERO));
        let base = c.floor();
        let frac = c - base;
        let b = [base.x as usize, base.y as usize, base.z as usize];
        let mut values = [0.0f32; 8];
        for (i, v) in values.iter_mut().enumerate() {
            let x = (b[0] + (i & 1)).min(self.dims[0] - 1);
            let y = (b[1] + (i >> 1 & 1)).min(self.dims[1] - 1);
            let z = (b[2] + (i >> 2)).min(self.dims[2] - 1);
            *v = self.cell_distance(x, y, z)?;
        }
        Some(Corners { values, frac })
    }

    /// Bring the field up to date with `q`'s map: re-seed the cells of the sectors whose
    /// version changed since the last update and propagate. The first update (or one
    /// after the map's voxel size, sector size or truncation changed) rebuilds it all.
    /// Errors when the box reaches outside the map's addressable extent.
    pub fn update(&mut self, q: &MapQuery<'_>) -> Result<EsdfStats, QueryError> {
        let t0 = Instant::now();
        let map = q.map();
        let cfg = map.config();
        let far = self.origin + Vec3::new(self.dims[0] as f32, self.dims[1] as f32, self.dims[2] as f32) * self.cell_m;
        if !(cfg.within_extent(self.origin, cfg.brick_size_m()) && cfg.within_extent(far, cfg.brick_size_m())) {
            return Err(QueryError::InvalidParameter(format!(
                "ESDF box {} .. {far} reaches outside the map's extent (±{} m)",
                self.origin,
                cfg.extent_m()
            )));
        }
        let geometry = (cfg.voxel_size_m, cfg.sector_bricks, q.truncation_voxels);
        let full = self.seen_map != Some(geometry);
        // Sectors whose voxels a cell's trilinear stencil can read.
        let side = cfg.sector_bricks * BRICK_SIDE;
        let vs = cfg.voxel_size_m;
        let vlo = (self.origin / vs).floor().as_ivec3() - 1;
        let vhi = (far / vs).floor().as_ivec3() + 1;
        let (slo, shi) = (vlo.div_euclid(IVec3::splat(side)), vhi.div_euclid(IVec3::splat(side)));
        let mut versions = FxHashMap::default();
        for sk in map.sector_keys() {
            if sk.0.cmpge(slo).all() && sk.0.cmple(shi).all() {
                if let Some(s) = map.sector(sk) {
                    versions.insert(sk, s.version);
                }
            }
        }
        let mut changed: Vec<SectorKey> = if full {
            // Everything: cells of sectors without bricks are unknown, the rest re-seeded.
            self.seed.fill(f32::INFINITY);
            self.inside.fill(false);
            versions.keys().copied().collect()
        } else {
            let mut c: Vec<SectorKey> =
                versions.iter().filter(|(k, v)| self.versions.get(k) != Some(v)).map(|(k, _)| *k).collect();
            c.extend(self.versions.keys().filter(|k| !versions.contains_key(k)));
            c
        };
        changed.sort_unstable();
        let sectors_changed = changed.len();
        self.versions = versions;
        self.seen_map = Some(geometry);

        let [nx, ny, nz] = self.dims;
        let trunc_m = q.truncation_voxels * vs;
        let n = cfg.sector_bricks;
        let mut stats = EsdfStats { full, sectors_changed, ..EsdfStats::default() };
        // Each cell belongs to the sector of the voxel at the floor of its centre (the
        // first corner of its trilinear stencil; the other corners lie in that sector or
        // in border bricks of its neighbours, whose changes bump this sector too).
        let this = &*self;
        // Only the cells whose seed or sign differs come back (the apply loop is serial).
        let seeds: Vec<SectorSeeds> = changed
            .par_iter()
            .map_init(
                || Sampler::new(map, this.min_weight),
                |s, &sk| {
                    let mut bits = vec![0u64; ((n * n * n) as usize).div_ceil(64)];
                    for b in map.sector_brick_keys(sk) {
                        let l = b.0 - sk.0 * n;
                        let i = (l.x + n * (l.y + n * l.z)) as usize;
                        bits[i / 64] |= 1 << (i % 64);
                    }
                    let (mut seen, mut out) = (0, Vec::new());
                    let Some((lo, hi)) = this.cells_near(sk, side, vs) else { return (seen, out) };
                    for z in lo[2]..hi[2] {
                        for y in lo[1]..hi[1] {
                            for x in lo[0]..hi[0] {
                                let c = this.cell_centre(x, y, z);
                                let v = floor(s.to_grid(c));
                                let l = brick_of(v).0 - sk.0 * n;
                                if l.min_element() < 0 || l.max_element() >= n {
                                    continue;
                                }
                                let i = (l.x + n * (l.y + n * l.z)) as usize;
                                let seed = if bits[i / 64] >> (i % 64) & 1 == 1 {
                                    seed_of(s, c, trunc_m, this.cell_m)
                                } else {
                                    (f32::INFINITY, false)
                                };
                                let cell = x + nx * (y + ny * z);
                                seen += 1;
                                if this.seed[cell].to_bits() != seed.0.to_bits() || this.inside[cell] != seed.1 {
                                    out.push((cell, seed.0, seed.1));
                                }
                            }
                        }
                    }
                    (seen, out)
                },
            )
            .collect();
        let mut rows = vec![full; ny * nz];
        let mut signs = 0;
        stats.cells_reseeded = seeds.iter().map(|(n, _)| n).sum();
        for (i, f, inside) in seeds.into_iter().flat_map(|(_, v)| v) {
            if self.seed[i].to_bits() != f.to_bits() {
                self.seed[i] = f;
                rows[i / nx] = true;
            }
            if self.inside[i] != inside {
                self.inside[i] = inside;
                signs += 1;
            }
        }
        stats.signs_changed = signs;
        stats.seed_ms = t0.elapsed().as_secs_f64() * 1e3;
        let cols_y = self.pass_x_rows(&rows);
        let cols_z = self.pass_y_cols(&cols_y);
        stats.cells_changed = self.pass_z_cols(&cols_z);
        stats.ms = t0.elapsed().as_secs_f64() * 1e3;
        Ok(stats)
    }

    /// Cell index ranges that hold every cell whose centre lies in sector `sk` (a
    /// cell or so wider; callers test membership exactly). `None` when none do.
    fn cells_near(&self, sk: SectorKey, side: i32, vs: f32) -> Option<([usize; 3], [usize; 3])> {
        let lo = (sk.0 * side).as_vec3() * vs;
        let hi = ((sk.0 + 1) * side).as_vec3() * vs;
        let mut r = ([0; 3], [0; 3]);
        for a in 0..3 {
            let i0 = ((lo[a] - self.origin[a]) / self.cell_m - 0.5).floor() as i64 - 1;
            let i1 = ((hi[a] - self.origin[a]) / self.cell_m - 0.5).ceil() as i64 + 2;
            let n = self.dims[a] as i64;
            r.0[a] = i0.clamp(0, n) as usize;
            r.1[a] = i1.clamp(0, n) as usize;
            if r.0[a] >= r.1[a] {
                return None;
            }
        }
        Some(r)
    }

    /// x pass over the marked rows (`y + ny·z`); returns the (x, z) columns whose output
    /// changed, as a mask indexed `x + nx·z`.
    fn pass_x_rows(&mut self, rows: &[bool]) -> Vec<bool> {
        let [nx, ny, nz] = self.dims;
        let seed = &self.seed;
        let changed: Vec<(usize, Vec<usize>)> = self
            .pass_x
            .par_chunks_mut(nx)
            .enumerate()
            .filter(|(r, _)| rows[*r])
            .map_init(Envelope::default, |e, (r, out)| {
                let xs = e.transform(&seed[r * nx..(r + 1) * nx], out).to_vec();
                (r, xs)
            })
            .collect();
        let mut cols = vec![false; nx * nz];
        for (r, xs) in changed {
            let z = r / ny;
            for x in xs {
                cols[x + nx * z] = true;
            }
        }
        cols
    }

    /// y pass over the marked (x, z) columns; returns the changed (x, y) columns, indexed
    /// `x + nx·y`.
    fn pass_y_cols(&mut self, cols: &[bool]) -> Vec<bool> {
        let [nx, ny, _] = self.dims;
        let slab = nx * ny;
        let input = &self.pass_x;
        let changed: Vec<Vec<usize>> = self
            .pass_y
            .par_chunks_mut(slab)
            .enumerate()
            .map_init(
                || (Envelope::default(), vec![0.0f32; ny], vec![0.0f32; ny]),
                |(e, f, out), (z, dst)| {
                    let mut hit = Vec::new();
                    for x in (0..nx).filter(|x| cols[x + nx * z]) {
                        for (y, v) in f.iter_mut().enumerate() {
                            *v = input[z * slab + x + nx * y];
                        }
                        for (y, v) in out.iter_mut().enumerate() {
                            *v = dst[x + nx * y];
                        }
                        for &y in e.transform(f, out) {
                            dst[x + nx * y] = out[y];
                            hit.push(x + nx * y);
                        }
                    }
                    hit
                },
            )
            .collect();
        let mut next = vec![false; slab];
        for c in changed.into_iter().flatten() {
            next[c] = true;
        }
        next
    }

    /// z pass over the marked (x, y) columns; returns how many cells changed.
    fn pass_z_cols(&mut self, cols: &[bool]) -> usize {
        let [nx, ny, nz] = self.dims;
        let slab = nx * ny;
        let input = &self.pass_y;
        self.d2
            .par_chunks_mut(nz)
            .enumerate()
            .filter(|(c, _)| cols[*c])
            .map_init(
                || (Envelope::default(), vec![0.0f32; nz]),
                |(e, f), (c, out)| {
                    for (z, v) in f.iter_mut().enumerate() {
                        *v = input[c + slab * z];
                    }
                    e.transform(f, out).len()
                },
            )
            .sum()
    }
}

/// A cell's seed from the TSDF at its centre: `(squared distance in cells² if the
/// surface is within one cell else infinity, observed behind a surface)`.
fn seed_of(s: &mut Sampler<'_>, centre: Vec3, trunc_m: f32, cell_m: f32) -> (f32, bool) {
    let Some(v) = s.value(centre) else { return (f32::INFINITY, false) };
    // 1.0 is fusion's clamp beyond the band: "at least the truncation distance".
    if v.abs() < 0.999 {
        let d = v * trunc_m / cell_m;
        if d.abs() <= 1.0 {
            return (d * d, v < 0.0);
        }
    }
    (f32::INFINITY, v < 0.0)
}

/// Of one re-seeded sector: how many cells were looked at, and `(cell, seed, inside)`
/// for those that differ from the field's.
type SectorSeeds = (usize, Vec<(usize, f32, bool)>);

/// Scratch for the 1-D lower envelope of parabolas.
#[derive(Default)]
struct Envelope {
    /// Sites of the parabolas on the envelope.
    sites: Vec<usize>,
    /// Where each starts being the lowest.
    starts: Vec<f64>,
    /// Indices the last transform changed.
    changed: Vec<usize>,
}

impl Envelope {
    /// Exact 1-D squared distance transform `out[q] = min_p (q - p)² + f[p]` (infinite
    /// `f`: no site there). Writes only the entries that change and returns them.
    fn transform(&mut self, f: &[f32], out: &mut [f32]) -> &[usize] {
        self.sites.clear();
        self.starts.clear();
        for (q, &fq) in f.iter().enumerate() {
            if fq == f32::INFINITY {
                continue;
            }
            let (qf, fq) = (q as f64, f64::from(fq));
            let mut s = f64::NEG_INFINITY;
            while let (Some(&p), Some(&start)) = (self.sites.last(), self.starts.last()) {
                let (pf, fp) = (p as f64, f64::from(f[p]));
                s = ((fq + qf * qf) - (fp + pf * pf)) / (2.0 * (qf - pf));
                if s <= start {
                    self.sites.pop();
                    self.starts.pop();
                    s = f64::NEG_INFINITY;
                } else {
                    break;
                }
            }
            self.sites.push(q);
            self.starts.push(s);
        }
        self.changed.clear();
        let mut k = 0;
        for (q, o) in out.iter_mut().enumerate() {
            let v = if self.sites.is_empty() {
                f32::INFINITY
            } else {
                while k + 1 < self.sites.len() && self.starts[k + 1] < q as f64 {
                    k += 1;
                }
                let p = self.sites[k];
                let dq = q as f32 - p as f32;
                dq * dq + f[p]
            };
            if o.to_bits() != v.to_bits() {
                *o = v;
                self.changed.push(q);
            }
        }
        &self.changed
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::pipeline::Reconstruction;
    use crate::{DepthData, DepthFrame, FusionConfig, Intrinsics, MapConfig, Pose};

    fn frame(eye: Vec3, depth_m: f32) -> DepthFrame {
        let k = Intrinsics { width: 64, height: 48, fx: 40.0, fy: 40.0, cx: 31.5, cy: 23.5 };
        DepthFrame {
            intrinsics: k,
            depth: DepthData::F32(vec![depth_m; k.pixels()]),
            world_from_camera: Pose::look_at(eye, eye + Vec3::Z, Vec3::Y),
            timestamp_s: 0.0,
            camera_id: 0,
        }
    }

    #[test]
    fn one_d_transform_matches_brute_force() {
        let f = [f32::INFINITY, 4.0, f32::INFINITY, f32::INFINITY, 0.25, f32::INFINITY, 9.0, 0.0, f32::INFINITY];
        let mut out = vec![f32::NAN; f.len()];
        let mut e = Envelope::default();
        assert_eq!(e.transform(&f, &mut out).len(), f.len());
        for (q, &o) in out.iter().enumerate() {
            let brute =
                f.iter().enumerate().map(|(p, &fp)| (q as f32 - p as f32).powi(2) + fp).fold(f32::INFINITY, f32::min);
            assert_eq!(o, brute, "at {q}");
        }
        let mut none = vec![0.0; 3];
        Envelope::default().transform(&[f32::INFINITY; 3], &mut none);
        assert!(none.iter().all(|v| v.is_infinite()));
    }

    #[test]
    fn distances_match_brute_force_over_the_seeds_and_the_wall() {
        // A wall at z = 0.5 seen from z = -0.5.
        let mut r = Reconstruction::new(MapConfig::with_voxel_size(0.02), FusionConfig::default()).unwrap();
        r.integrate(&frame(Vec3::new(0.0, 0.0, -0.5), 1.0)).unwrap();
        let mut e = Esdf::new(Vec3::new(-0.3, -0.2, -0.4), Vec3::new(0.3, 0.2, 0.6), 0.05).unwrap();
        let s = e.update(&r.query()).unwrap();
        assert!(s.full && s.cells_changed > 0, "{s:?}");
        let [nx, ny, nz] = e.dims();
        let sites: Vec<(Vec3, f32)> = (0..nx * ny * nz)
            .filter(|&i| e.seed[i].is_finite())
            .map(|i| (e.cell_centre(i % nx, i / nx % ny, i / (nx * ny)), e.seed[i]))
            .collect();
        assert!(!sites.is_empty());
        for z in 0..nz {
            for y in 0..ny {
                for x in 0..nx {
                    let c = e.cell_centre(x, y, z);
                    let brute = sites
                        .iter()
                        .map(|&(p, f)| ((c - p) / e.cell_m()).length_squared() + f)
                        .fold(f32::INFINITY, f32::min);
                    let d = e.cell_distance(x, y, z).unwrap();
                    assert!((d.abs() - brute.sqrt() * e.cell_m()).abs() < 1e-5, "{x} {y} {z}: {d} vs {brute}");
                    // In front of the wall the distance is the distance to the plane.
                    if c.z < 0.4 && c.x.abs() < 0.2 && c.y.abs() < 0.1 {
                        assert!((d - (0.5 - c.z)).abs() < 0.6 * e.cell_m(), "{c}: {d}");
                    }
                }
            }
        }
        // Behind the wall (observed inside the band) the distance is negative.
        assert!(e.distance(Vec3::new(0.0, 0.0, 0.54)).unwrap().unwrap() < 0.0);
        let g = e.gradient(Vec3::new(0.0, 0.0, 0.2)).unwrap().unwrap();
        assert!(g.dot(-Vec3::Z) > 0.99, "{g}");
        assert_eq!(e.distance(Vec3::new(0.0, 0.0, 5.0)).unwrap(), None);
    }

    #[test]
    fn incremental_updates_equal_a_full_rebuild() {
        let mut r = Reconstruction::new(MapConfig::with_voxel_size(0.02), FusionConfig::default()).unwrap();
        let (lo, hi) = (Vec3::new(-1.0, -0.6, -0.3), Vec3::new(1.2, 0.6, 1.4));
        let mut inc = Esdf::new(lo, hi, 0.05).unwrap();
        r.integrate(&frame(Vec3::new(0.0, 0.0, -0.5), 1.2)).unwrap();
        assert!(inc.update(&r.query()).unwrap().full);
        let unchanged = inc.update(&r.query()).unwrap();
        assert_eq!((unchanged.sectors_changed, unchanged.cells_changed), (0, 0), "{unchanged:?}");
        // New surfaces nearer and to the side, then the first wall carved away.
        for (eye, depth) in [(Vec3::new(0.6, 0.0, -0.5), 0.8), (Vec3::new(0.0, 0.0, -0.5), 0.6)] {
            for _ in 0..3 {
                r.integrate(&frame(eye, depth)).unwrap();
            }
            let s = inc.update(&r.query()).unwrap();
            assert!(!s.full && s.sectors_changed > 0 && s.cells_changed > 0, "{s:?}");
            let mut fresh = Esdf::new(lo, hi, 0.05).unwrap();
            fresh.update(&r.query()).unwrap();
            assert_eq!(inc.d2, fresh.d2);
            assert_eq!(inc.inside, fresh.inside);
        }
    }

    #[test]
    fn bad_boxes_and_points_are_errors() {
        let v = Vec3::ONE;
        assert!(Esdf::new(Vec3::ZERO, Vec3::new(f32::NAN, 1.0, 1.0), 0.05).is_err());
        assert!(Esdf::new(Vec3::ZERO, Vec3::new(1.0, 0.0, 1.0), 0.05).is_err());
        assert!(Esdf::new(v, Vec3::ZERO, 0.05).is_err());
        assert!(Esdf::new(Vec3::ZERO, v, 0.0).is_err());
        assert!(Esdf::new(Vec3::ZERO, v, f32::INFINITY).is_err());
        assert!(Esdf::new(Vec3::ZERO, Vec3::splat(100.0), 0.05).is_err());
        assert!(Esdf::new(Vec3::ZERO, v, 0.05).unwrap().with_min_weight(-1.0).is_err());
        let mut e = Esdf::new(Vec3::ZERO, v, 0.05).unwrap();
        assert!(matches!(e.distance(Vec3::splat(f32::NAN)), Err(QueryError::InvalidPoint { .. })));
        // An empty map: no surface, no distance.
        let r = Reconstruction::new(MapConfig::default(), FusionConfig::default()).unwrap();
        e.update(&r.query()).unwrap();
        assert_eq!(e.distance(Vec3::splat(0.5)).unwrap(), None);
        // A box past the map's addressable extent.
        let mut far = Esdf::new(Vec3::splat(3e4), Vec3::splat(3e4 + 1.0), 0.05).unwrap();
        assert!(far.update(&r.query()).is_err());
    }
}
