//! Fusion: the core allocates each frame's band on the CPU, the GPU integrates it.

use super::GpuReconstruction;
use crate::buffers::{grid, read_mapped, wait};
use crate::layout::{
    DynParams, FuseParams, PointGroup, PointParams, DYN_FLAG_DETECT, FLAG_CARVE, FLAG_INV_DEPTH_SQ, FLAG_NORMAL_BAND,
    OUT_CHANGED, OUT_TRIGGERED, VISIT_WINDOW_BIT,
};
use crate::GpuError;
use glam::IVec3;
use occlude_core::{BrickKey, IntegrateStats, PointCloud, Weighting};
use rustc_hash::FxHashMap;
use std::time::Instant;

impl GpuReconstruction {
    /// Fuse a depth frame: the core allocates the band on the CPU, the GPU integrates.
    /// With [`FusionConfig::dynamic`] enabled the moving-object kernel runs instead of the
    /// static one (free-space carving, decay, change detection, as the CPU's
    /// `integrate_brick_dynamic`); its per-brick outcome is read back so the CPU opens
    /// the change windows and marks exactly the changed bricks, as the CPU path does.
    /// Input is validated first; on error nothing changes.
    pub fn integrate<'f>(&mut self, frame: impl Into<occlude_core::DepthView<'f>>) -> Result<IntegrateStats, GpuError> {
        let frame = frame.into();
        let t0 = Instant::now();
        let mut stats = self.integrator.allocate_depth(&mut self.map, frame)?;
        let t1 = Instant::now();
        self.ensure_slots(self.map.slot_capacity())?;
        let cfg = self.fusion;
        let dynamic = cfg.dynamic.enabled();
        let mut visited = std::mem::take(&mut self.scratch.keys);
        visited.clear();
        visited.extend_from_slice(self.integrator.visited_keys());
        let pairs: Vec<(u32, BrickKey)> =
            visited.iter().map(|&k| (self.map.slot(k).expect("visited bricks are allocated"), k)).collect();
        self.refresh_slots(&pairs);
        self.scratch.slots.clear();
        self.scratch.slots.extend(pairs.iter().map(|p| p.0));
        let frame_index = if dynamic {
            // As the CPU integrator: count the frame, then flag the bricks inside a window.
            self.frame_index = self.frame_index.wrapping_add(1);
            let f = self.frame_index;
            self.change_until.resize(self.map.slot_capacity(), 0);
            for s in &mut self.scratch.slots {
                let until = self.change_until[*s as usize];
                if until >= f && until != 0 {
                    *s |= VISIT_WINDOW_BIT;
                }
            }
            f
        } else {
            0
        };
        let n = self.scratch.slots.len();

        let d = &self.ctx;
        let depth = self.integrator.masked_depth_m();
        let r1 = self.bufs.depth.ensure(d, depth.len() as u64 * 4);
        let r2 = self.bufs.visit.ensure(d, n as u64 * 4);
        let r3 = dynamic && self.bufs.brick_out.ensure(d, n as u64 * 4);
        if dynamic {
            self.bufs.brick_out_read.ensure(d, n as u64 * 4);
        }
        self.bufs.generation += (r1 | r2 | r3) as u64;
        let q = &self.ctx;
        q.write(&self.bufs.depth.buf, 0, bytemuck::cast_slice(depth));
        q.write(&self.bufs.visit.buf, 0, bytemuck::cast_slice(&self.scratch.slots));
        let cam = frame.world_from_camera.inverse();
        let k = frame.intrinsics;
        let r = cam.rotation;
        let mut flags = 0;
        if cfg.carve_weight > 0.0 {
            flags |= FLAG_CARVE;
        }
        if cfg.weighting == Weighting::InverseDepthSquared {
            flags |= FLAG_INV_DEPTH_SQ;
        }
        if cfg.normal_band() {
            flags |= FLAG_NORMAL_BAND;
        }
        let vs = self.map.voxel_size_m();
        let trunc = cfg.truncation_m(self.map.config());
        let params = FuseParams {
            rot_x: r.x_axis.extend(0.0).to_array(),
            rot_y: r.y_axis.extend(0.0).to_array(),
            rot_z: r.z_axis.extend(0.0).to_array(),
            trans: cam.translation.extend(0.0).to_array(),
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            width: k.width,
            height: k.height,
            brick_count: n as u32,
            flags,
            voxel_size_m: vs,
            trunc_m: trunc,
            min_depth_m: cfg.min_depth_m,
            max_weight: cfg.max_weight,
            carve_weight: cfg.carve_weight,
            pad: [0.0; 3],
        };
        q.write(&self.bufs.fuse_params, 0, bytemuck::bytes_of(&params));
        if dynamic {
            let dy = cfg.dynamic;
            let dp = DynParams {
                max_depth_m: cfg.max_depth_m,
                confident_m: trunc + dy.confident_margin_voxels * vs,
                decay_weight: dy.decay_weight,
                reset_weight: dy.reset_weight,
                change_min_voxels: dy.change_min_voxels,
                flags: if dy.change_min_voxels > 0 { DYN_FLAG_DETECT } else { 0 },
                pad: [0; 2],
            };
            q.write(&self.bufs.dyn_params, 0, bytemuck::bytes_of(&dp));
        }
        self.bind_groups();
        let groups = self.groups.as_ref().expect("bind groups built");
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        self.record_clear_slots(&mut enc, groups);
        if n > 0 {
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some(if dynamic { "occlude fuse depth (dynamic)" } else { "occlude fuse depth" }),
                    timestamp_writes: self.ts_writes(0),
                });
                if dynamic {
                    pass.set_pipeline(&self.pipes.fuse_dynamic);
                    pass.set_bind_group(0, &groups.fuse_dynamic, &[]);
                } else {
                    pass.set_pipeline(&self.pipes.fuse);
                    pass.set_bind_group(0, &groups.fuse, &[]);
                }
                let (x, y) = grid(n as u32);
                self.ctx.dispatch(&mut pass, x, y);
            }
            if dynamic {
                enc.copy_buffer_to_buffer(&self.bufs.brick_out.buf, 0, &self.bufs.brick_out_read.buf, 0, n as u64 * 4);
            }
        }
        self.resolve_ts(&mut enc, 0..2);
        self.ctx.submit(enc);
        let gpu = if self.ts.is_some() && n > 0 { self.read_ts(&[0])? } else { wait(&self.ctx).map(|_| Vec::new())? };
        if dynamic && n > 0 {
            read_mapped(&self.ctx, &self.bufs.brick_out_read.buf, n as u64 * 4, &mut self.scratch.bytes)?;
            let out = || self.scratch.bytes.chunks_exact(4).map(|c| u32::from_ne_bytes([c[0], c[1], c[2], c[3]]));
            let window = cfg.dynamic.change_window_frames;
            let mut changed = 0;
            for (o, &(_, key)) in out().zip(&pairs) {
                if o & OUT_CHANGED != 0 {
                    changed += 1;
                    self.map.mark_changed(key);
                }
            }
            // A change window around each triggered brick (as the CPU integrator).
            for (o, &(_, key)) in out().zip(&pairs) {
                if o & OUT_TRIGGERED != 0 {
                    for dz in -1..=1 {
                        for dy in -1..=1 {
                            for dx in -1..=1 {
                                if let Some(s) = self.map.slot(BrickKey(key.0 + IVec3::new(dx, dy, dz))) {
                                    self.change_until[s as usize] = frame_index.wrapping_add(window);
                                }
                            }
                        }
                    }
                }
            }
            stats.bricks_changed = changed;
        } else {
            // Without a per-brick readback the static path cannot tell which visited
            // bricks changed, so all visited bricks mark their sectors (a superset of the
            // CPU's).
            for &key in &visited {
                self.map.mark_changed(key);
            }
            stats.bricks_changed = visited.len();
        }
        self.scratch.keys = visited;
        stats.integrate_ms = t1.elapsed().as_secs_f64() * 1e3;
        let total = t0.elapsed().as_secs_f64() * 1e3;
        stats.allocate_ms = total - stats.integrate_ms;
        self.record(&stats, gpu.first().copied());
        Ok(stats)
    }

    /// Fuse a point cloud along rays from its origin. Allocation and grouping of
    /// (brick, ray) pairs run on the CPU exactly as in the core; the GPU applies each
    /// brick's rays in one invocation (race-free by ownership, see fusion_points.wgsl).
    pub fn integrate_points(&mut self, cloud: &PointCloud) -> Result<IntegrateStats, GpuError> {
        let t0 = Instant::now();
        let cfg = self.fusion;
        let vs = self.map.voxel_size_m();
        let trunc = cfg.truncation_m(self.map.config());
        let o = cloud.origin;
        let s = &mut self.scratch;
        let valid = occlude_core::fusion::cloud_brick_pairs(self.map.config(), &cfg, cloud, &mut s.pairs)?;
        s.grouping.group(&s.pairs, &mut s.rays);
        s.groups.clear();
        let mut allocated = 0;
        let mut visited: Vec<(u32, BrickKey)> = Vec::with_capacity(s.grouping.groups.len());
        // Bricks are allocated in ascending key order, as the CPU does.
        for &(key, start, end) in &s.grouping.groups {
            let (slot, new) = self.map.allocate(key);
            allocated += new as usize;
            s.groups.push(PointGroup { slot, start, end, pad: 0 });
            visited.push((slot, key));
        }
        s.points.clear();
        s.points.extend(cloud.points.iter().map(|p| [p.x, p.y, p.z, 0.0]));
        let t1 = Instant::now();
        self.ensure_slots(self.map.slot_capacity())?;
        self.refresh_slots(&visited);
        let d = &self.ctx;
        let s = &self.scratch;
        let r = self.bufs.points.ensure(d, s.points.len() as u64 * 16)
            | self.bufs.rays.ensure(d, s.rays.len() as u64 * 4)
            | self.bufs.groups.ensure(d, s.groups.len() as u64 * 16);
        self.bufs.generation += r as u64;
        let q = &self.ctx;
        q.write(&self.bufs.points.buf, 0, bytemuck::cast_slice(&s.points));
        q.write(&self.bufs.rays.buf, 0, bytemuck::cast_slice(&s.rays));
        q.write(&self.bufs.groups.buf, 0, bytemuck::cast_slice(&s.groups));
        let params = PointParams {
            origin: o.extend(0.0).to_array(),
            voxel_size_m: vs,
            trunc_m: trunc,
            max_weight: cfg.max_weight,
            group_count: s.groups.len() as u32,
            flags: if cfg.weighting == Weighting::InverseDepthSquared { FLAG_INV_DEPTH_SQ } else { 0 },
            inf_bits: f32::INFINITY.to_bits(),
            pad: [0; 2],
        };
        q.write(&self.bufs.point_params, 0, bytemuck::bytes_of(&params));
        let n_groups = s.groups.len() as u32;
        self.bind_groups();
        let groups = self.groups.as_ref().expect("bind groups built");
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        self.record_clear_slots(&mut enc, groups);
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("occlude fuse points"),
                timestamp_writes: self.ts_writes(0),
            });
            pass.set_pipeline(&self.pipes.points);
            pass.set_bind_group(0, &groups.points, &[]);
            let (x, y) = grid(n_groups.div_ceil(64));
            self.ctx.dispatch(&mut pass, x, y);
        }
        self.resolve_ts(&mut enc, 0..2);
        self.ctx.submit(enc);
        let gpu = if self.ts.is_some() { self.read_ts(&[0])? } else { wait(&self.ctx).map(|_| Vec::new())? };
        for &(_, key) in &visited {
            self.map.mark_changed(key);
        }
        let stats = IntegrateStats {
            valid,
            invalid: cloud.points.len() - valid,
            bricks_allocated: allocated,
            bricks_visited: visited.len(),
            bricks_changed: visited.len(),
            allocate_ms: (t1 - t0).as_secs_f64() * 1e3,
            integrate_ms: t1.elapsed().as_secs_f64() * 1e3,
        };
        self.record(&stats, gpu.first().copied());
        Ok(stats)
    }
}

