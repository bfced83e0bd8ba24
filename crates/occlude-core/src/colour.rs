//! The optional colour layer: 8-bit RGB and a weight per voxel, in its own pool beside the
//! TSDF and addressed by the same brick slots, so a reconstruction without colour holds
//! none of it and fuses exactly as before.
//!
//! A colour frame is fused after its depth frame, by a separate pass over the
//! allocated bricks near the frame's measured surface: each voxel near the fused
//! surface projects into the depth image like the TSDF kernel does (nearest pixel), and
//! where that pixel's measurement puts the voxel inside the truncation band, the colour
//! seen there joins the voxel's running average with the TSDF's observation weight and
//! weight cap. The colour image is either registered to depth (same size and intrinsics)
//! or has its own intrinsics and a depth-to-colour transform ([`ColourCamera`]). Meshes
//! get per-vertex colour by trilinear lookup at their vertices ([`ColourLayer::paint`]).

use crate::config::{FusionConfig, MapConfig, Weighting};
use crate::error::{Error, Result};
use crate::keys::{BrickKey, BRICK_SIDE, BRICK_VOXELS};
use crate::map::TsdfMap;
use crate::mesh::Mesh;
use crate::types::{DepthSamples, DepthView, Intrinsics, Pose};
use crate::voxel;
use glam::{IVec3, Vec3};
use rayon::prelude::*;
use std::time::Instant;

/// Only voxels whose fused TSDF puts them within this many voxels of the surface take
/// colour: a vertex's trilinear lookup reads the 8 voxels of its cell, all within √3
/// voxels of it, and skipping the rest of the band keeps the pass cheap.
pub const COLOUR_BAND_VOXELS: f32 = 1.5;

/// Colour of a mesh vertex no colour observation reaches (mid grey).
pub const UNSEEN_COLOUR: [u8; 3] = [128, 128, 128];

/// A colour camera with its own intrinsics, for colour images not registered to depth.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct ColourCamera {
    /// Colour intrinsics (core [`crate::PixelCentre::Integer`] convention); the image is
    /// `width × height`.
    pub intrinsics: Intrinsics,
    /// Rigid transform from the depth camera's frame to the colour camera's.
    pub colour_from_depth: Pose,
}

/// A borrowed colour image: tightly packed 8-bit RGB, row-major, `width × height × 3`
/// bytes.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct ColourView<'a> {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// RGB bytes.
    pub rgb: &'a [u8],
    /// `None`: registered to the depth image (same size and intrinsics); otherwise the
    /// colour camera.
    pub camera: Option<ColourCamera>,
}

/// An owned colour image (what dataset readers decode).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ColourImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Tightly packed 8-bit RGB, row-major.
    pub rgb: Vec<u8>,
}

impl ColourImage {
    /// A view registered to depth.
    pub fn view(&self) -> ColourView<'_> {
        ColourView { width: self.width, height: self.height, rgb: &self.rgb, camera: None }
    }
    /// RGB of pixel `(u, v)`.
    pub fn pixel(&self, u: u32, v: u32) -> Option<[u8; 3]> {
        if u >= self.width || v >= self.height {
            return None;
        }
        let i = 3 * (v as usize * self.width as usize + u as usize);
        self.rgb.get(i..i + 3).map(|p| [p[0], p[1], p[2]])
    }
}

impl ColourView<'_> {
    /// Check the buffer size and, for a registered image, that it matches the depth
    /// image's size; a colour camera's intrinsics and transform are validated.
    pub fn validate(&self, depth: &Intrinsics) -> Result<()> {
        match &self.camera {
            None => {
                if (self.width, self.height) != (depth.width, depth.height) {
                    return Err(Error::InvalidConfig(format!(
                        "a colour image registered to depth must be {}x{} like the depth image, got {}x{}",
                        depth.width, depth.height, self.width, self.height
                    )));
                }
            }
            Some(cam) => {
                cam.intrinsics.validate()?;
                cam.colour_from_depth.validate()?;
                if (self.width, self.height) != (cam.intrinsics.width, cam.intrinsics.height) {
                    return Err(Error::InvalidConfig(format!(
                        "colour image is {}x{} but its intrinsics say {}x{}",
                        self.width, self.height, cam.intrinsics.width, cam.intrinsics.height
                    )));
                }
            }
        }
        let expected = self.width as usize * self.height as usize * 3;
        if self.rgb.len() != expected {
            return Err(Error::BufferSize { what: "colour image (RGB bytes)", got: self.rgb.len(), expected });
        }
        Ok(())
    }
}

