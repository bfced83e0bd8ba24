//! The readers of each layout (7-Scenes, Replica, ICL-NUIM, TUM RGB-D).

use super::*;

/// All poses of a Replica (NICE-SLAM) trajectory, whether or not depth renders exist for
/// them, with the camera intrinsics (in the core's convention, as [`Dataset::intrinsics`]):
/// for rendering synthetic views of the mesh.
pub fn replica_poses(dir: &Path) -> Result<(Intrinsics, Vec<Pose>)> {
    require_dir(dir, "dataset directory")?;
    let root = Root::new(dir)?;
    let (intrinsics, _, scene) = replica_layout(&root)?;
    let poses = read_pose_per_line(&root, &scene.join("traj.txt"))?;
    Ok((intrinsics, poses))
}

/// Write a Replica-layout `cam_params.json` for intrinsics `k` (core convention) and a
/// depth scale in units per metre, stating the principal point in the Replica convention
/// so that the Replica reader (and Open3D, which shares it) reads back exactly `k`.
pub fn write_replica_cam_params(path: &Path, k: &Intrinsics, scale: f32) -> Result<()> {
    let r = k.to_pixel_centre_convention(DatasetFormat::Replica.pixel_centre());
    let json = format!(
        "{{\"camera\": {{\"w\": {}, \"h\": {}, \"fx\": {}, \"fy\": {}, \"cx\": {}, \"cy\": {}, \"scale\": {scale}}}}}\n",
        r.width, r.height, r.fx, r.fy, r.cx, r.cy
    );
    std::fs::write(path, json).map_err(|e| io_error(path, e, "camera parameters file"))
}

// ---------------------------------------------------------------------------------------
// 7-Scenes

pub(super) fn open_7scenes(root: &Root) -> Result<Dataset> {
    let dir = root.dir.as_path();
    let k_path = dir.join("camera-intrinsics.txt");
    let (k, k_line) = read_matrix_file::<9>(root, &k_path, "camera intrinsics file")?;
    // A pinhole K: skew and the bottom row are not free. The reader has no use for a
    // skew, so a non-zero one would be silently ignored; refuse it instead.
    let (skew, bottom) = (k[1], [k[6], k[7], k[8]]);
    if skew.abs() > 1e-9 || k[3].abs() > 1e-9 || bottom != [0.0, 0.0, 1.0] {
        return Err(parse_err(
            &k_path,
            k_line,
            format!(
                "expected a pinhole matrix [fx 0 cx; 0 fy cy; 0 0 1] (zero skew, bottom row 0 0 1), got \
                 [{} {} {}; {} {} {}; {} {} {}]",
                k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7], k[8]
            ),
        ));
    }
    let intrinsics = intrinsics_checked(
        &k_path,
        DatasetFormat::SevenScenes,
        Intrinsics { width: 640, height: 480, fx: k[0] as f32, fy: k[4] as f32, cx: k[2] as f32, cy: k[5] as f32 },
    )?;

    let entries = std::fs::read_dir(dir).map_err(|e| io_error(dir, e, "dataset directory"))?;
    let mut indices = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| io_error(dir, e, "dataset directory"))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if let Some(num) = name.strip_prefix("frame-").and_then(|r| r.strip_suffix(".depth.png")) {
            if let Ok(i) = num.parse::<usize>() {
                indices.push((i, num.to_string()));
            }
        }
    }
    indices.sort();
    // `frame-1` and `frame-000001` are the same frame number: fusing both would fuse one
    // view twice (or two different views as one index).
    if let Some(w) = indices.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(DatasetError::Invalid {
            path: dir.to_path_buf(),
            message: format!(
                "frame-{}.depth.png and frame-{}.depth.png are both frame {}: keep one (7-Scenes names frames \
                 frame-NNNNNN)",
                w[0].1, w[1].1, w[0].0
            ),
        });
    }
    let mut frames = Vec::with_capacity(indices.len());
    for (index, num) in indices {
        let pose_path = dir.join(format!("frame-{num}.pose.txt"));
        let (m, first_line) = read_matrix_file::<16>(root, &pose_path, "pose file")?;
        let world_from_camera = pose_from_row_major(&pose_path, first_line, &m)?;
        let depth_path = dir.join(format!("frame-{num}.depth.png"));
        root.check(&depth_path)?;
        frames.push(FrameRef {
            index,
            depth_path,
            color_path: first_existing(
                root,
                &[dir.join(format!("frame-{num}.color.png")), dir.join(format!("frame-{num}.color.jpg"))],
            )?,
            world_from_camera,
            timestamp_s: index as f64 / NOMINAL_FPS,
        });
    }
    Ok(Dataset {
        format: DatasetFormat::SevenScenes,
        root: dir.to_path_buf(),
        intrinsics,
        depth_scale_m: 0.001,
        frames,
    })
}

