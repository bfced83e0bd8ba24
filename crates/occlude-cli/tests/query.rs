//! `occlude query` against a map file saved by the engine.

#![allow(clippy::unwrap_used)]

use glam::Vec3;
use occlude_core::{FusionConfig, MapConfig, Pose};
use occlude_engine::{Engine, EngineConfig};
use occlude_sim::scene::{Scene, ShapeScene};
use occlude_sim::sensor::DepthCamera;
use std::process::Command;

const VOXEL: f32 = 0.04;

fn poses() -> Vec<Pose> {
    (0..6)
        .map(|i| {
            let a = i as f32 * 0.7;
            let eye = Vec3::new(-1.0 + 0.25 * i as f32, 1.5, -0.5);
            Pose::look_at(eye, eye + Vec3::new(a.cos(), -0.35, a.sin()), Vec3::Y)
        })
        .collect()
}

/// The room seen from a few places, saved by the engine.
fn saved_map(path: &std::path::Path) {
    let config = EngineConfig {
        map: MapConfig { voxel_size_m: VOXEL, sector_bricks: 4 },
        fusion: FusionConfig { max_depth_m: 4.0, ..Default::default() },
        active_range_m: 6.0,
        ..Default::default()
    };
    let cam = DepthCamera { intrinsics: DepthCamera::kinect().intrinsics.downscaled(4), ..DepthCamera::kinect() };
    let mut e = Engine::cpu(config).unwrap();
    for (i, p) in poses().into_iter().enumerate() {
        e.submit(cam.capture(&ShapeScene::room(), p, i as f64 / 30.0, 0, i as u64).0).unwrap();
        e.tick(f64::INFINITY);
    }
    e.save(path).unwrap();
}

fn csv(v: &[f32]) -> String {
    v.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(",")
}

#[test]
fn hit_tests_and_distances_from_a_saved_map() {
    let dir = std::env::temp_dir().join(format!("occlude-cli-query-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let map = dir.join("room.occl");
    saved_map(&map);
    let scene = ShapeScene::room();
    let mut args = vec!["query".to_string(), "--map".into(), map.display().to_string()];
    let mut truth = Vec::new();
    // Optical axes whose surface lies within the fused depth range (4 m).
    for p in poses() {
        let d = p.rotation * Vec3::Z;
        let Some(t) = scene.raycast(p.translation, d, 3.8) else { continue };
        truth.push(t);
        args.extend(["--ray".into(), csv(&[p.translation.to_array(), d.to_array()].concat())]);
    }
    assert!(truth.len() >= 3, "only {} rays", truth.len());
    let out = Command::new(env!("CARGO_BIN_EXE_occlude")).args(&args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rays = v["rays"].as_array().unwrap();
    assert_eq!(rays.len(), truth.len());
    // The map need not hold every surface a view saw (one ray, at the sphere, finds
    // only unknown voxels in the saved map); every hit it reports is on the scene.
    let mut hits = 0;
    for (r, t) in rays.iter().zip(&truth) {
        eprintln!("{r} truth {t}");
        if r["hit"] != true {
            continue;
        }
        hits += 1;
        let d = r["distance_m"].as_f64().unwrap() as f32;
        assert!((d - t).abs() < VOXEL, "hit at {d} m, scene at {t} m");
    }
    assert!(hits + 1 >= truth.len(), "{hits} hits of {} rays", truth.len());
    // Distances: 2 cm in front of the last hit (inside the band), and far away.
    let last = rays.iter().zip(&truth).rev().find(|(r, _)| r["hit"] == true).unwrap();
    let f = |j: &serde_json::Value| {
        Vec3::from_slice(&j.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect::<Vec<_>>())
    };
    let near = f(&last.0["origin"]) + f(&last.0["direction"]) * (last.1 - 0.02);
    let out = Command::new(env!("CARGO_BIN_EXE_occlude"))
        .args(["query", "--map"])
        .arg(&map)
        .args(["--point", &csv(&near.to_array()), "--point", "40,0,0"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let pts = v["points"].as_array().unwrap();
    assert_eq!(pts[0]["known"], true, "{}", pts[0]);
    let d = pts[0]["distance_m"].as_f64().unwrap() as f32;
    assert!((d - scene.sdf(near)).abs() < 0.5 * VOXEL, "distance {d}, scene {}", scene.sdf(near));
    assert_eq!(pts[1]["known"], false);
    // Half a metre before the hit, beyond the band: the ESDF answers, no nearer than the
    // scene's surfaces and no farther than the surface the ray saw.
    let far = f(&last.0["origin"]) + f(&last.0["direction"]) * (last.1 - 0.5);
    let out = Command::new(env!("CARGO_BIN_EXE_occlude"))
        .args(["query", "--map"])
        .arg(&map)
        .args(["--point", &csv(&far.to_array()), "--esdf-cell", "0.05"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let p = &v["points"][0];
    assert_eq!((&p["known"], &p["source"]), (&serde_json::json!(true), &serde_json::json!("esdf")), "{p}");
    let d = p["distance_m"].as_f64().unwrap() as f32;
    assert!(d >= scene.sdf(far) - 0.05 - VOXEL && d <= 0.5 + 0.05 + VOXEL, "ESDF {d}, scene {}", scene.sdf(far));

    // Bad input: a clear error naming the ray, exit status 1.
    let st = Command::new(env!("CARGO_BIN_EXE_occlude"))
        .args(["query", "--map"])
        .arg(&map)
        .args(["--ray", "0,1,0,0,0,-1", "--ray", "0,1,0,nan,0,1"])
        .output()
        .unwrap();
    assert_eq!(st.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&st.stderr).contains("invalid ray 1"), "{}", String::from_utf8_lossy(&st.stderr));
    let st = Command::new(env!("CARGO_BIN_EXE_occlude"))
        .args(["query", "--map", "/nonexistent/m.occl", "--point", "0,0,0"])
        .output()
        .unwrap();
    assert_eq!(st.status.code(), Some(1));
    let st = Command::new(env!("CARGO_BIN_EXE_occlude"))
        .args(["query", "--map"])
        .arg(&map)
        .args(["--ray", "1,2"])
        .output()
        .unwrap();
    assert!(!st.status.success() && String::from_utf8_lossy(&st.stderr).contains("expected 6"));
    let _ = std::fs::remove_dir_all(&dir);
}