/// What one colour pass did.
#[derive(Copy, Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct ColourStats {
    /// Bricks the pass looked at.
    pub bricks_visited: usize,
    /// Voxels whose colour was updated.
    pub voxels_coloured: usize,
    /// Wall time, ms.
    pub ms: f64,
}

/// Colour per voxel, in slots parallel to the TSDF map's brick pool.
#[derive(Clone, Debug, Default)]
pub struct ColourLayer {
    /// `slots × 512` colours (meaningless where the weight is 0).
    rgb: Vec<[u8; 3]>,
    /// `slots × 512` weights, 8.8 fixed point like the TSDF's (0 = never coloured).
    weight: Vec<u16>,
    /// Brick each slot's colours belong to. A map slot freed and reused by another brick
    /// no longer matches, so its stale colours are cleared before use and never read.
    owner: Vec<Option<BrickKey>>,
    /// Scratch: the frame's depth in metres, the bricks near its surface (per row chunk,
    /// then all).
    depth_m: Vec<f32>,
    row_keys: Vec<Vec<BrickKey>>,
    keys: Vec<BrickKey>,
}

/// Camera constants for the colour pass.
#[derive(Copy, Clone, Debug)]
struct DepthCam {
    rot: glam::Mat3,
    trans: Vec3,
    k: Intrinsics,
}

impl ColourLayer {
    /// An empty layer.
    pub fn new() -> Self {
        ColourLayer::default()
    }

    /// Bytes held (capacity).
    pub fn bytes(&self) -> usize {
        self.rgb.capacity() * 3
            + self.weight.capacity() * 2
            + self.owner.capacity() * std::mem::size_of::<Option<BrickKey>>()
    }

    /// Colour and weight of one voxel of a brick (`local` = x + 8·(y + 8·z)), `None` when
    /// it was never coloured.
    pub fn voxel(&self, map: &TsdfMap, key: BrickKey, local: usize) -> Option<([u8; 3], f32)> {
        let slot = self.slot_of(map, key)?;
        let i = slot * BRICK_VOXELS + local.min(BRICK_VOXELS - 1);
        let w = self.weight[i];
        (w != 0).then(|| (self.rgb[i], w as f32 / voxel::WEIGHT_SCALE))
    }

    /// The slot of `key` when this layer holds colours for it.
    #[inline]
    fn slot_of(&self, map: &TsdfMap, key: BrickKey) -> Option<usize> {
        let s = map.slot(key)? as usize;
        (self.owner.get(s).copied().flatten() == Some(key)).then_some(s)
    }

