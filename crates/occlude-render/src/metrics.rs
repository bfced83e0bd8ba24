//! Occlusion correctness against ground-truth depth.
//!
//! A hologram pixel is *truly visible* iff its depth is less than the true scene depth
//! (ray cast of the ground-truth scene at the same pixel centre); the renderer says it is
//! visible iff its depth is less than the occluder (mesh or hybrid) depth. Edge pixels are
//! hologram pixels whose visibility differs from some hologram pixel in their 3×3
//! neighbourhood; the edge error of a predicted edge pixel is its distance in pixels to
//! the nearest ground-truth edge pixel (exact Euclidean distance transform).
//!
//! Both sides of a visibility boundary are edge pixels, so an exact prediction has
//! distance 0 everywhere and a boundary shifted by `s` whole pixels gives distances
//! `s − 1` and `s`: "within 2 px" accepts shifts of up to 2 px (and half of the pixels
//! of a 3 px shift). The predicted and the true visibility are sampled at the same pixel
//! centres (the rasteriser's and [`truth_depth`]'s), and both use the same strict test
//! `hologram_z < occluder_z`, so a perfect occluder mesh measures as exact (test
//! `exact_room_mesh_gives_exact_occlusion`).
//!
//! Ground truth may be unknown at some pixels (a real sensor's depth holes): a NaN truth
//! depth excludes the pixel from every count, as if no hologram covered it.

use crate::camera::Camera;
use glam::Vec3;
use rayon::prelude::*;
use serde::Serialize;

/// Edge-error statistics, pixels.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct EdgeStats {
    /// Predicted edge pixels.
    pub predicted_edge_pixels: usize,
    /// Ground-truth edge pixels.
    pub truth_edge_pixels: usize,
    /// Median distance, predicted edge → nearest true edge, px.
    pub p50_px: f64,
    /// 95th percentile, px.
    pub p95_px: f64,
    /// 99th percentile, px.
    pub p99_px: f64,
    /// Largest, px (capped at the image diagonal when there is no true edge at all).
    pub max_px: f64,
    /// Share of predicted edge pixels within 2 px of a true edge (1 when there are none).
    pub within_2px: f64,
    /// Share of true edge pixels within 2 px of a predicted edge (misses lower it).
    pub truth_within_2px: f64,
}

/// Occlusion correctness of one view (or several, merged by [`OcclusionMetrics::merge`]).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct OcclusionMetrics {
    /// Pixels covered by a hologram.
    pub hologram_pixels: usize,
    /// Share of hologram pixels whose visibility is right.
    pub visibility_correct: f64,
    /// Share of hologram pixels shown although truly hidden.
    pub false_visible: f64,
    /// Share of hologram pixels hidden although truly visible.
    pub false_hidden: f64,
    /// Share of hologram pixels truly visible.
    pub truly_visible: f64,
    /// Edge errors.
    pub edges: EdgeStats,
    #[serde(skip)]
    edge_dists: Samples,
    #[serde(skip)]
    truth_dists: Samples,
    #[serde(skip)]
    counts: [usize; 4], // correct, false visible, false hidden, truly visible
}

/// Sorted distance samples (Debug prints only their number).
#[derive(Clone, Default, PartialEq)]
struct Samples(Vec<f32>);

impl std::fmt::Debug for Samples {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} samples", self.0.len())
    }
}

/// True scene z-depth per pixel centre (infinity where the ray hits nothing within range),
/// from the scene's ray cast (distance along a unit ray from an origin, up to a range).
pub fn truth_depth(
    raycast: impl Fn(Vec3, Vec3, f32) -> Option<f32> + Sync,
    cam: &Camera,
    max_range_m: f32,
) -> Vec<f32> {
    let k = cam.intrinsics;
    let w = k.width as usize;
    let mut out = vec![f32::INFINITY; k.pixels()];
    out.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        for (u, px) in row.iter_mut().enumerate() {
            let (dir, len) = cam.ray(u as f32, v as f32);
            if let Some(t) = raycast(cam.world_from_camera.translation, dir, max_range_m) {
                *px = t / len;
            }
        }
    });
    out
}

// `x` indexes the row and, through `i`, the neighbourhood: the loop reads clearer indexed.
#[allow(clippy::needless_range_loop)]
fn edge_map(present: &[bool], vis: &[bool], w: usize, h: usize) -> Vec<bool> {
    let mut e = vec![false; w * h];
    e.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for x in 0..w {
            let i = y * w + x;
            if !present[i] {
                continue;
            }
            'n: for dy in -1i32..=1 {
                for dx in -1i32..=1 {
                    let (xx, yy) = (x as i32 + dx, y as i32 + dy);
                    if xx < 0 || yy < 0 || xx >= w as i32 || yy >= h as i32 {
                        continue;
                    }
                    let j = yy as usize * w + xx as usize;
                    if present[j] && vis[j] != vis[i] {
                        row[x] = true;
                        break 'n;
                    }
                }
            }
        }
    });
    e
}

