//! Configuration with units in the names and documented defaults. Validated once, when
//! a map or integrator is built from it.

use crate::error::{Error, Result};

/// Geometry of the sparse map.
#[derive(Copy, Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MapConfig {
    /// Edge length of one voxel, metres. Default 0.02 (2 cm); 0.01 and 0.005 are supported.
    pub voxel_size_m: f32,
    /// Sector edge in bricks (a sector is `sector_bricks`³ bricks of 8³ voxels). Default 8.
    pub sector_bricks: i32,
}

impl Default for MapConfig {
    fn default() -> Self {
        MapConfig { voxel_size_m: 0.02, sector_bricks: 8 }
    }
}

impl MapConfig {
    /// With a given voxel size, other fields default.
    pub fn with_voxel_size(voxel_size_m: f32) -> Self {
        MapConfig { voxel_size_m, ..Default::default() }
    }
    /// Brick edge length in metres (8 voxels).
    pub fn brick_size_m(&self) -> f32 {
        self.voxel_size_m * crate::keys::BRICK_SIDE as f32
    }
    /// Half-width of the cube around the world origin the map can address, metres
    /// (±2²⁰ voxels per axis). Beyond it voxel indices overflow `i32` arithmetic and the
    /// 21-bit packed keys, and `f32` positions lose sub-voxel precision, so fusion rejects
    /// input that would reach past it.
    pub fn extent_m(&self) -> f32 {
        self.voxel_size_m * (1u32 << 20) as f32
    }
    /// True when every point within `reach_m` of `p` lies inside [`Self::extent_m`].
    pub fn within_extent(&self, p: glam::Vec3, reach_m: f32) -> bool {
        p.is_finite() && p.abs().max_element() + reach_m.max(0.0) < self.extent_m()
    }
    /// Check ranges.
    pub fn validate(&self) -> Result<()> {
        if !(self.voxel_size_m.is_finite() && self.voxel_size_m >= 0.001 && self.voxel_size_m <= 1.0) {
            return Err(Error::InvalidConfig(format!(
                "voxel_size_m must be in [0.001, 1.0] m, got {}",
                self.voxel_size_m
            )));
        }
        if !(1..=32).contains(&self.sector_bricks) {
            return Err(Error::InvalidConfig(format!("sector_bricks must be in 1..=32, got {}", self.sector_bricks)));
        }
        Ok(())
    }
}

/// How much one observation counts.
#[derive(Copy, Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Weighting {
    /// Every observation has weight 1.
    Constant,
    /// Weight 1/z² relative to 1 m (clamped to [0.05, 4]): near measurements, which are
    /// less noisy on structured-light and ToF sensors, count more.
    InverseDepthSquared,
}

/// TSDF fusion parameters.
#[derive(Copy, Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FusionConfig {
    /// Truncation distance in voxels (the band is ±truncation around the surface). Default 4.
    pub truncation_voxels: f32,
    /// Weight cap; older data then acts as a running window. Default 64.
    pub max_weight: f32,
    /// Voxels with less accumulated weight give no triangles. Default 1.0 (one observation).
    pub min_weight_for_mesh: f32,
    /// Depths beyond this are treated as invalid, metres. Default 5.0.
    pub max_depth_m: f32,
    /// Depths below this are treated as invalid, metres. Default 0.1.
    pub min_depth_m: f32,
    /// Observation weighting. Default [`Weighting::Constant`].
    pub weighting: Weighting,
    /// Brick allocation casts the truncation band of every n-th pixel in x and y.
    /// Bricks are 8 voxels wide, so 2–4 finds them all at normal ranges. Default 4.
    pub allocation_stride_px: u32,
    /// Space carving: voxels observed in free space (in front of the band) lose this much
    /// weight per observation, so surfaces that are no longer there fade. Existing bricks
    /// along the free-space part of each ray are visited too. 0 disables. Default 0.
    pub carve_weight: f32,
    /// Grazing angles: the truncation band is measured along the surface normal that the
    /// depth image gives each pixel (central differences, not across depth edges), i.e.
    /// the projective distance times the cosine between ray and normal, clamped to at
    /// least this. A surface seen at 10–15° then still gets a band of voxels on both
    /// sides (the projective band is only a fifth as thick there, leaving holes).
    /// 1 keeps the plain projective band. In [0.05, 1]; default 1 (off): at 0.2 the room
    /// scan's sub-voxel sensitivity goes and grazing surfaces close, but the band behind
    /// grazing surfaces reaches past thin and back edges, which costs Replica accuracy
    /// (1 cm: 0.68 → 1.1 mm; see README). Map files without the field read as 1.
    #[serde(default = "projective_band")]
    pub normal_band_min_cos: f32,
    /// Moving objects: change detection and decay (off by default; see [`DynamicConfig`]).
    pub dynamic: DynamicConfig,
}

