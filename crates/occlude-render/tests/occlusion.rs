//! Occlusion renderer tests: the room target (CPU oracle and GPU), GPU vs CPU mask parity,
//! hybrid occlusion with live depth, optical and video see-through, external GPU buffers,
//! glTF holograms.
//!
//! GPU tests print "skipping: no GPU adapter" without one, and fail instead with
//! `OCCLUDE_REQUIRE_GPU=1`.

use glam::Vec3;
use occlude_core::{Intrinsics, Mesh, Pose, Reconstruction};
use occlude_render::demo::{room_holograms, write_composites};
use occlude_render::image::{synthetic_colour, write_png};
use occlude_render::metrics::{error_rgba, truth_depth};
use occlude_render::{
    Camera, CpuRenderer, DebugView, ExternalOccluder, GpuRenderer, Hologram, Occluder, OcclusionMetrics,
    RenderSettings, SeeThrough, ViewInput, ViewOutput, MASK_HIDDEN, MASK_NONE, MASK_VISIBLE,
};
use occlude_sim::scenario::{room_ar_eyes, room_ar_scan, room_live_depth};
use occlude_sim::scene::{Scene, Shape, ShapeScene};
use std::sync::OnceLock;

/// Share of hologram pixels with correct visibility required in the room (issue target).
const ROOM_VISIBILITY_CORRECT: f64 = 0.99;
/// Share of predicted edge pixels within 2 px of the true edge required (issue target).
const ROOM_EDGE_WITHIN_2PX: f64 = 0.95;
/// Mesh-only occlusion at 640×480 does not reach the edge target (measured 0.917): the
/// mesh's silhouette errors are the same in metres at both resolutions (p90 10–12 mm of
/// the predicted edge pixels), and 1 cm at the 2.5–3.9 m of the room views is 1.5–2.3 px
/// at 320×240 but 3–4.6 px at 640×480 (see `room_mesh_only_occlusion_at_640_cpu` for
/// where they come from). This floor only guards against regressions; the target at
/// 640×480 is met with hybrid occlusion (live depth decides at silhouettes).
const ROOM_MESH_ONLY_640_EDGE_FLOOR: f64 = 0.90;
/// With a perfect occluder mesh the pipeline (rasteriser pixel centres, depth test,
/// ground-truth ray cast, edge metric) must be exact (measured: 1.0000, all edges at 0 px).
const EXACT_MESH_VISIBILITY_CORRECT: f64 = 0.9999;
/// Share of pixels whose GPU and CPU mask values must agree.
const GPU_CPU_MASK_AGREEMENT: f64 = 0.995;
/// Largest composite difference per channel allowed between GPU and CPU on pixels whose
/// masks agree (8-bit steps; colour is quantised once more on the GPU).
const GPU_CPU_COLOUR_STEPS: i32 = 3;

fn require_gpu() -> bool {
    std::env::var("OCCLUDE_REQUIRE_GPU").is_ok_and(|v| v == "1")
}

fn gpu() -> Option<GpuRenderer> {
    match GpuRenderer::open(&Default::default()) {
        Ok(g) => Some(g),
        Err(e) if require_gpu() => panic!("OCCLUDE_REQUIRE_GPU=1 but no GPU adapter could be opened: {e}"),
        Err(e) => {
            eprintln!("skipping: no GPU adapter ({e})");
            None
        }
    }
}

fn small() -> Intrinsics {
    Intrinsics { width: 320, height: 240, fx: 292.5, fy: 292.5, cx: 159.5, cy: 119.5 }
}

/// The room scanned for 2 s at 30 Hz (60 Kinect-noise frames, 320×240) at 2 cm.
fn room() -> &'static Reconstruction {
    static R: OnceLock<Reconstruction> = OnceLock::new();
    R.get_or_init(|| room_ar_scan(60, small(), 0.02, true).expect("scan"))
}

/// The room's AR views (both eyes at each head pose) at `k`.
fn room_views(k: Intrinsics) -> Vec<Camera> {
    room_ar_eyes().into_iter().map(|p| Camera::new(k, p)).collect()
}

