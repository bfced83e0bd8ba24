//! `occlude render` as a user runs it: the built-in room (small) and a 7-Scenes folder.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

fn occlude() -> Command {
    Command::new(env!("CARGO_BIN_EXE_occlude"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("occlude-cli-render-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn seven_scenes() -> Option<PathBuf> {
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/7scenes-redkitchen");
    if data.is_dir() {
        Some(data)
    } else {
        eprintln!("skipping: ../shared/data missing");
        None
    }
}

fn read_report(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).expect("report written")).expect("report is JSON")
}

/// The fields the issue asks for, in range.
fn check_report_fields(r: &serde_json::Value, views: usize) {
    for k in ["visibility_correct", "false_visible", "false_hidden", "edge_within_2px"] {
        let x = r[k].as_f64().unwrap_or_else(|| panic!("{k} missing"));
        assert!((0.0..=1.0).contains(&x), "{k} = {x}");
    }
    let shares = ["visibility_correct", "false_visible", "false_hidden"].map(|k| r[k].as_f64().unwrap());
    assert!((shares.iter().sum::<f64>() - 1.0).abs() < 1e-9, "{shares:?}");
    for k in ["edge_error_p50_px", "edge_error_p95_px", "edge_error_p99_px"] {
        assert!(r[k].as_f64().is_some_and(|x| x >= 0.0), "{k}");
    }
    let ms = r["render_ms_per_view"].as_array().expect("render_ms_per_view");
    assert_eq!(ms.len(), views);
    assert!(ms.iter().all(|x| x.as_f64().is_some_and(|x| x > 0.0)));
    assert_eq!(r["views"].as_array().expect("views").len(), views);
    assert!(r["total"]["hologram_pixels"].as_u64().unwrap() > 1000, "holograms barely in view");
    assert!(r["triangles"].as_u64().unwrap() > 0);
}

fn check_pngs(r: &serde_json::Value, at_least: usize) {
    let images = r["images"].as_array().expect("images");
    assert!(images.len() >= at_least, "{} images", images.len());
    for p in images {
        let bytes = std::fs::read(p.as_str().unwrap()).expect("image exists");
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{p}");
    }
}

#[test]
fn render_seven_scenes_writes_images_and_report() {
    let Some(data) = seven_scenes() else { return };
    let out = tmp("7scenes");
    let report = out.join("r.json");
    // 4 frames fused at 4 cm; views at frames 0 and 2 (640×480).
    let st = occlude()
        .args(["render", "--format", "7scenes", "--frames", "4", "--render-every", "2", "--voxel-size", "0.04"])
        .arg("--input")
        .arg(&data)
        .arg("--out")
        .arg(out.join("img"))
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let r = read_report(&report);
    check_report_fields(&r, 2);
    assert_eq!(r["scene"], "7scenes");
    assert_eq!(r["occlusion"], "mesh");
    assert_eq!(r["scan_frames"], 4);
    assert!(r["ground_truth"].as_str().unwrap().contains("depth frame"), "{}", r["ground_truth"]);
    assert_eq!(r["views"][1]["frame"], 2);
    // On real data the holograms must be partly hidden, with edges to measure.
    let t = &r["total"];
    assert!(t["truly_visible"].as_f64().unwrap() < 0.99, "nothing hidden: {t}");
    assert!(t["edges"]["truth_edge_pixels"].as_u64().unwrap() > 50, "{t}");
    check_pngs(&r, 2 * 8);
    assert!(out.join("img/view01_optical.png").is_file() && out.join("img/render-report.json").is_file());
}

#[test]
fn render_reports_a_missing_dataset_clearly() {
    let st = occlude()
        .args(["render", "--format", "7scenes", "--input", "/nonexistent/occlude", "--out"])
        .arg(tmp("missing"))
        .output()
        .unwrap();
    assert_eq!(st.status.code(), Some(1), "{}", String::from_utf8_lossy(&st.stderr));
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(err.contains("error:") && err.contains("/nonexistent/occlude") && !err.contains("panicked"), "{err}");
}

#[test]
fn render_refuses_hybrid_against_its_own_sensor_depth() {
    let Some(data) = seven_scenes() else { return };
    let st = occlude()
        .args(["render", "--format", "7scenes", "--frames", "2", "--occlusion", "hybrid", "--no-images", "--input"])
        .arg(&data)
        .arg("--out")
        .arg(tmp("hybrid"))
        .output()
        .unwrap();
    assert_eq!(st.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&st.stderr).contains("ground-truth mesh"));
}

#[test]
fn render_room_small_reports_hybrid_and_mesh_only() {
    let out = tmp("room");
    let report = out.join("r.json");
    let st = occlude()
        .args(["render", "--width", "160", "--height", "120", "--seconds", "0.5", "--scan-downscale", "4"])
        .arg("--out")
        .arg(out.join("img"))
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let r = read_report(&report);
    check_report_fields(&r, 4);
    assert_eq!(r["occlusion"], "hybrid");
    assert!(r["mesh_only"]["edge_within_2px"].as_f64().is_some());
    check_pngs(&r, 4 * 8);
    assert!(!out.join("img/view00_video.png").metadata().map(|m| m.len() == 0).unwrap_or(true));
}