const FAR: f32 = 1e12;

/// 1-D squared distance transform (Felzenszwalb & Huttenlocher) of `f` into `d`; `f`
/// holds 0 at seeds and [`FAR`] elsewhere.
fn dt1(f: &[f32], d: &mut [f32], v: &mut [usize], z: &mut [f32]) {
    let n = f.len();
    let mut k = 0usize;
    v[0] = 0;
    z[0] = f32::NEG_INFINITY;
    z[1] = f32::INFINITY;
    let inter = |q: usize, p: usize| {
        let (qf, pf) = (q as f64, p as f64);
        (((f[q] as f64 + qf * qf) - (f[p] as f64 + pf * pf)) / (2.0 * (qf - pf))) as f32
    };
    for q in 1..n {
        let mut s = inter(q, v[k]);
        while s <= z[k] {
            k -= 1;
            s = inter(q, v[k]);
        }
        k += 1;
        v[k] = q;
        z[k] = s;
        z[k + 1] = f32::INFINITY;
    }
    k = 0;
    for (q, dq) in d.iter_mut().enumerate() {
        while z[k + 1] < q as f32 {
            k += 1;
        }
        let p = v[k];
        *dq = ((q as f32 - p as f32).powi(2) + f[p]).min(FAR);
    }
}

/// Exact Euclidean distance (px) from every pixel to the nearest `true` pixel of `seeds`.
pub fn distance_transform(seeds: &[bool], w: usize, h: usize) -> Vec<f32> {
    let mut g: Vec<f32> = seeds.iter().map(|&s| if s { 0.0 } else { FAR }).collect();
    // Columns.
    let mut cols = vec![0.0f32; w * h];
    (0..w)
        .into_par_iter()
        .map(|x| {
            let f: Vec<f32> = (0..h).map(|y| g[y * w + x]).collect();
            let mut d = vec![0.0; h];
            let (mut v, mut z) = (vec![0usize; h], vec![0.0f32; h + 1]);
            dt1(&f, &mut d, &mut v, &mut z);
            d
        })
        .collect::<Vec<_>>()
        .into_iter()
        .enumerate()
        .for_each(|(x, d)| {
            for y in 0..h {
                cols[y * w + x] = d[y];
            }
        });
    g.par_chunks_mut(w).zip(cols.par_chunks(w)).for_each(|(out, f)| {
        let (mut v, mut z) = (vec![0usize; w], vec![0.0f32; w + 1]);
        dt1(f, out, &mut v, &mut z);
        out.iter_mut().for_each(|x| *x = if *x >= FAR * 0.5 { f32::INFINITY } else { x.sqrt() });
    });
    g
}

fn pct(sorted: &[f32], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i] as f64
}

impl OcclusionMetrics {
    /// Measure one view: hologram depth, the occluder depth the renderer used, and the
    /// true scene depth (all z-depth, metres, infinity = none, NaN truth = unknown: the
    /// pixel is left out), `w × h`.
    pub fn evaluate(holo_z: &[f32], occ_z: &[f32], truth_z: &[f32], w: usize, h: usize) -> OcclusionMetrics {
        let present: Vec<bool> = holo_z.iter().zip(truth_z).map(|(z, t)| z.is_finite() && !t.is_nan()).collect();
        let truth: Vec<bool> = holo_z.iter().zip(truth_z).map(|(&hz, &tz)| hz < tz).collect();
        let pred: Vec<bool> = holo_z.iter().zip(occ_z).map(|(&hz, &oz)| hz < oz).collect();
        let mut counts = [0usize; 4];
        for i in 0..w * h {
            if !present[i] {
                continue;
            }
            counts[3] += truth[i] as usize;
            match (pred[i], truth[i]) {
                (p, t) if p == t => counts[0] += 1,
                (true, false) => counts[1] += 1,
                _ => counts[2] += 1,
            }
        }
        let te = edge_map(&present, &truth, w, h);
        let pe = edge_map(&present, &pred, w, h);
        let cap = ((w * w + h * h) as f32).sqrt();
        let dt_truth = distance_transform(&te, w, h);
        let dt_pred = distance_transform(&pe, w, h);
        let mut edge_dists: Vec<f32> = (0..w * h).filter(|&i| pe[i]).map(|i| dt_truth[i].min(cap)).collect();
        let mut truth_dists: Vec<f32> = (0..w * h).filter(|&i| te[i]).map(|i| dt_pred[i].min(cap)).collect();
        edge_dists.sort_by(f32::total_cmp);
        truth_dists.sort_by(f32::total_cmp);
        let mut m = OcclusionMetrics {
            edge_dists: Samples(edge_dists),
            truth_dists: Samples(truth_dists),
            counts,
            ..Default::default()
        };
        m.finish();
        m
    }

