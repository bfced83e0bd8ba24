//! The moving-object mechanisms of [`crate::config::DynamicConfig`]: change detection
//! with its change windows, and decay.

use super::{observation_weight, Integrator, Projection, FAR_DEPTH};
use crate::config::FusionConfig;
use crate::keys::BrickKey;
use crate::map::TsdfMap;
use crate::voxel;
use glam::IVec3;
use rayon::prelude::*;

impl Integrator {
    /// A change window around each brick the finished frame triggered: contradicted
    /// voxels there are reset for a while, so remnants seen later (past a depth edge)
    /// clear too. Applied once the whole frame is in, exactly as an unsliced frame.
    pub(super) fn open_change_windows(&mut self, map: &TsdfMap, frame: u32) {
        let until = frame.wrapping_add(self.config.dynamic.change_window_frames);
        self.change_until.resize(map.slot_capacity(), 0);
        for &key in &self.triggered_keys {
            for dz in -1..=1 {
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        if let Some(s) = map.slot(BrickKey(key.0 + IVec3::new(dx, dy, dz))) {
                            self.change_until[s as usize] = until;
                        }
                    }
                }
            }
        }
    }
}

/// 3×3 minimum filter (beyond-range returns count as `far_m`); a pixel with any invalid
/// (0) neighbour, or on the image border, gets 0 so that depth edges and holes never
/// count as confident free space.
pub(super) fn min_filter_3x3(depth: &[f32], w: usize, h: usize, far_m: f32, out: &mut Vec<f32>) {
    out.clear();
    out.resize(w * h, 0.0);
    if w < 3 || h < 3 {
        return;
    }
    out.par_chunks_mut(w).enumerate().skip(1).take(h - 2).for_each(|(v, row)| {
        for u in 1..w - 1 {
            let mut m = f32::INFINITY;
            for dv in 0..3 {
                for &d in &depth[(v + dv - 1) * w + u - 1..][..3] {
                    m = m.min(if d == FAR_DEPTH { far_m } else { d });
                }
            }
            row[u] = m.max(0.0);
        }
    });
}

/// Projective update with the moving-object mechanisms of [`crate::config::DynamicConfig`]:
/// change detection (contradicted inside voxels of a brick are reset when enough of them
/// agree) and decay (in-view voxels without a depth return lose weight). Kept apart from
/// [`integrate_brick`] so the static hot path stays branch-free.
#[allow(clippy::too_many_arguments)]
pub(super) fn integrate_brick_dynamic(
    vox: &mut [u32],
    key: BrickKey,
    vs: f32,
    trunc: f32,
    p: &Projection,
    depth: &[f32],
    depth_min3: &[f32],
    in_change_window: bool,
    cfg: &FusionConfig,
) -> (bool, bool) {
    let dy = cfg.dynamic;
    // The masked image, then the band scale image when the band follows the normal.
    let (depth, scale) = depth.split_at((p.width * p.height).min(depth.len()));
    let origin = key.origin_voxel().0.as_vec3() * vs;
    let pc0 = p.rot * origin + p.trans;
    let (ax, ay, az) = (p.rot.x_axis * vs, p.rot.y_axis * vs, p.rot.z_axis * vs);
    let (wmax, hmax) = (p.width as f32 - 0.5, p.height as f32 - 0.5);
    let confident = trunc + dy.confident_margin_voxels * vs;
    let carve = cfg.carve_weight > 0.0;
    let detect = dy.change_min_voxels > 0 && !depth_min3.is_empty();
    let mut changed = false;
    // (voxel index, value if the brick is judged changed)
    let mut contradicted: Vec<(u16, u32)> = Vec::new();
    let mut confident_count = 0u32;
    // Contradicted and deep in free space at its own pixel, though maybe at a depth edge.
    let mut clear_count = 0u32;
    for z in 0..8usize {
        for y in 0..8usize {
            for x in 0..8usize {
                let i = x + 8 * (y + 8 * z);
                let q = pc0 + ax * x as f32 + ay * y as f32 + az * z as f32;
                if q.z <= cfg.min_depth_m {
                    continue;
                }
                let u = p.fx * q.x / q.z + p.cx;
                let v = p.fy * q.y / q.z + p.cy;
                if !(u >= -0.5 && v >= -0.5 && u < wmax && v < hmax) {
                    continue;
                }
                let pix = (v + 0.5) as usize * p.width + (u + 0.5) as usize;
                let s = scale.get(pix).copied().unwrap_or(1.0);
                let far = depth[pix] == FAR_DEPTH;
                let d = if far { cfg.max_depth_m } else { depth[pix] };
                let old = vox[i];
                if d <= 0.0 {
                    if dy.decay_weight > 0.0 && old != 0 {
                        let new = voxel::carve(old, dy.decay_weight);
                        changed |= new != old;
                        vox[i] = new;
                    }
                    continue;
                }
                let sdf = (d - q.z) * s;
                // Beyond range says nothing about surfaces, only free space in front of it.
                if sdf < -trunc || (far && sdf <= trunc) {
                    continue;
                }
                let w = observation_weight(d, cfg.weighting);
                let new = if sdf > trunc && carve {
                    if old == 0 {
                        continue;
                    }
                    voxel::carve(old, cfg.carve_weight * w)
                } else {
                    voxel::fuse(old, (sdf / trunc).min(1.0), w, cfg.max_weight)
                };
                // Seen in front of the measured surface while the map holds it as inside:
                // a contradiction. Only confident ones (deep in free space, away from depth
                // edges) count towards judging the brick changed, but once it is, every
                // contradicted voxel is reset, including those near the new surface.
                if detect && sdf > 0.0 && old >> 16 != 0 && voxel::tsdf(old) < 0.0 {
                    let reset = voxel::pack(voxel::tsdf(old), voxel::weight(old).min(dy.reset_weight));
                    contradicted.push((i as u16, voxel::fuse(reset, (sdf / trunc).min(1.0), w, cfg.max_weight)));
                    confident_count += (sdf > confident && depth_min3[pix] - q.z > confident) as u32;
                    clear_count += (sdf > confident) as u32;
                }
                changed |= new != old;
                vox[i] = new;
            }
        }
    }
    // Judged changed on its own confident evidence, or inside a window a neighbour opened:
    // reset the contradicted voxels. The window spreads on (to this brick's neighbours)
    // while clearly-free contradictions keep turning up, so a vacated region clears as
    // its parts come out from behind depth edges; only confident evidence starts one.
    let triggered = detect
        && (confident_count >= dy.change_min_voxels || (in_change_window && clear_count >= dy.change_min_voxels));
    if (triggered || in_change_window) && !contradicted.is_empty() {
        for (i, v) in contradicted {
            vox[i as usize] = v;
        }
        changed = true;
    }
    (changed, triggered)
}