    /// Fuse a colour image taken with the depth frame `frame`, which must already be fused
    /// into `map` (the TSDF decides which voxels are near the surface). Only allocated
    /// bricks within [`COLOUR_BAND_VOXELS`] of the frame's measured surface are visited.
    /// Validates both first; on error nothing changes.
    pub fn fuse(
        &mut self,
        map: &TsdfMap,
        frame: &DepthView<'_>,
        colour: &ColourView<'_>,
        cfg: &FusionConfig,
    ) -> Result<ColourStats> {
        let t0 = Instant::now();
        frame.validate()?;
        let depth_k = &frame.intrinsics;
        colour.validate(depth_k)?;
        let world_from_camera = &frame.world_from_camera;
        // Metres, 0 where the TSDF ignores the sample (invalid, out of range).
        let (lo, hi) = (cfg.min_depth_m, cfg.max_depth_m);
        let keep = |d: f32| if d >= lo && d <= hi { d } else { 0.0 };
        self.depth_m.clear();
        match frame.depth {
            DepthSamples::U16 { data, scale_m } => self.depth_m.extend(data.iter().map(|&v| keep(v as f32 * scale_m))),
            DepthSamples::F32(data) => self.depth_m.extend(data.iter().map(|&d| keep(d))),
        }
        let geometry = *map.config();
        let vs = geometry.voxel_size_m;
        // Bricks holding voxels within the colour band of a measured surface point, from the
        // pixels the TSDF's allocation samples (every `allocation_stride_px`-th; the ±band
        // box bridges the gaps between their surface points at the ranges that stride is
        // meant for). Rows in parallel, each chunk into its own reused list.
        let (w, h) = (depth_k.width as usize, depth_k.height as usize);
        let stride = cfg.allocation_stride_px.max(1) as usize;
        let rows: Vec<usize> = (0..h).step_by(stride).collect();
        let chunks = (rayon::current_num_threads() * 4).max(1);
        let per = rows.len().div_ceil(chunks).max(1);
        self.row_keys.resize_with(chunks, Vec::new);
        let depth_m = &self.depth_m;
        self.row_keys.par_iter_mut().enumerate().for_each(|(ci, out)| {
            out.clear();
            let mut recent = [u64::MAX; 64];
            for &v in rows.iter().skip(ci * per).take(per) {
                for u in (0..w).step_by(stride) {
                    let d = depth_m[v * w + u];
                    if d <= 0.0 {
                        continue;
                    }
                    let g = world_from_camera.transform_point(depth_k.unproject(u as f32, v as f32) * d) / vs;
                    let lo_b: IVec3 = (g - COLOUR_BAND_VOXELS).ceil().as_ivec3() >> 3i32;
                    let hi_b: IVec3 = (g + COLOUR_BAND_VOXELS).floor().as_ivec3() >> 3i32;
                    for z in lo_b.z..=hi_b.z {
                        for y in lo_b.y..=hi_b.y {
                            for x in lo_b.x..=hi_b.x {
                                let key = BrickKey(IVec3::new(x, y, z));
                                let packed = key.packed();
                                let slot = &mut recent[(packed.wrapping_mul(0x9e37_79b9_7f4a_7c15) >> 58) as usize];
                                if *slot != packed {
                                    *slot = packed;
                                    out.push(key);
                                }
                            }
                        }
                    }
                }
            }
        });
        self.keys.clear();
        for keys in &self.row_keys {
            self.keys.extend_from_slice(keys);
        }
        let cap = map.slot_capacity();
        self.rgb.resize(cap * BRICK_VOXELS, [0; 3]);
        self.weight.resize(cap * BRICK_VOXELS, 0);
        self.owner.resize(cap, None);
        let mut slots: Vec<(u32, BrickKey)> = self.keys.iter().filter_map(|&k| map.slot(k).map(|s| (s, k))).collect();
        slots.sort_unstable_by_key(|&(s, _)| s);
        slots.dedup_by_key(|&mut (s, _)| s);
        let cam = world_from_camera.inverse();
        let dc = DepthCam { rot: cam.rotation, trans: cam.translation, k: *depth_k };
        let trunc = cfg.truncation_m(&geometry);
        // Fused TSDF magnitude (packed units) below which a voxel is near the surface.
        let near = ((COLOUR_BAND_VOXELS * geometry.voxel_size_m / trunc).min(1.0) * voxel::TSDF_SCALE) as i32;
        let slot_ids: Vec<u32> = slots.iter().map(|&(s, _)| s).collect();
        let rgb = split_slots(&mut self.rgb, &slot_ids);
        let weight = split_slots(&mut self.weight, &slot_ids);
        // A fresh brick or a reused slot starts from "never coloured".
        let fresh: Vec<bool> = slots.iter().map(|&(s, key)| self.owner[s as usize].replace(key) != Some(key)).collect();
        let depth_m = &self.depth_m;
        let counts: Vec<usize> = rgb
            .into_par_iter()
            .zip(weight)
            .zip(slots.par_iter().zip(fresh.par_iter()))
            .map(|((rgb, weight), (&(slot, key), &fresh))| {
                if fresh {
                    weight.fill(0);
                }
                colour_brick(rgb, weight, map.slot_voxels(slot), key, &geometry, trunc, near, &dc, depth_m, colour, cfg)
            })
            .collect();
        Ok(ColourStats {
            bricks_visited: slots.len(),
            voxels_coloured: counts.iter().sum(),
            ms: t0.elapsed().as_secs_f64() * 1e3,
        })
    }