fn out_dir() -> std::path::PathBuf {
    let d = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("occlude-render");
    std::fs::create_dir_all(&d).expect("tmp dir");
    d
}

fn measure(outs: &[ViewOutput], cams: &[Camera], scene: &ShapeScene, tag: &str) -> OcclusionMetrics {
    let mut total = OcclusionMetrics::default();
    for (i, (o, c)) in outs.iter().zip(cams).enumerate() {
        let truth = truth_depth(|o, d, t| scene.raycast(o, d, t), c, 50.0);
        let (w, h) = (o.width as usize, o.height as usize);
        let m = OcclusionMetrics::evaluate(&o.hologram_depth, &o.occluder_depth, &truth, w, h);
        eprintln!("{tag} view {i}: correct {:.4} edges {:?}", m.visibility_correct, m.edges);
        let d = out_dir();
        write_png(&d.join(format!("{tag}_{i}_composite.png")), o.width, o.height, &o.composite).expect("png");
        write_png(&d.join(format!("{tag}_{i}_mask.png")), o.width, o.height, &o.mask_rgba()).expect("png");
        write_png(
            &d.join(format!("{tag}_{i}_errors.png")),
            o.width,
            o.height,
            &error_rgba(&o.hologram_depth, &o.occluder_depth, &truth),
        )
        .expect("png");
        for (dv, img) in &o.debug {
            write_png(&d.join(format!("{tag}_{i}_{}.png", dv.name())), o.width, o.height, img).expect("png");
        }
        if i == 0 {
            total = m;
        } else {
            total.merge(&m);
        }
    }
    total
}

fn check_room(m: &OcclusionMetrics) {
    check_room_with(m, ROOM_EDGE_WITHIN_2PX);
}

fn check_room_with(m: &OcclusionMetrics, edge_within_2px: f64) {
    eprintln!("room total: {m:?}");
    assert!(m.hologram_pixels > 10_000, "holograms barely in view: {}", m.hologram_pixels);
    assert!(m.truly_visible_share_ok(), "degenerate scenario");
    assert!(m.visibility_correct >= ROOM_VISIBILITY_CORRECT, "visibility correct {:.4}", m.visibility_correct);
    assert!(m.edges.within_2px >= edge_within_2px, "edge pixels within 2 px {:.4}", m.edges.within_2px);
}

/// The Kinect's own 640×480 intrinsics (585 px focal length).
fn full() -> Intrinsics {
    Intrinsics { width: 640, height: 480, fx: 585.0, fy: 585.0, cx: 319.5, cy: 239.5 }
}

trait Sanity {
    fn truly_visible_share_ok(&self) -> bool;
}
impl Sanity for OcclusionMetrics {
    // Both visible and hidden hologram pixels must be present, or the test says nothing.
    fn truly_visible_share_ok(&self) -> bool {
        self.truly_visible > 0.1 && self.truly_visible < 0.95 && self.edges.truth_edge_pixels > 200
    }
}

fn room_inputs() -> (Vec<Occluder>, Vec<Hologram>, Vec<Camera>) {
    (Occluder::from_reconstruction(room()), room_holograms(), room_views(small()))
}

/// The issue target with mesh-only occlusion (no live depth) at 320×240. Measured 0.9911
/// correct, 0.954 of edge pixels within 2 px.
#[test]
fn room_occlusion_meets_target_cpu() {
    let (occ, holo, cams) = room_inputs();
    let mut r = CpuRenderer::new();
    r.set_occluders(&occ);
    r.set_holograms(&holo);
    let views: Vec<ViewInput> = cams.iter().map(|&c| ViewInput::new(c)).collect();
    let s = RenderSettings { debug: vec![DebugView::Normal, DebugView::Sector], ..Default::default() };
    let outs = r.render(&views, &s).expect("render");
    let m = measure(&outs, &cams, &ShapeScene::room(), "cpu_room");
    check_room(&m);
}

