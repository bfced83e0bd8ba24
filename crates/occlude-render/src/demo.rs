//! AR demo content: the holograms placed in the synthetic room (the scene, its scan and
//! its views are `occlude_sim::scenario`'s), and writing AR composites of a mesh.

use crate::camera::Camera;
use crate::cpu::CpuRenderer;
use crate::hologram::Hologram;
use crate::image::write_png;
use crate::view::{DebugView, Occluder, RenderSettings, SeeThrough, ViewInput};
use crate::{RenderError, Result};
use glam::Vec3;
use occlude_core::Mesh;
use std::path::{Path, PathBuf};

/// Holograms for the room: a sphere half below the table top, a box behind the cabinet (its top above the cabinet's),
/// a sphere in front of the low box, a box partly behind the cylinder, and a column
/// piercing the table top at its far right corner.
pub fn room_holograms() -> Vec<Hologram> {
    vec![
        Hologram::sphere(Vec3::new(0.55, 0.72, 0.45), 0.22, Vec3::new(0.2, 0.6, 1.0)),
        Hologram::box_yaw(Vec3::new(-2.7, 1.1, -2.2), Vec3::new(0.14, 0.25, 0.1), 0.5, Vec3::new(1.0, 0.45, 0.1)),
        Hologram::sphere(Vec3::new(-1.0, 0.75, 1.0), 0.15, Vec3::new(0.9, 0.2, 0.8)),
        Hologram::box_yaw(Vec3::new(1.9, 0.6, -1.9), Vec3::new(0.15, 0.3, 0.15), 0.0, Vec3::new(0.3, 0.95, 0.3)),
        Hologram::box_yaw(Vec3::new(1.3, 0.55, 0.3), Vec3::new(0.06, 0.55, 0.06), 0.2, Vec3::new(1.0, 0.9, 0.2)),
    ]
}

/// Write AR composites of `mesh` (the reconstruction) with `holograms` for each of
/// `views`: optical see-through, video see-through over the camera image `colour`
/// gives for the view (RGBA8), the occlusion mask and the normal debug view, as
/// `ar_view{i}_{optical,mask,normal,video}.png`. Uses the CPU renderer (no adapter
/// needed). Returns the files written.
pub fn write_composites(
    mesh: &Mesh,
    holograms: &[Hologram],
    views: &[Camera],
    colour: impl Fn(&Camera) -> Vec<u8>,
    out_dir: &Path,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out_dir)
        .map_err(|source| RenderError::Io { path: out_dir.display().to_string(), source })?;
    let mut r = CpuRenderer::new();
    r.set_occluders(&[Occluder::whole(mesh.clone())]);
    r.set_holograms(holograms);
    let mut written = Vec::new();
    for (vi, cam) in views.iter().enumerate() {
        let colour = colour(cam);
        let input = ViewInput { camera: *cam, live_depth: None, colour: Some(&colour) };
        for mode in [SeeThrough::Optical, SeeThrough::Video] {
            let s = RenderSettings {
                mode,
                debug: if mode == SeeThrough::Optical { vec![DebugView::Normal] } else { vec![] },
                ..Default::default()
            };
            let out = r.render(&[input], &s)?.remove(0);
            let mut put = |name: String, rgba: &[u8]| -> Result<()> {
                let p = out_dir.join(name);
                write_png(&p, out.width, out.height, rgba)?;
                written.push(p);
                Ok(())
            };
            match mode {
                SeeThrough::Optical => {
                    put(format!("ar_view{vi}_optical.png"), &out.composite)?;
                    put(format!("ar_view{vi}_mask.png"), &out.mask_rgba())?;
                    for (dv, img) in &out.debug {
                        put(format!("ar_view{vi}_{}.png", dv.name()), img)?;
                    }
                }
                SeeThrough::Video => put(format!("ar_view{vi}_video.png"), &out.composite)?,
            }
        }
    }
    Ok(written)
}
