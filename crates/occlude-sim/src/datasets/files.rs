//! Confined file access and the text parsing the readers share.

use super::*;

// ---------------------------------------------------------------------------------------
// Helpers

pub(super) fn io_error(path: &Path, e: std::io::Error, what: &'static str) -> DatasetError {
    if e.kind() == std::io::ErrorKind::NotFound {
        DatasetError::NotFound { what, path: path.to_path_buf() }
    } else {
        DatasetError::Io { path: path.to_path_buf(), source: e }
    }
}

pub(super) fn require_dir(dir: &Path, what: &'static str) -> Result<()> {
    if dir.is_dir() {
        Ok(())
    } else {
        Err(DatasetError::NotFound { what, path: dir.to_path_buf() })
    }
}

/// Read a whole file that must be a regular file (symbolic links followed) of at most
/// `max` bytes: devices, FIFOs and sockets are refused before they are opened.
pub(super) fn read_regular_file(path: &Path, what: &'static str, max: u64) -> Result<Vec<u8>> {
    use std::io::Read;
    let invalid = |message: String| DatasetError::Invalid { path: path.to_path_buf(), message };
    let meta = std::fs::metadata(path).map_err(|e| io_error(path, e, what))?;
    if !meta.is_file() {
        return Err(invalid(format!("{what} is not a regular file")));
    }
    let file = std::fs::File::open(path).map_err(|e| io_error(path, e, what))?;
    // The file may have been swapped since the check; read at most `max + 1` bytes anyway.
    let mut bytes = Vec::with_capacity(meta.len().min(max) as usize);
    file.take(max + 1).read_to_end(&mut bytes).map_err(|e| io_error(path, e, what))?;
    if bytes.len() as u64 > max {
        return Err(invalid(format!("{what} is larger than {max} bytes")));
    }
    Ok(bytes)
}

/// The dataset folder with every symbolic link resolved: what its files must stay inside.
#[derive(Debug)]
pub(super) struct Root {
    pub(super) dir: PathBuf,
    pub(super) canonical: PathBuf,
}

impl Root {
    pub(super) fn new(dir: &Path) -> Result<Root> {
        let canonical = dir.canonicalize().map_err(|e| io_error(dir, e, "dataset directory"))?;
        Ok(Root { dir: dir.to_path_buf(), canonical })
    }

    /// `path` (a path under the dataset folder), symbolic links resolved, stays inside the
    /// folder. For a path that does not exist (yet), its deepest existing ancestor must.
    pub(super) fn check(&self, path: &Path) -> Result<()> {
        self.resolve(path).map_err(|message| DatasetError::OutsideDataset {
            path: path.to_path_buf(),
            line: None,
            message,
        })
    }

    pub(super) fn resolve(&self, path: &Path) -> std::result::Result<(), String> {
        let mut p = path;
        loop {
            if let Ok(c) = p.canonicalize() {
                return if c.starts_with(&self.canonical) {
                    Ok(())
                } else {
                    Err(format!(
                        "resolves to {} (through a symbolic link), outside the dataset folder {}",
                        c.display(),
                        self.canonical.display()
                    ))
                };
            }
            match p.parent() {
                Some(q) if !q.as_os_str().is_empty() => p = q,
                _ => return Ok(()),
            }
        }
    }

    /// A file name read from line `line` of the list file `list`: relative, without `..`,
    /// and resolving inside the folder. Returns the joined path.
    pub(super) fn list_entry(&self, list: &Path, line: usize, name: &str) -> Result<PathBuf> {
        use std::path::Component;
        let outside =
            |message: String| DatasetError::OutsideDataset { path: list.to_path_buf(), line: Some(line), message };
        let rel = Path::new(name);
        if rel.has_root() || rel.components().any(|c| matches!(c, Component::Prefix(_) | Component::RootDir)) {
            return Err(outside(format!(
                "file name {name:?} is absolute; list files may only name files inside the dataset folder"
            )));
        }
        if rel.components().any(|c| c == Component::ParentDir) {
            return Err(outside(format!(
                "file name {name:?} contains \"..\"; list files may only name files inside the dataset folder"
            )));
        }
        let path = self.dir.join(rel);
        self.resolve(&path).map_err(|m| outside(format!("file name {name:?} {m}")))?;
        Ok(path)
    }

    /// Read a text file of the dataset (inside the folder, regular, bounded).
    pub(super) fn read_text(&self, path: &Path, what: &'static str) -> Result<String> {
        self.check(path)?;
        read_text(path, what)
    }
}

pub(super) fn read_text(path: &Path, what: &'static str) -> Result<String> {
    let bytes = read_regular_file(path, what, MAX_TEXT_FILE_BYTES)?;
    String::from_utf8(bytes)
        .map_err(|_| DatasetError::Invalid { path: path.to_path_buf(), message: "not UTF-8 text".into() })
}