/// Hybrid occlusion in the room: each eye is one of the rig's depth cameras, so its
/// current (noisy, 1 % dropout) depth frame at the rendered viewpoint is the live depth;
/// it decides wherever it differs from the 2 s, 2 cm mesh by more than 5 cm, i.e. at the
/// silhouettes. Measured: 640×480 0.9990 correct, 0.991 of edge pixels within 2 px;
/// 320×240 0.9993 / 1.000 (over eight sub-voxel shifts of the grid, example
/// `room_edge_sweep`: 640×480 0.979–0.996, 320×240 0.988–1.000).
#[test]
fn room_hybrid_occlusion_meets_target_at_320_and_640_cpu() {
    let mut r = CpuRenderer::new();
    r.set_occluders(&Occluder::from_reconstruction(room()));
    r.set_holograms(&room_holograms());
    for (k, tag) in [(small(), "cpu_hybrid_320"), (full(), "cpu_hybrid_640")] {
        let cams = room_views(k);
        let live: Vec<Vec<f32>> = cams
            .iter()
            .enumerate()
            .map(|(i, c)| room_live_depth(c.intrinsics, c.world_from_camera, true, 5000 + i as u64))
            .collect();
        let views: Vec<ViewInput> =
            cams.iter().zip(&live).map(|(&c, l)| ViewInput { camera: c, live_depth: Some(l), colour: None }).collect();
        let outs = r.render(&views, &RenderSettings::default()).expect("render");
        let m = measure(&outs, &cams, &ShapeScene::room(), tag);
        eprintln!("{tag}");
        check_room(&m);
    }
}

/// Mesh-only occlusion at 640×480: the visibility target holds (0.9916), the edge target
/// does not (0.917; see [`ROOM_MESH_ONLY_640_EDGE_FLOOR`]). Three quarters of the bad
/// edge pixels are in the two cabinet views (0.63/0.65 within 2 px), where the scan sees
/// the cabinet top (y = 1.2 m, exactly on a voxel-centre plane at 2 cm) only at 10–15°
/// grazing: the projective band of ±4 voxels along z is then less than a voxel deep along
/// the normal, the voxels below the plane are (almost) never observed, the voxels on it
/// hold ≈ 0 of either sign, and the top is meshed with holes near its back edge (a fusion
/// matter; shift the grid by half a voxel and those views reach 1.00). The rest are
/// silhouettes about a centimetre off. Over eight sub-voxel grid shifts (example
/// `room_edge_sweep`) mesh-only 640×480 gives 0.903–0.993, 320×240 0.954–1.000.
#[test]
fn room_mesh_only_occlusion_at_640_cpu() {
    let mut r = CpuRenderer::new();
    r.set_occluders(&Occluder::from_reconstruction(room()));
    r.set_holograms(&room_holograms());
    let cams = room_views(full());
    let views: Vec<ViewInput> = cams.iter().map(|&c| ViewInput::new(c)).collect();
    let outs = r.render(&views, &RenderSettings { hybrid_tolerance_m: None, ..Default::default() }).expect("render");
    let m = measure(&outs, &cams, &ShapeScene::room(), "cpu_mesh_640");
    check_room_with(&m, ROOM_MESH_ONLY_640_EDGE_FLOOR);
}

/// The room's walls and boxes as exact triangle meshes (the sphere, cylinder and bumps
/// are left out: they cannot be tessellated exactly).
fn exact_box_room() -> (ShapeScene, Vec<Occluder>) {
    let room = ShapeScene::room();
    let mut shapes = Vec::new();
    let mut occ = Vec::new();
    for s in room.shapes {
        match s {
            Shape::Room { min, max } => {
                occ.push(Occluder::whole(Hologram::box_yaw((min + max) * 0.5, (max - min) * 0.5, 0.0, Vec3::ONE).mesh));
            }
            Shape::Box { center, half, yaw } => {
                occ.push(Occluder::whole(Hologram::box_yaw(center, half, yaw, Vec3::ONE).mesh))
            }
            _ => continue,
        }
        shapes.push(s);
    }
    (ShapeScene { shapes }, occ)
}