/// Groups (brick, point) pairs by brick with a counting sort, as the CPU's
/// `fusion::points` does: pairs listed in ascending point order come out in ascending
/// brick order with points ascending within a brick (exactly what sorting the pairs
/// gives), for one hash lookup per pair and a sort of the distinct bricks only.
#[derive(Debug, Default)]
pub(super) struct PairGrouping {
    ids: FxHashMap<u64, u32>,
    /// Distinct bricks in order of first appearance, with their pair counts.
    bricks: Vec<(BrickKey, u32)>,
    order: Vec<u32>,
    next: Vec<u32>,
    group: Vec<u32>,
    /// The result: (brick, first ray, end ray) in ascending brick order.
    pub(super) groups: Vec<(BrickKey, u32, u32)>,
}

impl PairGrouping {
    /// Group `pairs` (ascending point order); `rays` receives the point indices grouped.
    pub(super) fn group(&mut self, pairs: &[(BrickKey, u32)], rays: &mut Vec<u32>) {
        self.ids.clear();
        self.bricks.clear();
        self.group.clear();
        for &(key, _) in pairs {
            let next = self.bricks.len() as u32;
            let id = *self.ids.entry(key.packed()).or_insert(next);
            if id == next {
                self.bricks.push((key, 0));
            }
            self.bricks[id as usize].1 += 1;
            self.group.push(id);
        }
        self.order.clear();
        self.order.extend(0..self.bricks.len() as u32);
        let bricks = &self.bricks;
        self.order.sort_unstable_by_key(|&i| bricks[i as usize].0);
        self.next.clear();
        self.next.resize(bricks.len(), 0);
        self.groups.clear();
        let mut at = 0;
        for &i in &self.order {
            let (key, n) = bricks[i as usize];
            self.next[i as usize] = at;
            self.groups.push((key, at, at + n));
            at += n;
        }
        rays.clear();
        rays.resize(pairs.len(), 0);
        for (&(_, point), &id) in pairs.iter().zip(&self.group) {
            let slot = &mut self.next[id as usize];
            rays[*slot as usize] = point;
            *slot += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::PairGrouping;
    use glam::IVec3;
    use occlude_core::BrickKey;

    /// The counting sort equals a full sort of the pairs (points ascending per brick).
    #[test]
    fn grouping_equals_sorting() {
        let mut state = 0x2545_f491_u32;
        let mut rnd = |m: u32| {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            state % m
        };
        let mut pairs = Vec::new();
        for point in 0..2000u32 {
            for _ in 0..1 + rnd(4) {
                let k = IVec3::new(rnd(7) as i32 - 3, rnd(5) as i32 - 2, rnd(9) as i32 - 4);
                pairs.push((BrickKey(k), point));
            }
        }
        let mut g = PairGrouping::default();
        let mut rays = Vec::new();
        g.group(&pairs, &mut rays);
        let mut sorted = pairs.clone();
        sorted.sort_unstable();
        assert_eq!(rays, sorted.iter().map(|p| p.1).collect::<Vec<_>>());
        let mut expect = Vec::new();
        let mut start = 0;
        while start < sorted.len() {
            let mut end = start;
            while end < sorted.len() && sorted[end].0 == sorted[start].0 {
                end += 1;
            }
            expect.push((sorted[start].0, start as u32, end as u32));
            start = end;
        }
        assert_eq!(g.groups, expect);
        assert!(g.groups.len() > 50, "many bricks: {}", g.groups.len());
    }
}