// ---------------------------------------------------------------------------------------
// Replica (NICE-SLAM)

/// `(intrinsics, depth scale in metres per unit, scene folder)`.
pub(super) fn replica_layout(root: &Root) -> Result<(Intrinsics, f32, PathBuf)> {
    let dir = root.dir.as_path();
    let scene = if dir.join("traj.txt").is_file() {
        dir.to_path_buf()
    } else {
        let entries = std::fs::read_dir(dir).map_err(|e| io_error(dir, e, "dataset directory"))?;
        let mut scenes = Vec::new();
        for entry in entries {
            let p = entry.map_err(|e| io_error(dir, e, "dataset directory"))?.path();
            if p.is_dir() && p.join("traj.txt").is_file() {
                scenes.push(p);
            }
        }
        scenes.sort();
        match scenes.len() {
            0 => {
                return Err(DatasetError::NotFound {
                    what: "scene subfolder with traj.txt",
                    path: dir.join("*/traj.txt"),
                })
            }
            1 => scenes.remove(0),
            _ => {
                let names: Vec<String> = scenes.iter().map(|s| s.display().to_string()).collect();
                return Err(DatasetError::Invalid {
                    path: dir.to_path_buf(),
                    message: format!(
                        "several scene subfolders with traj.txt ({}); open one of them directly",
                        names.join(", ")
                    ),
                });
            }
        }
    };
    root.check(&scene)?;
    let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let (cam_path, cam_root) = if scene.as_path() != dir || dir.join("cam_params.json").is_file() {
        (dir.join("cam_params.json"), None)
    } else {
        // A scene folder opened directly: the camera file may sit in its parent (by design).
        (parent.join("cam_params.json"), Some(Root::new(parent)?))
    };
    let json = read_json(cam_root.as_ref().unwrap_or(root), &cam_path, "camera parameters file")?;
    let cam = json
        .get("camera")
        .ok_or_else(|| DatasetError::Invalid { path: cam_path.clone(), message: "missing \"camera\" object".into() })?;
    let intrinsics = intrinsics_checked(
        &cam_path,
        DatasetFormat::Replica,
        Intrinsics {
            width: json_size(&cam_path, cam, "w")?,
            height: json_size(&cam_path, cam, "h")?,
            fx: json_number(&cam_path, cam, "fx")? as f32,
            fy: json_number(&cam_path, cam, "fy")? as f32,
            cx: json_number(&cam_path, cam, "cx")? as f32,
            cy: json_number(&cam_path, cam, "cy")? as f32,
        },
    )?;
    let scale = json_number(&cam_path, cam, "scale")?;
    if !(scale.is_finite() && scale > 0.0) {
        return Err(DatasetError::Invalid { path: cam_path, message: format!("\"scale\" must be > 0, got {scale}") });
    }
    Ok((intrinsics, (1.0 / scale) as f32, scene))
}

pub(super) fn open_replica(root: &Root) -> Result<Dataset> {
    let (intrinsics, depth_scale_m, scene) = replica_layout(root)?;
    let poses = read_pose_per_line(root, &scene.join("traj.txt"))?;
    let results = scene.join("results");
    require_dir(&results, "Replica results folder")?;
    root.check(&results)?;
    let frames = frames_of_poses(root, poses, |i| {
        let name = |kind: &str, ext: &str| results.join(format!("{kind}{i:06}.{ext}"));
        (name("depth", "png"), [name("frame", "jpg"), name("frame", "png")])
    })?;
    Ok(Dataset { format: DatasetFormat::Replica, root: root.dir.clone(), intrinsics, depth_scale_m, frames })
}

// ---------------------------------------------------------------------------------------
// ICL-NUIM (Redwood .log)

/// Parse a Redwood/ICL `.log` trajectory: blocks of `i j k` then four matrix rows.
pub(super) fn read_redwood_log(root: &Root, path: &Path) -> Result<Vec<Pose>> {
    let text = root.read_text(path, "trajectory file")?;
    let mut lines = content_lines(&text);
    let mut poses = Vec::new();
    while let Some((header_line, header)) = lines.next() {
        let ids = parse_numbers(path, header_line, header)?;
        if ids.len() != 3 {
            return Err(parse_err(
                path,
                header_line,
                format!("expected a block header \"i j k\" (3 numbers), found {} numbers", ids.len()),
            ));
        }
        let mut m = [0.0f64; 16];
        for r in 0..4 {
            let (line_no, line) = lines.next().ok_or_else(|| {
                parse_err(path, header_line, format!("block starting here ends after {r} of 4 matrix rows"))
            })?;
            let row = parse_exact::<4>(path, line_no, line)?;
            m[4 * r..4 * r + 4].copy_from_slice(&row);
        }
        poses.push(pose_from_row_major(path, header_line + 1, &m)?);
    }
    Ok(poses)
}