pub(super) fn read_json(root: &Root, path: &Path, what: &'static str) -> Result<serde_json::Value> {
    let text = root.read_text(path, what)?;
    serde_json::from_str(&text).map_err(|e| DatasetError::Parse {
        path: path.to_path_buf(),
        line: e.line().max(1),
        message: format!("invalid JSON: {e}"),
    })
}

pub(super) fn parse_err(path: &Path, line: usize, message: impl Into<String>) -> DatasetError {
    DatasetError::Parse { path: path.to_path_buf(), line, message: message.into() }
}

/// Non-empty, non-comment lines as `(1-based line number, trimmed text)`.
pub(super) fn content_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

pub(super) fn parse_numbers(path: &Path, line_no: usize, line: &str) -> Result<Vec<f64>> {
    line.split_ascii_whitespace()
        .map(|t| t.parse::<f64>().map_err(|_| parse_err(path, line_no, format!("cannot parse {t:?} as a number"))))
        .collect()
}

pub(super) fn parse_exact<const N: usize>(path: &Path, line_no: usize, line: &str) -> Result<[f64; N]> {
    let v = parse_numbers(path, line_no, line)?;
    <[f64; N]>::try_from(v.as_slice())
        .map_err(|_| parse_err(path, line_no, format!("expected {N} numbers, found {}", v.len())))
}

pub(super) fn pose_from_row_major(path: &Path, line_no: usize, m: &[f64; 16]) -> Result<Pose> {
    Pose::from_row_major(m).map_err(|e| parse_err(path, line_no, e.to_string()))
}

/// A whole file holding one 4×4 row-major matrix (whitespace/newline separated).
pub(super) fn read_matrix_file<const N: usize>(
    root: &Root,
    path: &Path,
    what: &'static str,
) -> Result<([f64; N], usize)> {
    let text = root.read_text(path, what)?;
    let mut vals = Vec::with_capacity(N);
    let mut first_line = 0;
    let mut last_line = 1;
    for (line_no, line) in content_lines(&text) {
        if first_line == 0 {
            first_line = line_no;
        }
        last_line = line_no;
        for v in parse_numbers(path, line_no, line)? {
            if vals.len() == N {
                return Err(parse_err(path, line_no, format!("expected {N} numbers, found more")));
            }
            vals.push(v);
        }
    }
    let n = vals.len();
    let arr = <[f64; N]>::try_from(vals.as_slice())
        .map_err(|_| parse_err(path, last_line, format!("expected {N} numbers, found {n}")))?;
    Ok((arr, first_line.max(1)))
}

/// Validate intrinsics as published by a `format` file and restate them in the core's
/// pixel-centre convention.
pub(super) fn intrinsics_checked(path: &Path, format: DatasetFormat, published: Intrinsics) -> Result<Intrinsics> {
    published.validate().map_err(|e| DatasetError::Invalid { path: path.to_path_buf(), message: e.to_string() })?;
    Ok(published.from_pixel_centre_convention(format.pixel_centre()))
}

/// The first candidate that is a file, checked to resolve inside the dataset folder.
pub(super) fn first_existing(root: &Root, candidates: &[PathBuf]) -> Result<Option<PathBuf>> {
    match candidates.iter().find(|p| p.is_file()) {
        Some(p) => root.check(p).map(|()| Some(p.clone())),
        None => Ok(None),
    }
}

/// One pose per line, 16 numbers row-major (Replica `traj.txt`).
pub(super) fn read_pose_per_line(root: &Root, path: &Path) -> Result<Vec<Pose>> {
    let text = root.read_text(path, "trajectory file")?;
    content_lines(&text)
        .map(|(line_no, line)| {
            let m = parse_exact::<16>(path, line_no, line)?;
            pose_from_row_major(path, line_no, &m)
        })
        .collect()
}

pub(super) fn json_number(path: &Path, obj: &serde_json::Value, key: &str) -> Result<f64> {
    obj.get(key).and_then(|v| v.as_f64()).ok_or_else(|| DatasetError::Invalid {
        path: path.to_path_buf(),
        message: format!("missing or non-numeric \"{key}\""),
    })
}

pub(super) fn json_size(path: &Path, obj: &serde_json::Value, key: &str) -> Result<u32> {
    let v = json_number(path, obj, key)?;
    if v.fract() != 0.0 || !(1.0..=65535.0).contains(&v) {
        return Err(DatasetError::Invalid {
            path: path.to_path_buf(),
            message: format!("\"{key}\" must be a positive integer, got {v}"),
        });
    }
    Ok(v as u32)
}