/// Mechanisms that remove surfaces which are no longer there (moving people, doors,
/// hands) without eroding static geometry. All are off by default; [`DynamicConfig::on`]
/// is the tested preset.
#[derive(Copy, Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DynamicConfig {
    /// Visit existing bricks along the free-space part of each ray (in front of the
    /// truncation band), so surfaces that have gone get free-space evidence at all.
    pub visit_free_space: bool,
    /// Free space is *confident* only where every pixel of the 3×3 window around the
    /// voxel's projection is valid and lies more than truncation + this margin behind
    /// the voxel. Depth edges (static corners, thin objects) therefore never count, which
    /// is what keeps them from eroding. Voxels; default 2.
    pub confident_margin_voxels: f32,
    /// Change detection: when at least this many voxels of one brick are confidently
    /// free in this frame while the map holds them as inside a surface (TSDF < 0), the
    /// observation contradicts the map: every voxel of that brick seen in front of the
    /// measured surface but held as inside is reset (weight capped to `reset_weight`
    /// before the update), so the old surface clears in about a frame instead of melting
    /// over `max_weight` frames. Truly inside voxels of a static object can never be
    /// confidently free (the ray to them hits the object first), so static geometry is
    /// left alone. 0 disables.
    pub change_min_voxels: u32,
    /// Weight a contradicted voxel keeps before the free-space update. Default 1.
    pub reset_weight: f32,
    /// After a brick is judged changed, it and its 26 neighbours keep resetting
    /// contradicted voxels for this many frames, so parts of a vacated spot that only
    /// come into view later (from behind a depth edge) clear as fast. Default 15 (0.5 s
    /// at 30 Hz).
    pub change_window_frames: u32,
    /// Decay: voxels in view whose pixel returned no valid depth lose this much weight per
    /// frame (surfaces that were there but are no longer seen, e.g. in front of a window
    /// or beyond range). In-view bricks are then visited even without depth. 0 disables.
    pub decay_weight: f32,
}

impl Default for DynamicConfig {
    fn default() -> Self {
        DynamicConfig {
            visit_free_space: false,
            confident_margin_voxels: 2.0,
            change_min_voxels: 0,
            reset_weight: 1.0,
            change_window_frames: 15,
            decay_weight: 0.0,
        }
    }
}

impl DynamicConfig {
    /// The tested preset for scenes with moving objects: free-space visiting and change
    /// detection on, decay off.
    pub fn on() -> Self {
        DynamicConfig { visit_free_space: true, change_min_voxels: 1, ..Default::default() }
    }
    /// Whether any mechanism is enabled.
    pub fn enabled(&self) -> bool {
        self.visit_free_space || self.change_min_voxels > 0 || self.decay_weight > 0.0
    }
}

impl Default for FusionConfig {
    fn default() -> Self {
        FusionConfig {
            truncation_voxels: 4.0,
            max_weight: 64.0,
            min_weight_for_mesh: 1.0,
            max_depth_m: 5.0,
            min_depth_m: 0.1,
            weighting: Weighting::Constant,
            allocation_stride_px: 4,
            carve_weight: 0.0,
            normal_band_min_cos: 1.0,
            dynamic: DynamicConfig::default(),
        }
    }
}