/// With the true geometry as the occluder mesh, occlusion must come out exact: this pins
/// the conventions the metric depends on (rasteriser pixel centres and fill rule, the
/// strict depth test, the ground-truth ray cast at the same pixel centres, the edge
/// definition) — a half-pixel offset or a depth bias anywhere would show here.
#[test]
fn exact_room_mesh_gives_exact_occlusion() {
    let (scene, occ) = exact_box_room();
    let mut r = CpuRenderer::new();
    r.set_occluders(&occ);
    r.set_holograms(&room_holograms());
    let cams = room_views(full());
    let views: Vec<ViewInput> = cams.iter().map(|&c| ViewInput::new(c)).collect();
    let outs = r.render(&views, &RenderSettings { hybrid_tolerance_m: None, ..Default::default() }).expect("render");
    let m = measure(&outs, &cams, &scene, "cpu_exact_640");
    assert!(m.hologram_pixels > 10_000 && m.edges.truth_edge_pixels > 200, "{m:?}");
    assert!(m.visibility_correct >= EXACT_MESH_VISIBILITY_CORRECT, "{m:?}");
    assert!(m.edges.within_2px == 1.0 && m.edges.p99_px <= 1.0, "{:?}", m.edges);
}

#[test]
fn room_gpu_matches_cpu_and_meets_target() {
    let Some(mut g) = gpu() else { return };
    let (occ, holo, cams) = room_inputs();
    let mut c = CpuRenderer::new();
    c.set_occluders(&occ);
    c.set_holograms(&holo);
    g.set_occluders(&occ);
    g.set_holograms(&holo);
    let views: Vec<ViewInput> = cams.iter().map(|&c| ViewInput::new(c)).collect();
    let s = RenderSettings { debug: vec![DebugView::Normal, DebugView::Sector, DebugView::Lod], ..Default::default() };
    let go = g.render(&views, &s).expect("gpu render");
    let co = c.render(&views, &s).expect("cpu render");
    for (i, (a, b)) in go.iter().zip(&co).enumerate() {
        let n = a.mask.len();
        let agree = a.mask.iter().zip(&b.mask).filter(|(x, y)| x == y).count() as f64 / n as f64;
        let holo_px = b.mask.iter().filter(|&&m| m != MASK_NONE).count();
        eprintln!("view {i}: mask agreement {agree:.5} ({holo_px} hologram px)");
        assert!(agree >= GPU_CPU_MASK_AGREEMENT, "view {i}: GPU/CPU masks agree on {agree:.5}");
        let mut bad = 0usize;
        for p in 0..n {
            if a.mask[p] == b.mask[p] {
                let d = (0..3).map(|ch| (a.composite[p * 4 + ch] as i32 - b.composite[p * 4 + ch] as i32).abs()).max();
                if d.unwrap_or(0) > GPU_CPU_COLOUR_STEPS {
                    bad += 1;
                }
            }
        }
        assert!((bad as f64) < 0.005 * n as f64, "view {i}: {bad} composite pixels differ");
    }
    let m = measure(&go, &cams, &ShapeScene::room(), "gpu_room");
    check_room(&m);
}

/// A 2 × 2 m wall 3 m in front of an identity camera, and a hologram box 2 m away.
fn wall_setup() -> (Camera, Occluder, Hologram) {
    let k = Intrinsics { width: 96, height: 72, fx: 80.0, fy: 80.0, cx: 47.5, cy: 35.5 };
    let cam = Camera::new(k, Pose::IDENTITY);
    let wall = Mesh {
        colours: Vec::new(),
        positions: vec![
            Vec3::new(-2.0, -2.0, 3.0),
            Vec3::new(2.0, -2.0, 3.0),
            Vec3::new(2.0, 2.0, 3.0),
            Vec3::new(-2.0, 2.0, 3.0),
        ],
        normals: vec![-Vec3::Z; 4],
        indices: vec![0, 1, 2, 0, 2, 3],
    };
    let holo = Hologram::box_yaw(Vec3::new(0.0, 0.0, 2.0), Vec3::splat(0.3), 0.4, Vec3::new(0.2, 0.8, 1.0));
    (cam, Occluder::whole(wall), holo)
}

