//! What goes into a render and what comes out, and the per-pixel rules both backends
//! share (hybrid depth, depth test, composite, debug colours).

use crate::camera::{Camera, Projection};
use glam::Vec3;
use occlude_core::{Mesh, Reconstruction, SectorKey};

/// Mask value: no hologram at this pixel.
pub const MASK_NONE: u8 = 0;
/// Mask value: hologram present but hidden by the real world.
pub const MASK_HIDDEN: u8 = 1;
/// Mask value: hologram present and visible.
pub const MASK_VISIBLE: u8 = 2;

/// Default hybrid tolerance: where the live depth and the mesh differ by more than this,
/// the live depth decides, metres.
pub const DEFAULT_HYBRID_TOLERANCE_M: f32 = 0.05;

/// Display type.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Default)]
pub enum SeeThrough {
    /// Optical see-through (HoloLens-like): the display adds light, so occluded hologram
    /// pixels and empty pixels are black (transparent).
    #[default]
    Optical,
    /// Video see-through (phone, passthrough headset): holograms composited over the
    /// camera colour image.
    Video,
}

/// Debug renderings of the occluder mesh.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum DebugView {
    /// Colour from the world normal direction (0.5 + 0.5·n).
    Normal,
    /// Colour by level of detail.
    Lod,
    /// One colour per sector.
    Sector,
}

impl DebugView {
    /// File-name stem.
    pub fn name(&self) -> &'static str {
        match self {
            DebugView::Normal => "normal",
            DebugView::Lod => "lod",
            DebugView::Sector => "sector",
        }
    }
}

/// Render settings shared by all views of a call.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderSettings {
    /// Near/far planes.
    pub projection: Projection,
    /// Display type.
    pub mode: SeeThrough,
    /// Hybrid occlusion: `Some(tolerance_m)` lets a view's live depth decide wherever it
    /// differs from the mesh by more than the tolerance; `None` uses the mesh only.
    /// Default `Some(0.05)`.
    pub hybrid_tolerance_m: Option<f32>,
    /// Hologram opacity in video see-through, 0..1. Default 1.
    pub hologram_alpha: f32,
    /// Debug views to render as well.
    pub debug: Vec<DebugView>,
}

impl Default for RenderSettings {
    fn default() -> Self {
        RenderSettings {
            projection: Projection::default(),
            mode: SeeThrough::Optical,
            hybrid_tolerance_m: Some(DEFAULT_HYBRID_TOLERANCE_M),
            hologram_alpha: 1.0,
            debug: Vec::new(),
        }
    }
}

/// One view to render.
#[derive(Copy, Clone, Debug)]
pub struct ViewInput<'a> {
    /// The camera (eye).
    pub camera: Camera,
    /// Live z-depth of this frame in metres, `width·height`, 0 or non-finite = invalid.
    pub live_depth: Option<&'a [f32]>,
    /// Camera colour image, RGBA8, `width·height·4` bytes (video see-through background).
    pub colour: Option<&'a [u8]>,
}

impl<'a> ViewInput<'a> {
    /// A view with no live depth and no colour.
    pub fn new(camera: Camera) -> Self {
        ViewInput { camera, live_depth: None, colour: None }
    }
    /// Check buffer sizes and intrinsics.
    pub fn validate(&self) -> crate::Result<()> {
        let k = self.camera.intrinsics;
        k.validate()?;
        if let Some(d) = self.live_depth {
            if d.len() != k.pixels() {
                return Err(crate::RenderError::Input(format!(
                    "live depth has {} samples, the view {}×{} needs {}",
                    d.len(),
                    k.width,
                    k.height,
                    k.pixels()
                )));
            }
        }
        if let Some(c) = self.colour {
            if c.len() != k.pixels() * 4 {
                return Err(crate::RenderError::Input(format!(
                    "colour image has {} bytes, the view {}×{} needs {} (RGBA8)",
                    c.len(),
                    k.width,
                    k.height,
                    k.pixels() * 4
                )));
            }
        }
        Ok(())
    }
}

/// One rendered view, read back.
#[derive(Clone, Debug, Default)]
pub struct ViewOutput {
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// The AR composite, RGBA8.
    pub composite: Vec<u8>,
    /// Per pixel [`MASK_NONE`], [`MASK_HIDDEN`] or [`MASK_VISIBLE`].
    pub mask: Vec<u8>,
    /// Nearest hologram z-depth per pixel, metres (infinity where none).
    pub hologram_depth: Vec<f32>,
    /// The occluder z-depth the test used (mesh, or hybrid with live depth), metres
    /// (infinity where nothing).
    pub occluder_depth: Vec<f32>,
    /// Debug views, RGBA8, in the order requested.
    pub debug: Vec<(DebugView, Vec<u8>)>,
    /// Wall time of this view (all passes and the readback), milliseconds.
    pub render_ms: f64,
}

