//! The ESDF of a box in the room against the scene's exact distance, and incremental
//! updates along a walk against a full rebuild.
#![allow(clippy::unwrap_used)]

use glam::Vec3;
use occlude_core::query::Esdf;
use occlude_core::{FusionConfig, MapConfig, Reconstruction};
use occlude_sim::scenario::room_scan_walk;
use occlude_sim::scene::ShapeScene;
use occlude_sim::sensor::{DepthCamera, NoiseModel};

const CELL: f32 = 0.05;

fn quantile(v: &mut [f32], q: f64) -> f32 {
    v.sort_by(f32::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

#[test]
fn room_esdf_matches_the_scene_and_incremental_equals_full() {
    let scene = ShapeScene::room();
    let cam = DepthCamera {
        intrinsics: DepthCamera::kinect().intrinsics.downscaled(2),
        noise: NoiseModel::None,
        max_range_m: 10.0,
    };
    let mut recon = Reconstruction::new(MapConfig::with_voxel_size(0.02), FusionConfig::default()).unwrap();
    // The whole room: the field knows only the surfaces inside its box.
    let (lo, hi) = (Vec3::new(-3.1, -0.1, -2.6), Vec3::new(3.1, 2.8, 2.6));
    let mut esdf = Esdf::new(lo, hi, CELL).unwrap();
    let mut incremental = 0;
    for (i, tp) in room_scan_walk(3.0).iter().enumerate() {
        let (frame, _) = cam.capture(&scene, tp.pose, tp.t_s, 0, i as u64);
        recon.integrate(&frame).unwrap();
        if i % 10 == 9 {
            let s = esdf.update(&recon.query()).unwrap();
            incremental += usize::from(!s.full && s.cells_changed > 0);
        }
    }
    esdf.update(&recon.query()).unwrap();
    assert!(incremental >= 3, "only {incremental} incremental updates changed anything");
    let mut fresh = Esdf::new(lo, hi, CELL).unwrap();
    assert!(fresh.update(&recon.query()).unwrap().full);

    let q = recon.query();
    // Whether the scene surface nearest to `c` (at `truth` from it) was observed: the
    // ESDF can only know the surfaces the walk saw (not under the table, nor most of
    // the ceiling).
    let nearest_seen = |c: Vec3, truth: f32| {
        let h = 1e-3;
        let d = |e: Vec3| scene.sdf(c + e) - scene.sdf(c - e);
        let n = Vec3::new(d(Vec3::X * h), d(Vec3::Y * h), d(Vec3::Z * h)).normalize_or_zero();
        q.distance(c - n * truth, 1.0).unwrap().is_some()
    };
    let [nx, ny, nz] = esdf.dims();
    let (mut err, mut under, mut signs, mut known) = (Vec::new(), 0usize, 0usize, 0usize);
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                let d = esdf.cell_distance(x, y, z);
                assert_eq!(d.map(f32::to_bits), fresh.cell_distance(x, y, z).map(f32::to_bits), "cell {x} {y} {z}");
                let Some(d) = d else { continue };
                known += 1;
                let c = esdf.cell_centre(x, y, z);
                let truth = scene.sdf(c);
                if truth > 2.0 * CELL && nearest_seen(c, truth) {
                    err.push((d - truth) / CELL);
                    // Nearer than any real surface: a surface that is not there.
                    under += usize::from(d < truth - CELL);
                }
                signs += usize::from(truth > 2.0 * CELL && d < 0.0);
            }
        }
    }
    assert!(known == nx * ny * nz, "{known} of {} cells have a distance", nx * ny * nz);
    let n = err.len();
    assert!(n > nx * ny * nz / 4, "{n} free cells beyond the band near seen surfaces");
    let mut abs: Vec<f32> = err.iter().map(|e| e.abs()).collect();
    let (median, p90) = (quantile(&mut abs, 0.5), quantile(&mut abs, 0.9));
    println!("{n} cells beyond the band nearest to a seen surface: |error| median {median:.3} cell, p90 {p90:.3}; {under} under by > 1 cell; {signs} wrong negative signs");
    assert!(median < 0.6 && p90 < 1.0, "median {median}, p90 {p90}");
    assert!(under * 1000 < n, "{under} of {n} cells nearer than any surface");
    assert!(signs * 1000 < n, "{signs} of {n} free cells marked inside");
    // Trilinear lookups between centres agree with the cells.
    let p = esdf.cell_centre(nx / 2, ny / 2, nz / 2);
    assert_eq!(esdf.distance(p).unwrap(), esdf.cell_distance(nx / 2, ny / 2, nz / 2));
    let g = esdf.gradient(Vec3::new(-0.5, 0.3, 0.0)).unwrap().unwrap();
    assert!(g.y > 0.9, "gradient above the floor points up: {g}");
}