type RenderFn<'a> = dyn FnMut(&[ViewInput], &RenderSettings) -> Vec<ViewOutput> + 'a;

fn both_backends(f: impl Fn(&mut RenderFn, &str)) {
    let (_, occ, holo) = wall_setup();
    let extra = Hologram::sphere(Vec3::new(1.2, 0.8, 4.0), 0.3, Vec3::ONE); // behind the wall
    let mut c = CpuRenderer::new();
    c.set_occluders(std::slice::from_ref(&occ));
    c.set_holograms(&[holo.clone(), extra.clone()]);
    f(&mut |v, s| c.render(v, s).expect("cpu"), "cpu");
    if let Some(mut g) = gpu() {
        g.set_occluders(&[occ]);
        g.set_holograms(&[holo, extra]);
        f(&mut |v, s| g.render(v, s).expect("gpu"), "gpu");
    }
}

#[test]
// Pixel `i` indexes four buffers at once.
#[allow(clippy::needless_range_loop)]
fn hybrid_live_depth_hides_hologram_behind_unmeshed_object() {
    both_backends(|render: &mut RenderFn, tag: &str| {
        let (cam, _, _) = wall_setup();
        // A "hand" 1 m away, present in the live depth only, covering the left part.
        let hand = ShapeScene {
            shapes: vec![Shape::Box { center: Vec3::new(-0.3, 0.0, 1.0), half: Vec3::new(0.15, 0.6, 0.05), yaw: 0.0 }],
        };
        let mut live = truth_depth(|o, d, t| hand.raycast(o, d, t), &cam, 10.0);
        let wall_z = 3.0f32;
        for z in &mut live {
            *z = if z.is_finite() { *z } else { wall_z };
        }
        let inputs = [ViewInput { camera: cam, live_depth: Some(&live), colour: None }];
        let hyb = render(&inputs, &RenderSettings::default()).remove(0);
        let mesh_only = render(&inputs, &RenderSettings { hybrid_tolerance_m: None, ..Default::default() }).remove(0);
        let mut hidden_by_hand = 0;
        for i in 0..live.len() {
            if hyb.hologram_depth[i] < 2.5 {
                // The box (2 m): mesh-only shows it everywhere; hybrid hides it where the hand is.
                assert_eq!(mesh_only.mask[i], MASK_VISIBLE, "{tag}");
                let expect = if live[i] < 1.5 { MASK_HIDDEN } else { MASK_VISIBLE };
                if expect == MASK_HIDDEN {
                    hidden_by_hand += 1;
                }
                assert_eq!(hyb.mask[i], expect, "{tag} pixel {i}");
            } else if hyb.hologram_depth[i].is_finite() {
                // The sphere behind the wall stays hidden: live depth agrees with the mesh.
                assert_eq!(hyb.mask[i], MASK_HIDDEN, "{tag}");
            }
        }
        assert!(hidden_by_hand > 50, "{tag}: hand hides only {hidden_by_hand} px");
    });
}

#[test]
fn hybrid_live_depth_reveals_hologram_where_mesh_has_a_ghost() {
    both_backends(|render: &mut RenderFn, tag: &str| {
        let (cam, _, _) = wall_setup();
        // Live depth says the wall moved away (5 m): the sphere at 4 m becomes visible.
        let live = vec![5.0f32; cam.intrinsics.pixels()];
        let inputs = [ViewInput { camera: cam, live_depth: Some(&live), colour: None }];
        let out = render(&inputs, &RenderSettings::default()).remove(0);
        let sphere_px = out.hologram_depth.iter().filter(|&&z| z > 3.0 && z.is_finite()).count();
        assert!(sphere_px > 20, "{tag}");
        for i in 0..live.len() {
            if out.hologram_depth[i].is_finite() {
                assert_eq!(out.mask[i], MASK_VISIBLE, "{tag}");
            }
        }
    });
}