fn projective_band() -> f32 {
    1.0
}

/// Largest weight representable in the packed voxel (u16 in 8.8 fixed point).
pub const MAX_REPRESENTABLE_WEIGHT: f32 = 255.0;

impl FusionConfig {
    /// Truncation distance in metres for a map.
    pub fn truncation_m(&self, map: &MapConfig) -> f32 {
        self.truncation_voxels * map.voxel_size_m
    }
    /// Whether the band is measured along the normal (see `normal_band_min_cos`).
    pub fn normal_band(&self) -> bool {
        self.normal_band_min_cos < 1.0
    }
    /// Widest band along a ray, metres: the truncation over the smallest cosine.
    pub fn max_band_m(&self, map: &MapConfig) -> f32 {
        self.truncation_m(map) / self.normal_band_min_cos.clamp(0.05, 1.0)
    }
    /// Check ranges.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::InvalidConfig(m));
        if !(self.truncation_voxels.is_finite() && self.truncation_voxels >= 1.0 && self.truncation_voxels <= 32.0) {
            return bad(format!("truncation_voxels must be in [1, 32], got {}", self.truncation_voxels));
        }
        if !(self.max_weight.is_finite() && self.max_weight >= 1.0 && self.max_weight <= MAX_REPRESENTABLE_WEIGHT) {
            return bad(format!("max_weight must be in [1, 255], got {}", self.max_weight));
        }
        if !(self.min_weight_for_mesh.is_finite() && self.min_weight_for_mesh >= 0.0) {
            return bad(format!("min_weight_for_mesh must be >= 0, got {}", self.min_weight_for_mesh));
        }
        if !(self.min_depth_m.is_finite() && self.min_depth_m >= 0.0 && self.max_depth_m > self.min_depth_m) {
            return bad(format!(
                "need 0 <= min_depth_m < max_depth_m, got {} and {}",
                self.min_depth_m, self.max_depth_m
            ));
        }
        if !(1..=64).contains(&self.allocation_stride_px) {
            return bad(format!("allocation_stride_px must be in 1..=64, got {}", self.allocation_stride_px));
        }
        if !(self.carve_weight.is_finite() && self.carve_weight >= 0.0) {
            return bad(format!("carve_weight must be >= 0, got {}", self.carve_weight));
        }
        if !(0.05..=1.0).contains(&self.normal_band_min_cos) {
            return bad(format!("normal_band_min_cos must be in [0.05, 1], got {}", self.normal_band_min_cos));
        }
        let d = &self.dynamic;
        if !(d.confident_margin_voxels.is_finite() && d.confident_margin_voxels >= 0.0) {
            return bad(format!("dynamic.confident_margin_voxels must be >= 0, got {}", d.confident_margin_voxels));
        }
        if !(d.reset_weight.is_finite() && d.reset_weight > 0.0 && d.reset_weight <= self.max_weight) {
            return bad(format!("dynamic.reset_weight must be in (0, max_weight], got {}", d.reset_weight));
        }
        if !(d.decay_weight.is_finite() && d.decay_weight >= 0.0) {
            return bad(format!("dynamic.decay_weight must be >= 0, got {}", d.decay_weight));
        }
        if d.change_min_voxels > 512 {
            return bad(format!("dynamic.change_min_voxels must be <= 512 (a brick), got {}", d.change_min_voxels));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate() {
        MapConfig::default().validate().unwrap();
        FusionConfig::default().validate().unwrap();
        assert!((FusionConfig::default().truncation_m(&MapConfig::default()) - 0.08).abs() < 1e-6);
    }

    #[test]
    fn out_of_range_rejected() {
        assert!(MapConfig::with_voxel_size(0.0).validate().is_err());
        assert!(FusionConfig { max_weight: 1000.0, ..Default::default() }.validate().is_err());
        assert!(FusionConfig { allocation_stride_px: 0, ..Default::default() }.validate().is_err());
    }
}