    /// Colour at a world point by trilinear interpolation of the 8 voxels around it,
    /// ignoring voxels never coloured; `None` when none of them was.
    pub fn sample(&self, map: &TsdfMap, p: Vec3) -> Option<[u8; 3]> {
        let mut cache = (BrickKey(IVec3::MAX), None);
        self.sample_cached(map, p, &mut cache)
    }

    fn sample_cached(&self, map: &TsdfMap, p: Vec3, cache: &mut (BrickKey, Option<usize>)) -> Option<[u8; 3]> {
        let q = p / map.voxel_size_m();
        let base = q.floor();
        let f = q - base;
        let base = base.as_ivec3();
        let (mut acc, mut total) = (Vec3::ZERO, 0.0f32);
        let (mut plain, mut seen) = (Vec3::ZERO, 0u32);
        for c in 0..8 {
            let off = IVec3::new(c & 1, (c >> 1) & 1, (c >> 2) & 1);
            let w = (if off.x == 1 { f.x } else { 1.0 - f.x })
                * (if off.y == 1 { f.y } else { 1.0 - f.y })
                * (if off.z == 1 { f.z } else { 1.0 - f.z });
            let g = base + off;
            let key = BrickKey(g.div_euclid(IVec3::splat(BRICK_SIDE)));
            if cache.0 != key {
                *cache = (key, self.slot_of(map, key));
            }
            let Some(slot) = cache.1 else { continue };
            let l = g - key.0 * BRICK_SIDE;
            let i = slot * BRICK_VOXELS + (l.x + BRICK_SIDE * (l.y + BRICK_SIDE * l.z)) as usize;
            if self.weight[i] == 0 {
                continue;
            }
            let [r, gr, b] = self.rgb[i];
            let c = Vec3::new(r as f32, gr as f32, b as f32);
            acc += w * c;
            total += w;
            plain += c;
            seen += 1;
        }
        // Observed corners that carry (almost) no interpolation weight: their plain mean
        // rather than a division by ~0.
        let c = if total > 1e-6 {
            acc / total
        } else if seen > 0 {
            plain / seen as f32
        } else {
            return None;
        };
        Some([to_u8(c.x), to_u8(c.y), to_u8(c.z)])
    }

    /// Give every vertex of `mesh` its colour ([`Self::sample`], [`UNSEEN_COLOUR`] where
    /// nothing was seen).
    pub fn paint(&self, map: &TsdfMap, mesh: &mut Mesh) {
        mesh.colours.clear();
        mesh.colours.resize(mesh.positions.len(), UNSEEN_COLOUR);
        mesh.colours.par_chunks_mut(1024).zip(mesh.positions.par_chunks(1024)).for_each(|(out, ps)| {
            let mut cache = (BrickKey(IVec3::MAX), None);
            for (o, &p) in out.iter_mut().zip(ps) {
                if let Some(c) = self.sample_cached(map, p, &mut cache) {
                    *o = c;
                }
            }
        });
    }
}

#[inline]
fn to_u8(x: f32) -> u8 {
    (x + 0.5).clamp(0.0, 255.0) as u8
}