    /// Merge another view's measurements into this one (pixel-weighted).
    pub fn merge(&mut self, other: &OcclusionMetrics) {
        for i in 0..4 {
            self.counts[i] += other.counts[i];
        }
        self.edge_dists.0.extend_from_slice(&other.edge_dists.0);
        self.edge_dists.0.sort_by(f32::total_cmp);
        self.truth_dists.0.extend_from_slice(&other.truth_dists.0);
        self.truth_dists.0.sort_by(f32::total_cmp);
        self.finish();
    }

    fn finish(&mut self) {
        let n: usize = self.counts[..3].iter().sum();
        self.hologram_pixels = n;
        let share = |c: usize| if n == 0 { 1.0 } else { c as f64 / n as f64 };
        self.visibility_correct = share(self.counts[0]);
        self.false_visible = if n == 0 { 0.0 } else { share(self.counts[1]) };
        self.false_hidden = if n == 0 { 0.0 } else { share(self.counts[2]) };
        self.truly_visible = if n == 0 { 0.0 } else { share(self.counts[3]) };
        let within = |d: &[f32]| {
            if d.is_empty() {
                1.0
            } else {
                d.iter().filter(|&&x| x <= 2.0).count() as f64 / d.len() as f64
            }
        };
        let d = &self.edge_dists.0;
        self.edges = EdgeStats {
            predicted_edge_pixels: d.len(),
            truth_edge_pixels: self.truth_dists.0.len(),
            p50_px: pct(d, 0.5),
            p95_px: pct(d, 0.95),
            p99_px: pct(d, 0.99),
            max_px: d.last().copied().unwrap_or(0.0) as f64,
            within_2px: within(d),
            truth_within_2px: within(&self.truth_dists.0),
        };
    }
}

/// Truly-visible share aside, an image of the errors: green correct visible, blue
/// correct hidden, red false visible, yellow false hidden, grey truth unknown, black no
/// hologram.
pub fn error_rgba(holo_z: &[f32], occ_z: &[f32], truth_z: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(holo_z.len() * 4);
    for i in 0..holo_z.len() {
        let px: [u8; 4] = if !holo_z[i].is_finite() {
            [0, 0, 0, 255]
        } else if truth_z[i].is_nan() {
            [110, 110, 110, 255]
        } else {
            match (holo_z[i] < occ_z[i], holo_z[i] < truth_z[i]) {
                (true, true) => [40, 200, 60, 255],
                (false, false) => [50, 90, 220, 255],
                (true, false) => [230, 30, 30, 255],
                (false, true) => [240, 220, 30, 255],
            }
        };
        out.extend_from_slice(&px);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distance_transform_is_exact() {
        let (w, h) = (17, 11);
        let mut s = vec![false; w * h];
        s[3 * w + 4] = true;
        s[9 * w + 15] = true;
        let d = distance_transform(&s, w, h);
        for y in 0..h {
            for x in 0..w {
                let a = ((x as f32 - 4.0).powi(2) + (y as f32 - 3.0).powi(2)).sqrt();
                let b = ((x as f32 - 15.0).powi(2) + (y as f32 - 9.0).powi(2)).sqrt();
                assert!((d[y * w + x] - a.min(b)).abs() < 1e-4, "{x},{y}: {} vs {}", d[y * w + x], a.min(b));
            }
        }
        assert!(distance_transform(&[false; 12], 4, 3).iter().all(|x| x.is_infinite()));
    }

    #[test]
    fn unknown_truth_pixels_are_left_out() {
        let (w, h) = (10, 4);
        let holo = vec![1.0f32; w * h];
        let occ = vec![9.0f32; w * h];
        // Truth hides the hologram on the left half, unknown on the right half.
        let truth: Vec<f32> = (0..w * h).map(|i| if i % w < 5 { 0.5 } else { f32::NAN }).collect();
        let m = OcclusionMetrics::evaluate(&holo, &occ, &truth, w, h);
        assert_eq!(m.hologram_pixels, 20);
        assert_eq!(m.false_visible, 1.0);
        assert_eq!(m.edges.predicted_edge_pixels, 0);
        assert_eq!(m.edges.truth_edge_pixels, 0);
    }

    #[test]
    fn shifted_occluder_edge_is_measured_in_pixels() {
        let (w, h) = (40, 30);
        let holo = vec![1.0f32; w * h];
        // Truth: occluder on the left 20 columns; prediction: left 25 columns. Edge pixels
        // are the two columns either side of each boundary: 19/20 and 24/25.
        let truth: Vec<f32> = (0..w * h).map(|i| if i % w < 20 { 0.5 } else { 9.0 }).collect();
        let pred: Vec<f32> = (0..w * h).map(|i| if i % w < 25 { 0.5 } else { 9.0 }).collect();
        let m = OcclusionMetrics::evaluate(&holo, &pred, &truth, w, h);
        assert_eq!(m.hologram_pixels, w * h);
        assert!((m.false_hidden - 5.0 / 40.0).abs() < 1e-9);
        assert_eq!(m.false_visible, 0.0);
        assert!((4.0..=5.0).contains(&m.edges.p50_px), "{:?}", m.edges);
        assert_eq!(m.edges.within_2px, 0.0);
    }
}