#[test]
fn optical_see_through_paints_occluded_pixels_black() {
    both_backends(|render: &mut RenderFn, tag: &str| {
        let (cam, _, _) = wall_setup();
        let out = render(&[ViewInput::new(cam)], &RenderSettings::default()).remove(0);
        let (mut vis, mut hid) = (0, 0);
        for (i, &m) in out.mask.iter().enumerate() {
            let px = &out.composite[i * 4..i * 4 + 4];
            if m == MASK_VISIBLE {
                vis += 1;
                assert!(px[0] as u32 + px[1] as u32 + px[2] as u32 > 60, "{tag}: visible pixel too dark {px:?}");
            } else {
                if m == MASK_HIDDEN {
                    hid += 1;
                }
                assert_eq!(&px[..3], &[0, 0, 0], "{tag}: mask {m} pixel not black");
            }
        }
        assert!(vis > 300 && hid > 100, "{tag}: {vis} visible, {hid} hidden");
    });
}

#[test]
fn video_see_through_composites_over_the_camera_image() {
    both_backends(|render: &mut RenderFn, tag: &str| {
        let (cam, _, _) = wall_setup();
        let n = cam.intrinsics.pixels();
        let colour: Vec<u8> = (0..n).flat_map(|i| [(i % 251) as u8, 100, 200, 255]).collect();
        let s = RenderSettings { mode: SeeThrough::Video, ..Default::default() };
        let out = render(&[ViewInput { camera: cam, live_depth: None, colour: Some(&colour) }], &s).remove(0);
        let mut vis = 0;
        for i in 0..n {
            let px = &out.composite[i * 4..i * 4 + 3];
            if out.mask[i] == MASK_VISIBLE {
                vis += 1;
                assert_ne!(px, &colour[i * 4..i * 4 + 3], "{tag}: hologram missing at {i}");
            } else {
                assert_eq!(px, &colour[i * 4..i * 4 + 3], "{tag}: background changed at {i}");
            }
        }
        assert!(vis > 300, "{tag}");
        // Half-transparent holograms blend.
        let s = RenderSettings { mode: SeeThrough::Video, hologram_alpha: 0.5, ..Default::default() };
        let out2 = render(&[ViewInput { camera: cam, live_depth: None, colour: Some(&colour) }], &s).remove(0);
        let i = out.mask.iter().position(|&m| m == MASK_VISIBLE).expect("visible");
        for ch in 0..3 {
            let want = (colour[i * 4 + ch] as f32 + out.composite[i * 4 + ch] as f32) / 2.0;
            assert!((out2.composite[i * 4 + ch] as f32 - want).abs() <= 2.0, "{tag}");
        }
    });
}

#[test]
fn gpu_draws_external_sector_buffers() {
    use wgpu::util::DeviceExt;
    let Some(_) = gpu() else { return };
    let ctx = occlude_gpu::open_device(&Default::default()).expect("device");
    let mut g = GpuRenderer::with_context(&ctx);
    let (cam, occ, holo) = wall_setup();
    let verts: Vec<occlude_gpu::GpuVertex> = occ
        .mesh
        .positions
        .iter()
        .zip(&occ.mesh.normals)
        .map(|(p, n)| occlude_gpu::GpuVertex { position: p.to_array(), normal: n.to_array() })
        .collect();
    // Pad the buffers like a mesh arena: only `first_index..first_index + index_count`
    // are drawn (the leading padding would draw nothing of the wall).
    let mut idx = vec![0; 6];
    idx.extend_from_slice(&occ.mesh.indices);
    idx.extend_from_slice(&[0, 0, 0, 0, 0, 0]);
    let ext = ExternalOccluder {
        vertices: ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: None,
            contents: bytemuck::cast_slice(&verts),
            usage: wgpu::BufferUsages::VERTEX,
        }),
        indices: ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: None,
            contents: bytemuck::cast_slice(&idx),
            usage: wgpu::BufferUsages::INDEX,
        }),
        first_index: 6,
        index_count: 6,
        sector: None,
        lod: 0,
        bounds: None,
    };
    g.set_external_occluders(vec![ext]);
    let hidden = Hologram::sphere(Vec3::new(1.2, 0.8, 4.0), 0.4, Vec3::ONE);
    g.set_holograms(&[holo, hidden]);
    let out = g.render(&[ViewInput::new(cam)], &RenderSettings::default()).expect("render").remove(0);
    let mut c = CpuRenderer::new();
    c.set_occluders(&[occ]);
    c.set_holograms(&[wall_setup().2, Hologram::sphere(Vec3::new(1.2, 0.8, 4.0), 0.4, Vec3::ONE)]);
    let cpu = c.render(&[ViewInput::new(cam)], &RenderSettings::default()).expect("cpu").remove(0);
    let agree = out.mask.iter().zip(&cpu.mask).filter(|(a, b)| a == b).count() as f64 / out.mask.len() as f64;
    assert!(agree >= GPU_CPU_MASK_AGREEMENT, "{agree}");
    assert!(out.mask.contains(&MASK_HIDDEN) && out.mask.contains(&MASK_VISIBLE));
    let wall_px = out.occluder_depth.iter().filter(|z| (**z - 3.0).abs() < 1e-3).count();
    assert!(wall_px > out.occluder_depth.len() / 2, "wall depth missing: {wall_px}");
}