#[inline]
fn observation_weight(d: f32, weighting: Weighting) -> f32 {
    // The TSDF's (`fusion.rs`): the same weight for the same measurement.
    match weighting {
        Weighting::Constant => 1.0,
        Weighting::InverseDepthSquared => (1.0 / (d * d)).clamp(0.05, 4.0),
    }
}

/// Colour pass over one brick; returns how many voxels took colour.
#[allow(clippy::too_many_arguments)]
fn colour_brick(
    rgb: &mut [[u8; 3]],
    weight: &mut [u16],
    tsdf: &[u32],
    key: BrickKey,
    geometry: &MapConfig,
    trunc: f32,
    near: i32,
    dc: &DepthCam,
    depth: &[f32],
    colour: &ColourView<'_>,
    cfg: &FusionConfig,
) -> usize {
    let vs = geometry.voxel_size_m;
    let origin = key.origin_voxel().0.as_vec3() * vs;
    // Camera-space position of voxel (x, y, z) = pc0 + x·ax + y·ay + z·az.
    let pc0 = dc.rot * origin + dc.trans;
    let (ax, ay, az) = (dc.rot.x_axis * vs, dc.rot.y_axis * vs, dc.rot.z_axis * vs);
    let k = &dc.k;
    let w = k.width as usize;
    let (wmax, hmax) = (k.width as f32 - 0.5, k.height as f32 - 0.5);
    let max_w = (cfg.max_weight * voxel::WEIGHT_SCALE).min(65535.0);
    let mut count = 0;
    for (i, &word) in tsdf.iter().enumerate() {
        // Near the fused surface only (a zero word was never observed). Per voxel rather
        // than per row: on 7-Scenes most rows hold one or two such voxels, and projecting
        // whole rows measured slower.
        if word == 0 || ((word as u16 as i16) as i32).abs() > near {
            continue;
        }
        let (x, y, z) = ((i & 7) as f32, ((i >> 3) & 7) as f32, (i >> 6) as f32);
        let q = pc0 + ax * x + ay * y + az * z;
        if q.z <= cfg.min_depth_m {
            continue;
        }
        let inv = 1.0 / q.z;
        let u = k.fx * q.x * inv + k.cx;
        let v = k.fy * q.y * inv + k.cy;
        if !(u >= -0.5 && v >= -0.5 && u < wmax && v < hmax) {
            continue;
        }
        let (pu, pv) = ((u + 0.5) as usize, (v + 0.5) as usize);
        let d = depth[pv * w + pu];
        if d <= 0.0 || (d - q.z).abs() > trunc {
            continue;
        }
        let px = match &colour.camera {
            None => pv * w + pu,
            Some(cam) => {
                let c = cam.colour_from_depth.transform_point(q);
                if c.z <= 0.0 {
                    continue;
                }
                let ck = &cam.intrinsics;
                let cu = ck.fx * c.x / c.z + ck.cx;
                let cv = ck.fy * c.y / c.z + ck.cy;
                if !(cu >= -0.5 && cv >= -0.5 && cu < ck.width as f32 - 0.5 && cv < ck.height as f32 - 0.5) {
                    continue;
                }
                (cv + 0.5) as usize * ck.width as usize + (cu + 0.5) as usize
            }
        };
        let obs = &colour.rgb[3 * px..3 * px + 3];
        let wo = observation_weight(d, cfg.weighting) * voxel::WEIGHT_SCALE;
        let w0 = weight[i] as f32;
        let w1 = w0 + wo;
        let a = wo / w1;
        let old = rgb[i];
        // w0 = 0 gives a = 1: the first observation replaces whatever the slot held.
        rgb[i] = std::array::from_fn(|c| to_u8(old[c] as f32 + (obs[c] as f32 - old[c] as f32) * a));
        weight[i] = (w1.min(max_w) + 0.5) as u16;
        count += 1;
    }
    count
}

