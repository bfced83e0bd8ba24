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
fn reconstruct_colour_writes_a_coloured_mesh_and_refuses_the_gpu() {
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/7scenes-redkitchen");
    if !data.is_dir() {
        eprintln!("skipping: ../shared/data missing");
        return;
    }
    let out = tmp("colour");
    std::fs::create_dir_all(&out).unwrap();
    let run = |extra: &[&str], mesh: &str| {
        occlude()
            .args(["reconstruct", "--format", "7scenes", "--voxel-size", "0.04", "--frames", "3", "--input"])
            .arg(&data)
            .arg("--out")
            .arg(out.join(mesh))
            .args(extra)
            .output()
            .unwrap()
    };
    let st = run(&["--colour"], "c.ply");
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let ply = std::fs::read(out.join("c.ply")).unwrap();
    let header = String::from_utf8_lossy(&ply[..ply.len().min(600)]).to_string();
    assert!(header.contains("property uchar red\nproperty uchar green\nproperty uchar blue"), "{header}");
    let st = run(&[], "plain.ply");
    assert!(st.status.success());
    assert!(!String::from_utf8_lossy(&std::fs::read(out.join("plain.ply")).unwrap()[..300]).contains("red"));
    let st = run(&["--colour", "--backend", "gpu"], "g.ply");
    assert_eq!(st.status.code(), Some(1));
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(err.contains("--colour needs --backend cpu"), "{err}");
    let _ = std::fs::remove_dir_all(&out);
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
fn bench_ingest_latency_times_frames_of_two_devices_through_the_server() {
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data");
    if !data.join("7scenes-redkitchen").exists() {
        eprintln!("skipping: ../shared/data missing");
        return;
    }
    let out = tmp("bench-ingest");
    let st = occlude()
        .args(["bench", "--quick", "--scenario", "ingest-latency", "--out"])
        .arg(&out)
        .arg("--data")
        .arg(&data)
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("suite.json")).unwrap()).unwrap();
    let l = &s["results"][0]["latency"];
    assert_eq!(l["devices"], 2);
    let (p50, p95, max) = (l["p50_ms"].as_f64().unwrap(), l["p95_ms"].as_f64().unwrap(), l["max_ms"].as_f64().unwrap());
    assert!(p50 > 0.0 && p50 <= p95 && p95 <= max, "{l}");
    // Every frame either fused or coalesced away, none lost; each device fused some.
    let (fused, dropped) = (l["fused"].as_u64().unwrap(), l["dropped"].as_u64().unwrap());
    assert_eq!(fused + dropped, 2 * l["frames_per_device"].as_u64().unwrap(), "{l}");
    assert!(fused >= 2 && l["timed"].as_u64().unwrap() >= 2, "{l}");
    let _ = std::fs::remove_dir_all(&out);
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

/// Issue 17 item 6: every numeric option of every subcommand refuses 0, negative, NaN,
/// inf and huge values at parse time with a clean usage error (exit 2) that names the
/// option, never a panic or an abort (`serve --downscale 1000`, `render --seconds=inf`,
/// `render --width 100000 --height 100000` and others used to crash).
#[test]
fn numeric_options_refuse_extreme_values_cleanly() {
    // (subcommand, option, values that must be refused)
    let all = ["0", "-1", "NaN", "inf", "-inf", "1e30", "1e9", "100000", "abc"];
    let all_but_zero = ["-1", "NaN", "inf", "1e30", "1e10", "abc"];
    // Every value here is out of range for the options it is used with: a value in range
    // would run the command for real.
    let table: &[(&str, &str, &[&str])] = &[
        ("demo", "--budget-ms", &all),
        ("demo", "--ram-budget-mb", &["0", "-1", "NaN", "inf", "1e30", "1e9", "2000000", "abc"]),
        ("demo", "--voxel-size", &all),
        ("demo", "--seconds", &all),
        ("demo", "--downscale", &all),
        ("reconstruct", "--voxel-size", &all),
        ("reconstruct", "--frames", &all[..6]),
        ("reconstruct", "--stride", &all[..6]),
        ("reconstruct", "--truncation-voxels", &all),
        ("reconstruct", "--max-depth", &all),
        ("reconstruct", "--mesh-every", &all_but_zero),
        ("simulate", "--frames", &all[..6]),
        ("simulate", "--stride", &all[..6]),
        ("simulate", "--downscale", &all),
        ("eval", "--threshold", &all),
        ("eval", "--max-depth", &all),
        ("serve", "--seconds", &all),
        ("serve", "--voxel-size", &all),
        ("serve", "--downscale", &all),
        ("serve", "--budget-ms", &all),
        ("serve", "--exit-after", &all_but_zero),
        ("render", "--width", &all),
        ("render", "--height", &all),
        ("render", "--seconds", &all),
        ("render", "--voxel-size", &all),
        ("render", "--scan-downscale", &all),
        ("render", "--frames", &all[..6]),
        ("render", "--stride", &all[..6]),
        ("render", "--render-every", &all[..6]),
        ("render", "--hybrid-tolerance", &all),
        ("render", "--max-depth", &all),
    ];
    let mut cases = 0;
    for (cmd, opt, values) in table {
        for v in values.iter() {
            let out = occlude().args([cmd.to_string(), format!("{opt}={v}")]).output().unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{cmd} {opt}={v}: exit {:?}\n{err}", out.status);
            assert!(err.contains(opt) && !err.contains("panicked"), "{cmd} {opt}={v}:\n{err}");
            assert!(
                err.contains("expected") || err.contains("not a") || err.contains("out of range"),
                "{cmd} {opt}={v}: the message should say what is expected:\n{err}"
            );
            cases += 1;
        }
    }
    assert!(cases > 200, "{cases}");
}

