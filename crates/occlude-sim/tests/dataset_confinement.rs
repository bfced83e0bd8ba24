//! Dataset readers stay inside the dataset folder (issue 9, dataset paths): file names from
//! TUM list files may not be absolute or contain `..`; no file a reader opens may resolve,
//! through a symbolic link, outside the folder; only regular files are read. Every refusal
//! names the list file and line, or the file.
#![allow(clippy::unwrap_used)]

use occlude_sim::datasets::{read_depth_png, write_depth_png, Dataset, DatasetError, DatasetFormat};
use std::path::{Path, PathBuf};

/// A fresh folder with `dataset/` (the dataset) and `outside/` (a sibling it must not reach).
fn scratch(tag: &str) -> (PathBuf, PathBuf, PathBuf) {
    let base = std::env::temp_dir().join(format!("occlude-confine-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let ds = base.join("dataset");
    let out = base.join("outside");
    std::fs::create_dir_all(&ds).unwrap();
    std::fs::create_dir_all(&out).unwrap();
    (base, ds, out)
}

fn write(path: &Path, text: &str) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, text).unwrap();
}

fn png(path: &Path, w: u32, h: u32) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    write_depth_png(path, w, h, &vec![5000; (w * h) as usize]).unwrap();
}

/// A TUM folder with a 4×3 camera, ground truth at t = 1 and one real depth image.
fn tum(ds: &Path, depth_list: &str) {
    write(&ds.join("camera.json"), r#"{"fx": 3, "fy": 3, "cx": 1.5, "cy": 1, "width": 4, "height": 3}"#);
    write(&ds.join("groundtruth.txt"), "# gt\n1.0 0 0 0 0 0 0 1\n");
    png(&ds.join("depth/1.png"), 4, 3);
    write(&ds.join("depth.txt"), depth_list);
}

fn open_err(format: DatasetFormat, dir: &Path) -> (DatasetError, String) {
    let e = Dataset::open(format, dir).expect_err("must be refused");
    let s = e.to_string();
    (e, s)
}

#[test]
fn tum_list_names_may_not_leave_the_folder() {
    let (base, ds, out) = scratch("tum-names");
    png(&out.join("1.png"), 4, 3);
    tum(&ds, "# depth\n1.0 depth/1.png\n");
    assert_eq!(Dataset::open(DatasetFormat::Tum, &ds).unwrap().len(), 1);

    let outside_abs = out.join("1.png").display().to_string();
    for (name, why) in [
        (outside_abs.as_str(), "absolute"),
        ("/dev/zero", "absolute"),
        ("../outside/1.png", "\"..\""),
        ("depth/../../outside/1.png", "\"..\""),
        ("depth/../depth/1.png", "\"..\""),
    ] {
        write(&ds.join("depth.txt"), &format!("# depth\n# t name\n1.0 {name}\n"));
        let (e, s) = open_err(DatasetFormat::Tum, &ds);
        assert!(matches!(e, DatasetError::OutsideDataset { line: Some(3), .. }), "{name}: {e:?}");
        assert!(s.contains("depth.txt line 3") && s.contains(why) && s.contains(name), "{name}: {s}");
    }

    // associations.txt: the depth and the colour name are both checked.
    write(&ds.join("depth.txt"), "1.0 depth/1.png\n");
    write(&ds.join("associations.txt"), "1.0 rgb/1.png 1.0 depth/1.png\n1.0 ../rgb.png 1.0 depth/1.png\n");
    let (_, s) = open_err(DatasetFormat::Tum, &ds);
    assert!(s.contains("associations.txt line 2") && s.contains("../rgb.png"), "{s}");
    write(&ds.join("associations.txt"), "1.0 depth/1.png 1.0 /etc/passwd\n");
    let (_, s) = open_err(DatasetFormat::Tum, &ds);
    assert!(s.contains("associations.txt line 1") && s.contains("absolute"), "{s}");
    write(&ds.join("associations.txt"), "1.0 rgb/1.png 1.0 ./depth/1.png\n");
    let d = Dataset::open(DatasetFormat::Tum, &ds).unwrap();
    assert!(d.load_frame(0).is_ok(), "./ is fine");
    let _ = std::fs::remove_dir_all(&base);
}

#[cfg(unix)]
#[test]
fn symbolic_links_out_of_the_folder_are_refused() {
    use std::os::unix::fs::symlink;
    let (base, ds, out) = scratch("tum-links");
    png(&out.join("1.png"), 4, 3);
    tum(&ds, "1.0 depth/link.png\n");
    // A link to a file outside.
    symlink(out.join("1.png"), ds.join("depth/link.png")).unwrap();
    let (e, s) = open_err(DatasetFormat::Tum, &ds);
    assert!(matches!(e, DatasetError::OutsideDataset { line: Some(1), .. }), "{e:?}");
    assert!(s.contains("depth.txt line 1") && s.contains("symbolic link") && s.contains("outside"), "{s}");
    // A link to a device.
    std::fs::remove_file(ds.join("depth/link.png")).unwrap();
    symlink("/dev/zero", ds.join("depth/link.png")).unwrap();
    let (_, s) = open_err(DatasetFormat::Tum, &ds);
    assert!(s.contains("depth.txt line 1") && s.contains("/dev/zero"), "{s}");
    // A linked folder, even when the file in it does not exist.
    symlink(&out, ds.join("elsewhere")).unwrap();
    write(&ds.join("depth.txt"), "1.0 elsewhere/missing.png\n");
    let (_, s) = open_err(DatasetFormat::Tum, &ds);
    assert!(s.contains("depth.txt line 1") && s.contains("elsewhere/missing.png"), "{s}");
    // Links that stay inside are followed, and the dataset folder itself may be a link.
    std::fs::remove_file(ds.join("depth/link.png")).unwrap();
    symlink("1.png", ds.join("depth/link.png")).unwrap();
    write(&ds.join("depth.txt"), "1.0 depth/link.png\n");
    assert!(Dataset::open(DatasetFormat::Tum, &ds).unwrap().load_frame(0).is_ok());
    symlink(&ds, base.join("alias")).unwrap();
    let d = Dataset::open(DatasetFormat::Tum, &base.join("alias")).unwrap();
    assert!(d.load_frame(0).is_ok());
    // Metadata files too: a ground truth linked to a device is not read.
    std::fs::remove_file(ds.join("groundtruth.txt")).unwrap();
    symlink("/dev/zero", ds.join("groundtruth.txt")).unwrap();
    let (e, s) = open_err(DatasetFormat::Tum, &ds);
    assert!(matches!(e, DatasetError::OutsideDataset { line: None, .. }) && s.contains("groundtruth.txt"), "{s}");
    let _ = std::fs::remove_dir_all(&base);
}

#[cfg(unix)]
#[test]
fn a_link_made_after_open_is_refused_at_load() {
    use std::os::unix::fs::symlink;
    let (base, ds, out) = scratch("tum-late");
    png(&out.join("1.png"), 4, 3);
    tum(&ds, "1.0 depth/1.png\n");
    let d = Dataset::open(DatasetFormat::Tum, &ds).unwrap();
    std::fs::remove_file(ds.join("depth/1.png")).unwrap();
    symlink(out.join("1.png"), ds.join("depth/1.png")).unwrap();
    let e = d.load_frame(0).unwrap_err();
    assert!(matches!(e, DatasetError::OutsideDataset { .. }), "{e:?}");
    assert!(e.to_string().contains("depth/1.png"), "{e}");
    let _ = std::fs::remove_dir_all(&base);
}

const IDENTITY_ROWS: &str = "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n";

#[cfg(unix)]
#[test]
fn seven_scenes_icl_and_replica_stay_inside_too() {
    use std::os::unix::fs::symlink;
    let (base, ds, out) = scratch("others");
    png(&out.join("depth.png"), 640, 480);
    write(&out.join("pose.txt"), IDENTITY_ROWS);

    // 7-Scenes: a depth image or a pose file linked from outside.
    let s7 = ds.join("7s");
    write(&s7.join("camera-intrinsics.txt"), "585 0 320\n0 585 240\n0 0 1\n");
    png(&s7.join("frame-000000.depth.png"), 640, 480);
    write(&s7.join("frame-000000.pose.txt"), IDENTITY_ROWS);
    assert!(Dataset::open(DatasetFormat::SevenScenes, &s7).unwrap().load_frame(0).is_ok());
    symlink(out.join("depth.png"), s7.join("frame-000001.depth.png")).unwrap();
    write(&s7.join("frame-000001.pose.txt"), IDENTITY_ROWS);
    let (e, s) = open_err(DatasetFormat::SevenScenes, &s7);
    assert!(matches!(e, DatasetError::OutsideDataset { .. }) && s.contains("frame-000001.depth.png"), "{s}");
    std::fs::remove_file(s7.join("frame-000001.depth.png")).unwrap();
    std::fs::remove_file(s7.join("frame-000000.pose.txt")).unwrap();
    symlink("/dev/zero", s7.join("frame-000000.pose.txt")).unwrap();
    let (_, s) = open_err(DatasetFormat::SevenScenes, &s7);
    assert!(s.contains("frame-000000.pose.txt") && s.contains("outside"), "{s}");
    // A colour image linked from outside is not reported as the frame's colour.
    std::fs::remove_file(s7.join("frame-000000.pose.txt")).unwrap();
    write(&s7.join("frame-000000.pose.txt"), IDENTITY_ROWS);
    symlink(out.join("depth.png"), s7.join("frame-000000.color.png")).unwrap();
    let (_, s) = open_err(DatasetFormat::SevenScenes, &s7);
    assert!(s.contains("frame-000000.color.png") && s.contains("outside"), "{s}");

    // ICL-NUIM: the depth folder linked from outside.
    let icl = ds.join("icl");
    write(
        &icl.join("camera_primesense.json"),
        r#"{"width": 640, "height": 480, "intrinsic_matrix": [525, 0, 0, 0, 525, 0, 319.5, 239.5, 1]}"#,
    );
    write(&icl.join("trajectory.log"), &format!("0 0 1\n{IDENTITY_ROWS}"));
    std::fs::create_dir_all(out.join("icl-depth")).unwrap();
    png(&out.join("icl-depth/00000.png"), 640, 480);
    symlink(out.join("icl-depth"), icl.join("depth")).unwrap();
    let (_, s) = open_err(DatasetFormat::Icl, &icl);
    assert!(s.contains("depth") && s.contains("outside"), "{s}");
    std::fs::remove_file(icl.join("depth")).unwrap();
    png(&icl.join("depth/00000.png"), 640, 480);
    assert!(Dataset::open(DatasetFormat::Icl, &icl).unwrap().load_frame(0).is_ok());

    // Replica: the trajectory linked from outside; a scene folder opened directly still
    // takes cam_params.json from its parent (the documented layout).
    let rep = ds.join("replica");
    write(
        &rep.join("cam_params.json"),
        r#"{"camera": {"w": 4, "h": 3, "fx": 3, "fy": 3, "cx": 1.5, "cy": 1, "scale": 1000}}"#,
    );
    write(&out.join("traj.txt"), "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n");
    std::fs::create_dir_all(rep.join("room0/results")).unwrap();
    png(&rep.join("room0/results/depth000000.png"), 4, 3);
    symlink(out.join("traj.txt"), rep.join("room0/traj.txt")).unwrap();
    let (_, s) = open_err(DatasetFormat::Replica, &rep);
    assert!(s.contains("traj.txt") && s.contains("outside"), "{s}");
    std::fs::remove_file(rep.join("room0/traj.txt")).unwrap();
    write(&rep.join("room0/traj.txt"), "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n");
    assert_eq!(Dataset::open(DatasetFormat::Replica, &rep).unwrap().len(), 1);
    assert_eq!(Dataset::open(DatasetFormat::Replica, &rep.join("room0")).unwrap().len(), 1);
    let _ = std::fs::remove_dir_all(&base);
}

#[cfg(unix)]
#[test]
fn only_regular_files_are_read() {
    // A device or a FIFO named directly is refused at once (no endless read, no block).
    let e = read_depth_png(Path::new("/dev/zero")).unwrap_err().to_string();
    assert!(e.contains("/dev/zero") && e.contains("not a regular file"), "{e}");
    let (base, ds, _) = scratch("fifo");
    let fifo = ds.join("depth.png");
    let made = std::process::Command::new("mkfifo").arg(&fifo).status().is_ok_and(|s| s.success());
    if made {
        let e = read_depth_png(&fifo).unwrap_err().to_string();
        assert!(e.contains("not a regular file"), "{e}");
    }
    let e = read_depth_png(&ds).unwrap_err().to_string();
    assert!(e.contains("not a regular file"), "{e}");
    let _ = std::fs::remove_dir_all(&base);
}