pub(super) fn open_icl(root: &Root) -> Result<Dataset> {
    let dir = root.dir.as_path();
    let cam_path = dir.join("camera_primesense.json");
    let json = read_json(root, &cam_path, "camera intrinsics file")?;
    let k: Vec<f64> = json
        .get("intrinsic_matrix")
        .and_then(|v| v.as_array())
        .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
        .unwrap_or_default();
    if k.len() != 9 {
        return Err(DatasetError::Invalid {
            path: cam_path,
            message: format!("\"intrinsic_matrix\" must be an array of 9 numbers, found {}", k.len()),
        });
    }
    // Column-major: [fx 0 0, 0 fy 0, cx cy 1].
    let intrinsics = intrinsics_checked(
        &cam_path,
        DatasetFormat::Icl,
        Intrinsics {
            width: json_size(&cam_path, &json, "width")?,
            height: json_size(&cam_path, &json, "height")?,
            fx: k[0] as f32,
            fy: k[4] as f32,
            cx: k[6] as f32,
            cy: k[7] as f32,
        },
    )?;
    let poses = read_redwood_log(root, &dir.join("trajectory.log"))?;
    let depth_dir = dir.join("depth");
    require_dir(&depth_dir, "depth folder")?;
    root.check(&depth_dir)?;
    let color_dir = dir.join("color");
    let frames = frames_of_poses(root, poses, |i| {
        (
            depth_dir.join(format!("{i:05}.png")),
            [color_dir.join(format!("{i:05}.jpg")), color_dir.join(format!("{i:05}.png"))],
        )
    })?;
    Ok(Dataset { format: DatasetFormat::Icl, root: dir.to_path_buf(), intrinsics, depth_scale_m: 0.001, frames })
}

// ---------------------------------------------------------------------------------------
// TUM RGB-D

pub(super) struct TumDepth {
    pub(super) t: f64,
    pub(super) depth: PathBuf,
    pub(super) rgb: Option<PathBuf>,
}

pub(super) fn parse_timestamp(path: &Path, line_no: usize, tok: &str) -> Result<f64> {
    tok.parse::<f64>()
        .ok()
        .filter(|t| t.is_finite())
        .ok_or_else(|| parse_err(path, line_no, format!("cannot parse timestamp {tok:?}")))
}

pub(super) fn read_tum_depth_list(root: &Root) -> Result<Vec<TumDepth>> {
    let dir = root.dir.as_path();
    let assoc = dir.join("associations.txt");
    let mut out = Vec::new();
    if assoc.is_file() {
        let text = root.read_text(&assoc, "associations file")?;
        for (line_no, line) in content_lines(&text) {
            let toks: Vec<&str> = line.split_ascii_whitespace().collect();
            if toks.len() != 4 {
                return Err(parse_err(
                    &assoc,
                    line_no,
                    format!("expected \"t_rgb rgb_file t_depth depth_file\" (4 fields), found {}", toks.len()),
                ));
            }
            // associate.py writes the first file given first; accept either order.
            let depth_first = toks[1].starts_with("depth") || toks[3].starts_with("rgb");
            let (td, d, r) = if depth_first { (toks[0], toks[1], toks[3]) } else { (toks[2], toks[3], toks[1]) };
            out.push(TumDepth {
                t: parse_timestamp(&assoc, line_no, td)?,
                depth: root.list_entry(&assoc, line_no, d)?,
                rgb: Some(root.list_entry(&assoc, line_no, r)?),
            });
        }
    } else {
        let list = dir.join("depth.txt");
        let text = root.read_text(&list, "depth list (depth.txt or associations.txt)")?;
        for (line_no, line) in content_lines(&text) {
            let toks: Vec<&str> = line.split_ascii_whitespace().collect();
            if toks.len() != 2 {
                return Err(parse_err(
                    &list,
                    line_no,
                    format!("expected \"timestamp filename\" (2 fields), found {}", toks.len()),
                ));
            }
            out.push(TumDepth {
                t: parse_timestamp(&list, line_no, toks[0])?,
                depth: root.list_entry(&list, line_no, toks[1])?,
                rgb: None,
            });
        }
    }
    Ok(out)
}