/// Disjoint mutable bricks of a per-voxel array for strictly ascending `slots`.
fn split_slots<'a, T>(data: &'a mut [T], slots: &[u32]) -> Vec<&'a mut [T]> {
    let mut out = Vec::with_capacity(slots.len());
    let mut rest = data;
    let mut base = 0usize;
    for &s in slots {
        let off = s as usize * BRICK_VOXELS - base;
        let (_, tail) = std::mem::take(&mut rest).split_at_mut(off);
        let (brick, tail) = tail.split_at_mut(BRICK_VOXELS);
        out.push(brick);
        rest = tail;
        base = (s as usize + 1) * BRICK_VOXELS;
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::config::MapConfig;
    use crate::pipeline::Reconstruction;
    use crate::types::{DepthData, DepthFrame};

    const K: Intrinsics = Intrinsics { width: 64, height: 48, fx: 50.0, fy: 50.0, cx: 31.5, cy: 23.5 };

    /// A wall at z = 0 seen from 1 m, from a few positions.
    fn frames() -> Vec<DepthFrame> {
        (0..3)
            .map(|i| DepthFrame {
                intrinsics: K,
                depth: DepthData::F32(vec![1.0; K.pixels()]),
                world_from_camera: Pose::look_at(Vec3::new(0.0, 0.0, -1.0), Vec3::ZERO, Vec3::Y),
                timestamp_s: i as f64,
                camera_id: 0,
            })
            .collect()
    }

    /// Left half of the image (u < cx) red-ish, right half blue-ish, distinct channels.
    fn halves(k: &Intrinsics) -> ColourImage {
        let mut rgb = Vec::with_capacity(k.pixels() * 3);
        for _v in 0..k.height {
            for u in 0..k.width {
                rgb.extend_from_slice(if (u as f32) < k.cx { &[200, 40, 10] } else { &[20, 60, 220] });
            }
        }
        ColourImage { width: k.width, height: k.height, rgb }
    }

    fn recon() -> Reconstruction {
        Reconstruction::new(MapConfig::with_voxel_size(0.02), FusionConfig::default()).unwrap()
    }

    /// World x of the image's left half: the camera looks along +z with y down, so image
    /// u grows with world x... determined here from the projection itself.
    fn left_is_negative_x(pose: &Pose) -> bool {
        let c = pose.inverse().transform_point(Vec3::new(-0.1, 0.0, 0.0));
        K.fx * c.x / c.z + K.cx < K.cx
    }

    #[test]
    fn registered_colour_lands_on_the_surface_in_rgb_order() {
        let mut r = recon();
        let img = halves(&K);
        for f in frames() {
            r.integrate_with_colour(&f, &img.view()).unwrap();
        }
        r.update_mesh().unwrap();
        let m = r.mesh();
        assert!(m.has_colours() && m.triangle_count() > 0);
        let neg_left = left_is_negative_x(&frames()[0].world_from_camera);
        let (mut left, mut right) = (0, 0);
        for (p, c) in m.positions.iter().zip(&m.colours) {
            if p.x.abs() < 0.05 {
                continue; // the seam is blended over a voxel or two
            }
            let is_left = (p.x < 0.0) == neg_left;
            assert_eq!(*c, if is_left { [200, 40, 10] } else { [20, 60, 220] }, "vertex at {p}");
            if is_left {
                left += 1
            } else {
                right += 1
            }
        }
        assert!(left > 50 && right > 50, "{left} {right}");
    }

    #[test]
    fn colour_camera_with_its_own_intrinsics_and_offset_agrees() {
        // A colour camera at half resolution, 3 cm to the side: its image of the same two
        // halves (split at world x = 0) must colour the wall the same way.
        let f = &frames()[0];
        let ck = Intrinsics { width: 40, height: 30, fx: 31.0, fy: 31.0, cx: 19.5, cy: 14.5 };
        let colour_from_depth = Pose::new(glam::Mat3::IDENTITY, Vec3::new(-0.03, 0.0, 0.0)).unwrap();
        let world_from_colour = f.world_from_camera.mul(&colour_from_depth.inverse());
        let neg_left = left_is_negative_x(&f.world_from_camera);
        let mut rgb = Vec::new();
        for v in 0..ck.height {
            for u in 0..ck.width {
                // Where this colour pixel's ray meets the wall z = 0.
                let ray = world_from_colour.rotation * ck.unproject(u as f32, v as f32);
                let o = world_from_colour.translation;
                let x = (o + ray * (-o.z / ray.z)).x;
                rgb.extend_from_slice(if (x < 0.0) == neg_left { &[200, 40, 10] } else { &[20, 60, 220] });
            }
        }
        let view = ColourView {
            width: ck.width,
            height: ck.height,
            rgb: &rgb,
            camera: Some(ColourCamera { intrinsics: ck, colour_from_depth }),
        };
        let mut r = recon();
        r.integrate_with_colour(f, &view).unwrap();
        r.update_mesh().unwrap();
        let m = r.mesh();
        let mut checked = 0;
        for (p, c) in m.positions.iter().zip(&m.colours) {
            if p.x.abs() < 0.06 || *c == UNSEEN_COLOUR {
                continue;
            }
            let is_left = (p.x < 0.0) == neg_left;
            assert_eq!(*c, if is_left { [200, 40, 10] } else { [20, 60, 220] }, "vertex at {p}");
            checked += 1;
        }
        assert!(checked > 100, "{checked}");
    }

    #[test]
    fn depth_only_is_untouched_and_bad_colour_changes_nothing() {
        let (mut plain, mut coloured) = (recon(), recon());
        let img = halves(&K);
        for f in frames() {
            plain.integrate(&f).unwrap();
            coloured.integrate_with_colour(&f, &img.view()).unwrap();
        }
        assert_eq!(plain.map().content_digest(), coloured.map().content_digest(), "colour never touches the TSDF");
        plain.update_mesh().unwrap();
        coloured.update_mesh().unwrap();
        let (a, b) = (plain.mesh(), coloured.mesh());
        assert!(a.colours.is_empty() && plain.colour().is_none());
        assert_eq!(a.positions, b.positions);
        // A short buffer or a wrong size is an error before anything is fused.
        let digest = coloured.map().content_digest();
        let short = ColourView { rgb: &img.rgb[..img.rgb.len() - 1], ..img.view() };
        assert!(matches!(coloured.integrate_with_colour(&frames()[0], &short), Err(Error::BufferSize { .. })));
        let wrong = ColourView { width: 32, height: 24, rgb: &img.rgb[..32 * 24 * 3], camera: None };
        assert!(matches!(coloured.integrate_with_colour(&frames()[0], &wrong), Err(Error::InvalidConfig(_))));
        assert_eq!(coloured.map().content_digest(), digest);
        assert_eq!(coloured.frames(), 3);
    }

    #[test]
    fn a_reused_slot_forgets_the_old_bricks_colour() {
        // On a bare map (a Reconstruction's map is its backend's, read-only).
        let fusion = FusionConfig::default();
        let mut map = TsdfMap::new(MapConfig::with_voxel_size(0.02)).unwrap();
        let frame = &frames()[0];
        crate::fusion::Integrator::new(fusion).unwrap().integrate_depth(&mut map, frame).unwrap();
        let img = halves(&K);
        let mut layer = ColourLayer::new();
        layer.fuse(&map, &frame.view(), &img.view(), &fusion).unwrap();
        let (key, local) = map
            .brick_keys()
            .into_iter()
            .find_map(|k| (0..BRICK_VOXELS).find(|&i| layer.voxel(&map, k, i).is_some()).map(|i| (k, i)))
            .unwrap();
        assert!(map.remove(key));
        let other = BrickKey(IVec3::new(1000, 1000, 1000));
        let (slot, _) = map.allocate(other);
        assert_eq!(map.slot(other), Some(slot));
        assert!(layer.voxel(&map, other, local).is_none(), "stale colour read through a reused slot");
        assert!(layer.voxel(&map, key, local).is_none());
    }
}