impl ViewOutput {
    /// The mask as an RGBA8 image: green visible, red hidden, black none.
    pub fn mask_rgba(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.mask.len() * 4);
        for &m in &self.mask {
            out.extend_from_slice(match m {
                MASK_VISIBLE => &[40, 220, 60, 255],
                MASK_HIDDEN => &[220, 40, 40, 255],
                _ => &[0, 0, 0, 255],
            });
        }
        out
    }
}

/// An occluder mesh (one sector of the reconstruction, or any mesh) with the tags the
/// debug views colour by.
#[derive(Clone, Debug, Default)]
pub struct Occluder {
    /// World-space triangles.
    pub mesh: Mesh,
    /// The sector it belongs to, if any.
    pub sector: Option<SectorKey>,
    /// Level of detail (0 = finest).
    pub lod: u8,
}

impl Occluder {
    /// One occluder per meshed sector of a CPU reconstruction, sorted by sector.
    pub fn from_reconstruction(recon: &Reconstruction) -> Vec<Occluder> {
        let mut keys = recon.meshes().sector_keys();
        keys.sort_unstable();
        keys.into_iter()
            .filter_map(|k| recon.meshes().sector_mesh(k).map(|m| (k, m)))
            .filter(|(_, m)| m.triangle_count() > 0)
            .map(|(k, m)| Occluder { mesh: m.clone(), sector: Some(k), lod: 0 })
            .collect()
    }
    /// A whole mesh as one occluder.
    pub fn whole(mesh: Mesh) -> Occluder {
        Occluder { mesh, sector: None, lod: 0 }
    }
    /// Flat colour of this occluder in a debug view (the normal view colours per pixel).
    pub fn debug_colour(sector: Option<SectorKey>, lod: u8, view: DebugView) -> Vec3 {
        match view {
            DebugView::Normal => Vec3::ONE,
            DebugView::Lod => LOD_COLOURS[(lod as usize).min(LOD_COLOURS.len() - 1)],
            DebugView::Sector => sector_colour(sector),
        }
    }
}

const LOD_COLOURS: [Vec3; 4] =
    [Vec3::new(0.2, 0.8, 0.3), Vec3::new(0.95, 0.85, 0.2), Vec3::new(0.95, 0.5, 0.15), Vec3::new(0.85, 0.2, 0.2)];

fn sector_colour(sector: Option<SectorKey>) -> Vec3 {
    let Some(k) = sector else { return Vec3::splat(0.7) };
    let p = k.0;
    let mut h = (p.x as u32).wrapping_mul(0x9E37_79B1)
        ^ (p.y as u32).wrapping_mul(0x85EB_CA77)
        ^ (p.z as u32).wrapping_mul(0xC2B2_AE3D);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^= h >> 12;
    let c = |s: u32| 0.25 + 0.7 * ((h >> s) & 0xff) as f32 / 255.0;
    Vec3::new(c(0), c(8), c(16))
}

/// The occluder depth the test uses: the mesh, unless a valid live sample differs from it
/// by more than the tolerance, in which case the live depth decides.
#[inline]
pub fn hybrid_depth(mesh_z: f32, live_z: f32, tolerance_m: f32) -> f32 {
    let live_ok = live_z > 0.0 && live_z.is_finite();
    if live_ok && (live_z - mesh_z).abs() > tolerance_m {
        live_z
    } else {
        mesh_z
    }
}

/// Shading of a surface with camera-space normal `n_cam` under a head light.
#[inline]
pub fn headlight(n_cam_z: f32) -> f32 {
    0.3 + 0.7 * n_cam_z.abs().min(1.0)
}

/// Per-pixel composite: returns (RGBA8, mask value). `holo` is the shaded hologram colour
/// (linear 0..1), `camera` the background pixel for video see-through.
#[inline]
pub fn composite_pixel(
    mode: SeeThrough,
    alpha: f32,
    holo_z: f32,
    holo: Vec3,
    occ_z: f32,
    camera: Option<[u8; 4]>,
) -> ([u8; 4], u8) {
    let present = holo_z.is_finite();
    let visible = present && holo_z < occ_z;
    let mask = if !present {
        MASK_NONE
    } else if visible {
        MASK_VISIBLE
    } else {
        MASK_HIDDEN
    };
    let q = |x: f32| (x.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
    let px = match mode {
        SeeThrough::Optical => {
            if visible {
                [q(holo.x), q(holo.y), q(holo.z), 255]
            } else {
                [0, 0, 0, 255]
            }
        }
        SeeThrough::Video => {
            let bg = camera.unwrap_or([0, 0, 0, 255]);
            if visible {
                let b = Vec3::new(bg[0] as f32, bg[1] as f32, bg[2] as f32) / 255.0;
                let c = b.lerp(holo, alpha.clamp(0.0, 1.0));
                [q(c.x), q(c.y), q(c.z), 255]
            } else {
                [bg[0], bg[1], bg[2], 255]
            }
        }
    };
    (px, mask)
}