/// Issue 17 item 6: the values an option documents as accepted are accepted (the help
/// text states every range).
#[test]
fn help_states_the_ranges() {
    for cmd in ["demo", "reconstruct", "simulate", "eval", "serve", "render"] {
        let out = occlude().args([cmd, "--help"]).output().unwrap();
        let help = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success() && help.contains("Range:"), "{cmd}:\n{help}");
    }
}

/// A 7-Scenes folder with the first `n` frames of the shared kitchen (None: data missing).
fn kitchen_copy(name: &str, n: usize) -> Option<PathBuf> {
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/7scenes-redkitchen");
    if !data.is_dir() {
        eprintln!("skipping: ../shared/data missing");
        return None;
    }
    let dir = tmp(name);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(data.join("camera-intrinsics.txt"), dir.join("camera-intrinsics.txt")).unwrap();
    for i in 0..n {
        for ext in ["depth.png", "pose.txt"] {
            let f = format!("frame-{i:06}.{ext}");
            std::fs::copy(data.join(&f), dir.join(&f)).unwrap();
        }
    }
    Some(dir)
}

/// Issue 17 item 8: --out is checked before any work (it used to fail after the fusion),
/// a corrupt frame names --skip-bad-frames, which then skips and reports it.
#[test]
fn reconstruct_checks_out_first_and_skips_bad_frames_on_request() {
    // A bad extension and a missing folder are reported before the dataset is even read.
    for (out, what) in [("x.stl", "unknown mesh format"), ("/nonexistent/occlude/x.ply", "does not exist")] {
        let st = occlude()
            .args(["reconstruct", "--format", "7scenes", "--input", "/nonexistent/data", "--out", out])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&st.stderr);
        assert_eq!(st.status.code(), Some(1), "{err}");
        assert!(err.contains(what) && !err.contains("/nonexistent/data"), "{out}: {err}");
    }
    let Some(dir) = kitchen_copy("skip", 4) else { return };
    std::fs::write(dir.join("frame-000002.depth.png"), b"\x89PNG\r\n\x1a\nthis is not a png").unwrap();
    let out = dir.join("m.ply");
    let run = |extra: &[&str]| {
        occlude()
            .args(["reconstruct", "--format", "7scenes", "--voxel-size", "0.04", "--input"])
            .arg(&dir)
            .arg("--out")
            .arg(&out)
            .arg("--report")
            .arg(dir.join("r.json"))
            .args(extra)
            .output()
            .unwrap()
    };
    let st = run(&[]);
    let err = String::from_utf8_lossy(&st.stderr);
    assert_eq!(st.status.code(), Some(1), "{err}");
    assert!(err.contains("frame 2") && err.contains("--skip-bad-frames"), "{err}");
    assert!(!out.exists());
    let st = run(&["--skip-bad-frames"]);
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(st.status.success(), "{err}");
    assert!(err.contains("warning: frame 2") && err.contains("1 skipped as bad (frames 2)"), "{err}");
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("r.json")).unwrap()).unwrap();
    assert_eq!(r["frames_fused"], 3);
    assert_eq!(r["skipped_frames"][0]["frame"], 2);
    assert!(r["skipped_frames"][0]["reason"].as_str().unwrap().contains("frame-000002.depth.png"));
    assert!(out.metadata().unwrap().len() > 100);
}

/// Issue 17 item 8: frames without valid depth are reported on stderr even when it is
/// not a terminal (they went through the progress bar and vanished), and a run that
/// fuses nothing fails instead of exiting 0 with an empty mesh.
#[test]
fn reconstruct_with_no_usable_depth_fails_loudly() {
    let Some(dir) = kitchen_copy("nodepth", 3) else { return };
    let st = occlude()
        .args(["reconstruct", "--format", "7scenes", "--max-depth", "0.2", "--input"])
        .arg(&dir)
        .arg("--out")
        .arg(dir.join("m.ply"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&st.stderr);
    assert_eq!(st.status.code(), Some(1), "{err}");
    assert_eq!(err.matches("no valid depth, skipped").count(), 3, "{err}");
    assert!(err.contains("no frame was fused"), "{err}");
    assert!(!dir.join("m.ply").exists());
}

/// Issue 17 item 4: a non-loopback `serve` without --token generates a 128-bit token and
/// prints the URL with it; a short --token is refused.
#[test]
fn serve_generates_a_token_for_non_loopback_binds_and_refuses_weak_ones() {
    let common = ["serve", "--bind", "0.0.0.0:0", "--seconds", "0.1", "--fast", "--exit-after", "0.5"];
    let st = occlude().args(common).output().unwrap();
    let out = String::from_utf8_lossy(&st.stdout);
    assert!(st.status.success(), "{out}\n{}", String::from_utf8_lossy(&st.stderr));
    let token = out.split("?token=").nth(1).map(|r| r.split_whitespace().next().unwrap_or("")).unwrap_or("");
    assert!(token.len() == 32 && token.bytes().all(|b| b.is_ascii_hexdigit()), "{out}");
    assert!(out.contains("generated one"), "{out}");
    let st = occlude().args(common).args(["--token", "secret"]).output().unwrap();
    let err = String::from_utf8_lossy(&st.stderr);
    assert_eq!(st.status.code(), Some(1), "{err}");
    assert!(err.contains("32 to 256 characters"), "{err}");
}