#[test]
fn glb_model_hologram_round_trips_through_our_exporter() {
    let (cam, occ, _) = wall_setup();
    let sphere = Hologram::sphere(Vec3::ZERO, 0.4, Vec3::ONE);
    let path = out_dir().join("ball.glb");
    occlude_core::export::save(&sphere.mesh, &path).expect("save glb");
    let place = Pose { rotation: glam::Mat3::IDENTITY, translation: Vec3::new(0.0, 0.0, 2.0) };
    let model = Hologram::from_glb(&path, place, 1.0, Vec3::new(1.0, 0.3, 0.3)).expect("load glb");
    assert_eq!(model.mesh.triangle_count(), sphere.mesh.triangle_count());
    let mut c = CpuRenderer::new();
    c.set_occluders(&[occ]);
    c.set_holograms(&[model]);
    let out = c.render(&[ViewInput::new(cam)], &RenderSettings::default()).expect("render").remove(0);
    let vis = out.mask.iter().filter(|&&m| m == MASK_VISIBLE).count();
    // Disc of radius ≈ 80·0.4/2 = 16 px → ≈ 800 px.
    assert!((600..1000).contains(&vis), "{vis}");
    assert!(Hologram::from_glb(&out_dir().join("missing.glb"), Pose::IDENTITY, 1.0, Vec3::ONE).is_err());
    assert!(occlude_render::hologram::parse_glb(b"not a glb at all....").is_err());
}

#[test]
fn synthetic_camera_image_is_consistent_with_truth_depth() {
    let cam = room_views(small())[0];
    let room = ShapeScene::room();
    let (rgba, depth) = synthetic_colour(|o, d, t| room.raycast(o, d, t), |p| room.sdf(p), &cam, 20.0);
    let truth = truth_depth(|o, d, t| room.raycast(o, d, t), &cam, 20.0);
    assert_eq!(rgba.len(), depth.len() * 4);
    for (a, b) in depth.iter().zip(&truth) {
        assert!((a - b).abs() < 1e-4);
    }
}

#[test]
fn demo_composites_are_written() {
    let dir = out_dir().join("demo");
    let scene = ShapeScene::room();
    let left_eyes: Vec<Camera> = room_views(full()).into_iter().step_by(2).collect();
    let colour = |c: &Camera| synthetic_colour(|o, d, t| scene.raycast(o, d, t), |p| scene.sdf(p), c, 20.0).0;
    let files = write_composites(&room().mesh(), &room_holograms(), &left_eyes, colour, &dir).expect("composites");
    assert_eq!(files.len(), 8, "{files:?}");
    assert!(files.iter().all(|f| std::fs::metadata(f).map(|m| m.len() > 1000).unwrap_or(false)));
}
