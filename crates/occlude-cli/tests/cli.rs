//! The `occlude` binary as a user runs it.

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;
use std::process::Command;

fn occlude() -> Command {
    Command::new(env!("CARGO_BIN_EXE_occlude"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("occlude-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn demo_writes_mesh_picture_and_report() {
    let out = tmp("demo");
    let st = occlude().args(["demo", "--seconds", "0.3", "--downscale", "4", "--out"]).arg(&out).output().unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let stdout = String::from_utf8_lossy(&st.stdout);
    assert!(stdout.contains("accuracy mean"), "{stdout}");
    for f in ["demo.ply", "demo.glb", "preview.png", "report.json"] {
        assert!(out.join(f).metadata().unwrap().len() > 100, "{f} missing or empty");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert!(report["timings_ms"]["fusion"]["p50"].as_f64().unwrap() > 0.0);
    assert!(report["triangles"].as_u64().unwrap() > 1000);
    assert!(report["accuracy_mean_m"].as_f64().unwrap() < 0.01);
}

#[test]
fn reconstruct_reports_a_missing_dataset_clearly() {
    let st = occlude()
        .args(["reconstruct", "--format", "7scenes", "--input", "/nonexistent/occlude", "--out", "x.ply"])
        .output()
        .unwrap();
    assert_eq!(st.status.code(), Some(1));
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(err.contains("error:") && err.contains("/nonexistent/occlude"), "{err}");
}

#[test]
fn reconstruct_seven_scenes_writes_report_with_required_keys() {
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/7scenes-redkitchen");
    if !data.is_dir() {
        eprintln!("skipping: ../shared/data missing");
        return;
    }
    let out = tmp("recon");
    std::fs::create_dir_all(&out).unwrap();
    let st = occlude()
        .args(["reconstruct", "--format", "7scenes", "--voxel-size", "0.04", "--frames", "5", "--input"])
        .arg(&data)
        .arg("--out")
        .arg(out.join("k.glb"))
        .arg("--report")
        .arg(out.join("r.json"))
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("r.json")).unwrap()).unwrap();
    assert_eq!(r["frames"], 5);
    for stage in ["fusion", "meshing"] {
        for q in ["p50", "p95", "p99", "max"] {
            assert!(r["timings_ms"][stage][q].is_number(), "timings_ms.{stage}.{q}");
        }
    }
    for k in ["voxels_bytes", "mesh_bytes", "overhead_bytes"] {
        assert!(r["memory_bytes"][k].is_number(), "memory_bytes.{k}");
    }
    assert!(r["vertices"].as_u64().unwrap() > 0 && r["triangles"].as_u64().unwrap() > 0);
    assert_eq!(&std::fs::read(out.join("k.glb")).unwrap()[..4], b"glTF");
}

#[test]
fn bench_quick_rays_scenario_writes_json_and_report() {
    let out = tmp("bench");
    let st = occlude()
        .args(["bench", "--quick", "--scenario", "rays", "--out"])
        .arg(&out)
        .arg("--report")
        .arg(out.join("report"))
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("suite.json")).unwrap()).unwrap();
    let series = &s["results"][0]["series"]["integrate_ms_per_cloud_p50"];
    assert_eq!(series.as_array().unwrap().len(), 3);
    assert!(std::fs::read_to_string(out.join("report/index.html")).unwrap().contains("<img"));
}

#[test]
fn demo_building_through_the_engine_reports_budgets_and_latency() {
    let out = tmp("building");
    let st = occlude()
        .args(["demo", "--scene", "building", "--seconds", "0.5", "--downscale", "4", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    for q in ["p50", "p95", "p99", "max"] {
        assert!(r["timings_ms"]["tick"][q].is_number(), "timings_ms.tick.{q}");
    }
    assert!(r["latency_ms"]["p50"].is_number() && r["latency_ms"]["p99"].is_number());
    assert!(r["frames_dropped"].is_number() && r["sectors_evicted"].is_number() && r["sectors_restored"].is_number());
    assert!(r["memory_bytes"]["disk_bytes"].is_number() && r["memory_bytes"]["device_bytes"].is_number());
    assert!(r["triangles"].as_u64().unwrap() > 0);
}

#[test]
fn reconstruct_with_a_ground_truth_mesh_reports_ghost_area_per_update() {
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/replica-office0");
    if !data.is_dir() {
        eprintln!("skipping: ../shared/data missing");
        return;
    }
    let out = tmp("ghosts");
    std::fs::create_dir_all(&out).unwrap();
    let st = occlude()
        .args(["reconstruct", "--format", "replica", "--voxel-size", "0.04", "--frames", "4", "--mesh-every", "2"])
        .arg("--input")
        .arg(&data)
        .arg("--out")
        .arg(out.join("r.ply"))
        .arg("--report")
        .arg(out.join("r.json"))
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("r.json")).unwrap()).unwrap();
    let ghost = r["ghost_area_m2"].as_f64().unwrap();
    let area = r["surface_area_m2"].as_f64().unwrap();
    // A static, noise-free scene: spurious surface is a small share of the mesh.
    assert!(ghost >= 0.0 && ghost < 0.05 * area, "ghost {ghost} m² of {area} m²");
    let per = r["ghost_area_per_update_m2"].as_array().unwrap();
    assert_eq!(per.len(), 2, "one value per mesh update");
    assert_eq!(per[1][0], 4);
    assert!((per[1][1].as_f64().unwrap() - ghost).abs() < 1e-9, "the last update is the final mesh");
}