pub(super) fn read_tum_groundtruth(root: &Root, path: &Path) -> Result<Vec<(f64, Pose)>> {
    let text = root.read_text(path, "ground-truth trajectory")?;
    let mut out: Vec<(f64, Pose)> = Vec::new();
    for (line_no, line) in content_lines(&text) {
        let [t, tx, ty, tz, qx, qy, qz, qw] = parse_exact::<8>(path, line_no, line)?;
        if !t.is_finite() {
            return Err(parse_err(path, line_no, "timestamp is not finite"));
        }
        let n = (qx * qx + qy * qy + qz * qz + qw * qw).sqrt();
        if !(n.is_finite() && (n - 1.0).abs() < 0.01) {
            return Err(parse_err(path, line_no, format!("quaternion is not unit length (|q| = {n})")));
        }
        let (x, y, z, w) = (qx / n, qy / n, qz / n, qw / n);
        let m = [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
            tx,
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
            ty,
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
            tz,
            0.0,
            0.0,
            0.0,
            1.0,
        ];
        out.push((t, pose_from_row_major(path, line_no, &m)?));
    }
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(out)
}

pub(super) fn nearest_pose(gt: &[(f64, Pose)], t: f64) -> Option<(f64, Pose)> {
    let i = gt.partition_point(|(tg, _)| *tg < t);
    [i.checked_sub(1), Some(i)]
        .into_iter()
        .flatten()
        .filter_map(|j| gt.get(j))
        .map(|(tg, p)| ((tg - t).abs(), *p))
        .min_by(|a, b| a.0.total_cmp(&b.0))
}

pub(super) fn open_tum(root: &Root) -> Result<Dataset> {
    let dir = root.dir.as_path();
    let cam_path = dir.join("camera.json");
    let intrinsics = if cam_path.is_file() {
        let json = read_json(root, &cam_path, "camera intrinsics file")?;
        intrinsics_checked(
            &cam_path,
            DatasetFormat::Tum,
            Intrinsics {
                width: json_size(&cam_path, &json, "width")?,
                height: json_size(&cam_path, &json, "height")?,
                fx: json_number(&cam_path, &json, "fx")? as f32,
                fy: json_number(&cam_path, &json, "fy")? as f32,
                cx: json_number(&cam_path, &json, "cx")? as f32,
                cy: json_number(&cam_path, &json, "cy")? as f32,
            },
        )?
    } else {
        TUM_DEFAULT_INTRINSICS.from_pixel_centre_convention(DatasetFormat::Tum.pixel_centre())
    };
    let depth_list = read_tum_depth_list(root)?;
    let gt = read_tum_groundtruth(root, &dir.join("groundtruth.txt"))?;
    let mut frames = Vec::with_capacity(depth_list.len());
    for (index, d) in depth_list.into_iter().enumerate() {
        let Some((gap, pose)) = nearest_pose(&gt, d.t) else {
            continue;
        };
        if gap > TUM_MAX_POSE_GAP_S {
            continue;
        }
        frames.push(FrameRef {
            index,
            depth_path: d.depth,
            color_path: d.rgb,
            world_from_camera: pose,
            timestamp_s: d.t,
        });
    }
    if frames.is_empty() {
        return Err(DatasetError::NoFrames {
            path: dir.to_path_buf(),
            message: format!("no depth frame has a ground-truth pose within {TUM_MAX_POSE_GAP_S} s"),
        });
    }
    Ok(Dataset { format: DatasetFormat::Tum, root: dir.to_path_buf(), intrinsics, depth_scale_m: 1.0 / 5000.0, frames })
}

/// Frames of a layout with one pose per frame index (Replica, ICL): `paths(i)` names frame
/// i's depth image and its colour candidates; poses without a depth image are skipped.
fn frames_of_poses(
    root: &Root,
    poses: Vec<Pose>,
    paths: impl Fn(usize) -> (PathBuf, [PathBuf; 2]),
) -> Result<Vec<FrameRef>> {
    let mut frames = Vec::new();
    for (index, pose) in poses.into_iter().enumerate() {
        let (depth_path, colour) = paths(index);
        if !depth_path.is_file() {
            continue;
        }
        root.check(&depth_path)?;
        frames.push(FrameRef {
            index,
            color_path: first_existing(root, &colour)?,
            depth_path,
            world_from_camera: pose,
            timestamp_s: index as f64 / NOMINAL_FPS,
        });
    }
    Ok(frames)
}
