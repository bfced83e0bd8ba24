//! Triangle meshes loaded from OBJ and PLY files (ground-truth scenes and test models).
//!
//! Supported input:
//! - **OBJ**: `v x y z [...]` and `f` lines; face corners may be `i`, `i/t`, `i//n` or
//!   `i/t/n`, indices may be negative (relative to the vertices read so far), and polygons
//!   are fan-triangulated. Every other statement (`vn`, `vt`, `g`, `usemtl`, ...) is ignored.
//! - **PLY**: `ascii`, `binary_little_endian` (and `binary_big_endian`). The `vertex`
//!   element must have scalar `x`, `y`, `z` properties (any numeric type, normally
//!   float/double) among any others; the `face` element needs a list property named
//!   `vertex_indices` or `vertex_index`. Other elements and properties are skipped by type.
//!
//! All face indices are checked against the vertex count. Errors name the file, and the
//! 1-based line for text formats (byte offset for binary PLY).

use glam::Vec3;
use std::path::{Path, PathBuf};

/// Errors from loading a mesh.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    /// The file could not be read.
    #[error("cannot read {}: {source}", path.display())]
    Io {
        /// File involved.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// The extension is neither `.obj` nor `.ply`.
    #[error("{}: unsupported mesh format (expected .obj or .ply)", path.display())]
    UnsupportedFormat {
        /// File involved.
        path: PathBuf,
    },
    /// A malformed line of a text file (OBJ, ASCII PLY or a PLY header).
    #[error("{} line {line}: {message}", path.display())]
    Parse {
        /// File involved.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What was wrong.
        message: String,
    },
    /// A problem that is not tied to one text line (binary data, index range, ...).
    #[error("{}: {message}", path.display())]
    Invalid {
        /// File involved.
        path: PathBuf,
        /// What was wrong.
        message: String,
    },
}

/// An indexed triangle mesh.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    /// Vertex positions.
    pub positions: Vec<Vec3>,
    /// Triangles as indices into `positions`.
    pub triangles: Vec<[u32; 3]>,
}

impl TriMesh {
    /// Load an `.obj` or `.ply` file (chosen by extension, case-insensitive).
    pub fn load(path: &Path) -> Result<TriMesh, MeshError> {
        let ext = path.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase());
        match ext.as_deref() {
            Some("obj") => {
                let bytes = read_file(path)?;
                TriMesh::from_obj_str(&String::from_utf8_lossy(&bytes), path)
            }
            Some("ply") => {
                let bytes = read_file(path)?;
                TriMesh::from_ply_bytes(&bytes, path)
            }
            _ => Err(MeshError::UnsupportedFormat { path: path.to_path_buf() }),
        }
    }

    /// Parse OBJ text; `name` is only used in error messages.
    pub fn from_obj_str(text: &str, name: &Path) -> Result<TriMesh, MeshError> {
        parse_obj(text, name)
    }

    /// Parse a PLY file held in memory; `name` is only used in error messages.
    pub fn from_ply_bytes(bytes: &[u8], name: &Path) -> Result<TriMesh, MeshError> {
        parse_ply(bytes, name)
    }

    /// Check that every index is in range and every position finite.
    pub fn validate(&self) -> Result<(), String> {
        let n = self.positions.len();
        if let Some(i) = self.positions.iter().position(|p| !p.is_finite()) {
            return Err(format!("vertex {i} is not finite"));
        }
        for (f, t) in self.triangles.iter().enumerate() {
            if let Some(&bad) = t.iter().find(|&&i| i as usize >= n) {
                return Err(format!("triangle {f} references vertex {bad}, but there are only {n} vertices"));
            }
        }
        Ok(())
    }

    /// Corner positions of triangle `i`. Panics if `i` is out of range.
    #[inline]
    pub fn triangle(&self, i: usize) -> [Vec3; 3] {
        let [a, b, c] = self.triangles[i];
        [self.positions[a as usize], self.positions[b as usize], self.positions[c as usize]]
    }

    /// Axis-aligned bounds `(min, max)` of all vertices; `(0, 0)` for an empty mesh.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        if self.positions.is_empty() {
            return (Vec3::ZERO, Vec3::ZERO);
        }
        self.positions
            .iter()
            .fold((Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)), |(lo, hi), &p| (lo.min(p), hi.max(p)))
    }

    /// Total surface area (square units of the positions), accumulated in f64.
    pub fn area(&self) -> f64 {
        (0..self.triangles.len()).map(|i| triangle_area(self.triangle(i))).sum()
    }

    /// `n` points distributed uniformly over the surface (area-weighted triangle choice,
    /// uniform barycentric position), each with its triangle's unit normal (orientation
    /// from the winding, counter-clockwise = front). Deterministic for a given `seed`.
    /// Returns an empty vector when the mesh has no area.
    pub fn sample_surface(&self, n: usize, seed: u64) -> Vec<(Vec3, Vec3)> {
        let mut cdf = Vec::with_capacity(self.triangles.len());
        let mut total = 0.0f64;
        for i in 0..self.triangles.len() {
            total += triangle_area(self.triangle(i));
            cdf.push(total);
        }
        if !(total > 0.0 && total.is_finite()) {
            return Vec::new();
        }
        let mut rng = SplitMix64::new(seed);
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            let target = rng.next_f64() * total;
            // First triangle whose cumulative area exceeds the target (never a zero-area one).
            let idx = cdf.partition_point(|&c| c <= target).min(cdf.len() - 1);
            let [a, b, c] = self.triangle(idx);
            let r1 = rng.next_f64().sqrt();
            let r2 = rng.next_f64();
            let (wa, wb, wc) = (1.0 - r1, r1 * (1.0 - r2), r1 * r2);
            let p = a.as_dvec3() * wa + b.as_dvec3() * wb + c.as_dvec3() * wc;
            let normal = (b - a).as_dvec3().cross((c - a).as_dvec3()).normalize_or_zero();
            out.push((p.as_vec3(), normal.as_vec3()));
        }
        out
    }
}

fn triangle_area([a, b, c]: [Vec3; 3]) -> f64 {
    0.5 * (b - a).as_dvec3().cross((c - a).as_dvec3()).length()
}

/// splitmix64: tiny, fast, statistically decent; used for reproducible surface sampling.
#[derive(Clone, Debug)]
struct SplitMix64(u64);

impl SplitMix64 {
    fn new(seed: u64) -> Self {
        SplitMix64(seed)
    }
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1) with 53 random bits.
    fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

fn read_file(path: &Path) -> Result<Vec<u8>, MeshError> {
    std::fs::read(path).map_err(|source| MeshError::Io { path: path.to_path_buf(), source })
}

// ---------------------------------------------------------------------------------------
// OBJ

fn parse_obj(text: &str, name: &Path) -> Result<TriMesh, MeshError> {
    let err = |line: usize, message: String| MeshError::Parse { path: name.to_path_buf(), line, message };
    let mut mesh = TriMesh::default();
    let mut corners: Vec<u32> = Vec::new();
    for (ln, raw) in text.lines().enumerate() {
        let line_no = ln + 1;
        let line = raw.split('#').next().unwrap_or("").trim();
        let mut toks = line.split_ascii_whitespace();
        match toks.next() {
            Some("v") => {
                let mut xyz = [0.0f32; 3];
                for (k, slot) in xyz.iter_mut().enumerate() {
                    let t =
                        toks.next().ok_or_else(|| err(line_no, format!("vertex needs 3 coordinates, found {k}")))?;
                    *slot = t.parse::<f32>().map_err(|_| err(line_no, format!("cannot parse {t:?} as a number")))?;
                }
                let p = Vec3::from(xyz);
                if !p.is_finite() {
                    return Err(err(line_no, "vertex coordinate is not finite".into()));
                }
                mesh.positions.push(p);
            }
            Some("f") => {
                corners.clear();
                let nv = mesh.positions.len() as i64;
                for t in toks {
                    let idx_str = t.split('/').next().unwrap_or("");
                    let idx: i64 =
                        idx_str.parse().map_err(|_| err(line_no, format!("cannot parse face corner {t:?}")))?;
                    let resolved = if idx > 0 {
                        idx - 1
                    } else if idx < 0 {
                        nv + idx
                    } else {
                        return Err(err(line_no, "face index 0 is invalid (OBJ indices start at 1)".into()));
                    };
                    if resolved < 0 || resolved >= nv {
                        return Err(err(
                            line_no,
                            format!("face index {idx} out of range ({nv} vertices defined so far)"),
                        ));
                    }
                    corners.push(resolved as u32);
                }
                if corners.len() < 3 {
                    return Err(err(line_no, format!("face needs at least 3 vertices, found {}", corners.len())));
                }
                for k in 1..corners.len() - 1 {
                    mesh.triangles.push([corners[0], corners[k], corners[k + 1]]);
                }
            }
            _ => {}
        }
    }
    Ok(mesh)
}

// ---------------------------------------------------------------------------------------
// PLY

#[derive(Copy, Clone, Debug, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Scalar> {
        Some(match s {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }
    fn is_integer(self) -> bool {
        !matches!(self, Scalar::F32 | Scalar::F64)
    }
}

#[derive(Clone, Debug)]
enum PropKind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

#[derive(Clone, Debug)]
struct Property {
    name: String,
    kind: PropKind,
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Property>,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq)]
enum PlyFormat {
    Ascii,
    BinaryLe,
    BinaryBe,
}

/// Source of property values, either ASCII tokens or binary bytes.
trait ValueReader {
    /// Read one value of type `ty`; errors carry a location description.
    fn read(&mut self, ty: Scalar) -> Result<f64, String>;
    /// Where we are (for error messages): "line N" or "byte offset N".
    fn location(&self) -> Location;
}

enum Location {
    Line(usize),
    Offset(usize),
}

struct AsciiReader<'a> {
    lines: std::iter::Enumerate<std::str::Lines<'a>>,
    current: std::str::SplitAsciiWhitespace<'a>,
    line_no: usize,
}

impl<'a> AsciiReader<'a> {
    fn new(text: &'a str) -> Self {
        AsciiReader { lines: text.lines().enumerate(), current: "".split_ascii_whitespace(), line_no: 0 }
    }
    fn next_token(&mut self) -> Option<&'a str> {
        loop {
            if let Some(t) = self.current.next() {
                return Some(t);
            }
            let (i, l) = self.lines.next()?;
            self.line_no = i;
            self.current = l.split_ascii_whitespace();
        }
    }
}

impl ValueReader for AsciiReader<'_> {
    fn read(&mut self, ty: Scalar) -> Result<f64, String> {
        let t = self.next_token().ok_or_else(|| "unexpected end of file".to_string())?;
        let v: f64 = t.parse().map_err(|_| format!("cannot parse {t:?} as a number"))?;
        if ty.is_integer() && v.fract() != 0.0 {
            return Err(format!("expected an integer, found {t:?}"));
        }
        Ok(v)
    }
    fn location(&self) -> Location {
        Location::Line(self.line_no)
    }
}

struct BinaryReader<'a> {
    data: &'a [u8],
    pos: usize,
    base: usize,
    big_endian: bool,
}

impl BinaryReader<'_> {
    fn take<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let end = self.pos + N;
        let bytes = self.data.get(self.pos..end).ok_or_else(|| "unexpected end of file".to_string())?;
        let mut out = [0u8; N];
        out.copy_from_slice(bytes);
        if self.big_endian {
            out.reverse();
        }
        self.pos = end;
        Ok(out)
    }
}

impl ValueReader for BinaryReader<'_> {
    #[inline]
    fn read(&mut self, ty: Scalar) -> Result<f64, String> {
        Ok(match ty {
            Scalar::I8 => i8::from_le_bytes(self.take::<1>()?) as f64,
            Scalar::U8 => u8::from_le_bytes(self.take::<1>()?) as f64,
            Scalar::I16 => i16::from_le_bytes(self.take::<2>()?) as f64,
            Scalar::U16 => u16::from_le_bytes(self.take::<2>()?) as f64,
            Scalar::I32 => i32::from_le_bytes(self.take::<4>()?) as f64,
            Scalar::U32 => u32::from_le_bytes(self.take::<4>()?) as f64,
            Scalar::F32 => f32::from_le_bytes(self.take::<4>()?) as f64,
            Scalar::F64 => f64::from_le_bytes(self.take::<8>()?),
        })
    }
    fn location(&self) -> Location {
        Location::Offset(self.base + self.pos)
    }
}

/// Split the header off: returns (header text, offset of the body).
fn split_header(bytes: &[u8]) -> Option<(&str, usize)> {
    let marker = b"end_header";
    let mut search = 0;
    while let Some(rel) = bytes.get(search..)?.windows(marker.len()).position(|w| w == marker) {
        let start = search + rel;
        let at_line_start = start == 0 || bytes[start - 1] == b'\n';
        let mut end = start + marker.len();
        // Allow trailing spaces, then CRLF or LF.
        while bytes.get(end) == Some(&b' ') || bytes.get(end) == Some(&b'\t') {
            end += 1;
        }
        if bytes.get(end) == Some(&b'\r') {
            end += 1;
        }
        if at_line_start && (bytes.get(end) == Some(&b'\n') || end == bytes.len()) {
            let body = (end + 1).min(bytes.len());
            let header = std::str::from_utf8(&bytes[..start]).ok()?;
            return Some((header, body));
        }
        search = start + 1;
    }
    None
}

fn parse_ply(bytes: &[u8], name: &Path) -> Result<TriMesh, MeshError> {
    let perr = |line: usize, message: String| MeshError::Parse { path: name.to_path_buf(), line, message };
    let invalid = |message: String| MeshError::Invalid { path: name.to_path_buf(), message };

    if !bytes.starts_with(b"ply") {
        return Err(perr(1, "not a PLY file (first line must be \"ply\")".into()));
    }
    let (header, body_start) =
        split_header(bytes).ok_or_else(|| invalid("PLY header has no \"end_header\" line (or is not text)".into()))?;

    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    let mut header_lines = 0;
    for (i, raw) in header.lines().enumerate() {
        header_lines = i + 1;
        let line_no = i + 1;
        let toks: Vec<&str> = raw.split_ascii_whitespace().collect();
        match toks.first().copied() {
            None => {}
            Some("ply") if i == 0 => {}
            Some("comment") | Some("obj_info") => {}
            Some("format") => {
                format = Some(match toks.get(1).copied() {
                    Some("ascii") => PlyFormat::Ascii,
                    Some("binary_little_endian") => PlyFormat::BinaryLe,
                    Some("binary_big_endian") => PlyFormat::BinaryBe,
                    other => return Err(perr(line_no, format!("unknown PLY format {other:?}"))),
                });
            }
            Some("element") => {
                if toks.len() != 3 {
                    return Err(perr(line_no, "expected \"element NAME COUNT\"".into()));
                }
                let count: usize =
                    toks[2].parse().map_err(|_| perr(line_no, format!("invalid element count {:?}", toks[2])))?;
                elements.push(Element { name: toks[1].to_string(), count, props: Vec::new() });
            }
            Some("property") => {
                let el =
                    elements.last_mut().ok_or_else(|| perr(line_no, "property declared before any element".into()))?;
                let bad_type = |t: &str| perr(line_no, format!("unknown property type {t:?}"));
                let prop = if toks.get(1) == Some(&"list") {
                    if toks.len() != 5 {
                        return Err(perr(line_no, "expected \"property list COUNT_TYPE ITEM_TYPE NAME\"".into()));
                    }
                    let count = Scalar::parse(toks[2]).ok_or_else(|| bad_type(toks[2]))?;
                    let item = Scalar::parse(toks[3]).ok_or_else(|| bad_type(toks[3]))?;
                    if !count.is_integer() {
                        return Err(perr(line_no, format!("list count type must be an integer, found {:?}", toks[2])));
                    }
                    Property { name: toks[4].to_string(), kind: PropKind::List { count, item } }
                } else {
                    if toks.len() != 3 {
                        return Err(perr(line_no, "expected \"property TYPE NAME\"".into()));
                    }
                    let ty = Scalar::parse(toks[1]).ok_or_else(|| bad_type(toks[1]))?;
                    Property { name: toks[2].to_string(), kind: PropKind::Scalar(ty) }
                };
                el.props.push(prop);
            }
            Some(other) => return Err(perr(line_no, format!("unexpected header keyword {other:?}"))),
        }
    }
    let format = format.ok_or_else(|| invalid("PLY header has no \"format\" line".into()))?;

    let body = &bytes[body_start..];
    match format {
        PlyFormat::Ascii => {
            let text = std::str::from_utf8(body).map_err(|_| invalid("ASCII PLY body is not valid text".into()))?;
            // Body line i (0-based) is file line header_lines + 2 + i (after end_header).
            let mut r = AsciiReader::new(text);
            let base_line = header_lines + 2;
            read_ply_body(&elements, &mut r, name, |loc| match loc {
                Location::Line(l) => Location::Line(l + base_line),
                other => other,
            })
        }
        PlyFormat::BinaryLe | PlyFormat::BinaryBe => {
            let mut r =
                BinaryReader { data: body, pos: 0, base: body_start, big_endian: format == PlyFormat::BinaryBe };
            read_ply_body(&elements, &mut r, name, |loc| loc)
        }
    }
}

fn read_ply_body<R: ValueReader>(
    elements: &[Element],
    r: &mut R,
    name: &Path,
    fix_loc: impl Fn(Location) -> Location,
) -> Result<TriMesh, MeshError> {
    let at = |r: &R, message: String| match fix_loc(r.location()) {
        Location::Line(line) => MeshError::Parse { path: name.to_path_buf(), line, message },
        Location::Offset(o) => {
            MeshError::Invalid { path: name.to_path_buf(), message: format!("byte offset {o}: {message}") }
        }
    };
    let invalid = |message: String| MeshError::Invalid { path: name.to_path_buf(), message };

    let mut mesh = TriMesh::default();
    let mut seen_vertex = false;
    let mut seen_face = false;
    let mut corners: Vec<u32> = Vec::new();
    for el in elements {
        match el.name.as_str() {
            "vertex" if !seen_vertex => {
                seen_vertex = true;
                let find = |n: &str| -> Result<usize, MeshError> {
                    let i = el
                        .props
                        .iter()
                        .position(|p| p.name == n)
                        .ok_or_else(|| invalid(format!("vertex element has no \"{n}\" property")))?;
                    if !matches!(el.props[i].kind, PropKind::Scalar(_)) {
                        return Err(invalid(format!("vertex property \"{n}\" must be a scalar")));
                    }
                    Ok(i)
                };
                let (ix, iy, iz) = (find("x")?, find("y")?, find("z")?);
                mesh.positions.reserve(el.count.min(1 << 24));
                for v in 0..el.count {
                    let mut p = [0.0f32; 3];
                    for (k, prop) in el.props.iter().enumerate() {
                        match prop.kind {
                            PropKind::Scalar(ty) => {
                                let val = r.read(ty).map_err(|m| at(r, format!("vertex {v}: {m}")))?;
                                if k == ix {
                                    p[0] = val as f32;
                                } else if k == iy {
                                    p[1] = val as f32;
                                } else if k == iz {
                                    p[2] = val as f32;
                                }
                            }
                            PropKind::List { count, item } => skip_list(r, count, item)
                                .map_err(|m| at(r, format!("vertex {v} property {}: {m}", prop.name)))?,
                        }
                    }
                    let p = Vec3::from(p);
                    if !p.is_finite() {
                        return Err(at(r, format!("vertex {v} is not finite")));
                    }
                    mesh.positions.push(p);
                }
            }
            "face" if !seen_face => {
                seen_face = true;
                let idx_prop = el
                    .props
                    .iter()
                    .position(|p| {
                        (p.name == "vertex_indices" || p.name == "vertex_index")
                            && matches!(p.kind, PropKind::List { .. })
                    })
                    .ok_or_else(|| invalid("face element has no \"vertex_indices\" list property".into()))?;
                mesh.triangles.reserve(el.count.min(1 << 24));
                for f in 0..el.count {
                    for (k, prop) in el.props.iter().enumerate() {
                        match prop.kind {
                            PropKind::Scalar(ty) => {
                                r.read(ty).map_err(|m| at(r, format!("face {f}: {m}")))?;
                            }
                            PropKind::List { count, item } if k == idx_prop => {
                                let n = r.read(count).map_err(|m| at(r, format!("face {f}: {m}")))?;
                                if !(3.0..=1e6).contains(&n) {
                                    return Err(at(r, format!("face {f} has {n} vertices (need at least 3)")));
                                }
                                corners.clear();
                                for _ in 0..n as usize {
                                    let i = r.read(item).map_err(|m| at(r, format!("face {f}: {m}")))?;
                                    if !(0.0..=u32::MAX as f64).contains(&i) || i.fract() != 0.0 {
                                        return Err(at(r, format!("face {f} has invalid vertex index {i}")));
                                    }
                                    corners.push(i as u32);
                                }
                                for c in 1..corners.len() - 1 {
                                    mesh.triangles.push([corners[0], corners[c], corners[c + 1]]);
                                }
                            }
                            PropKind::List { count, item } => skip_list(r, count, item)
                                .map_err(|m| at(r, format!("face {f} property {}: {m}", prop.name)))?,
                        }
                    }
                }
            }
            // An element without properties holds no data, whatever its count says: do
            // not loop `count` (up to 2⁶⁴) times over nothing.
            _ if el.props.is_empty() => {}
            _ => {
                for e in 0..el.count {
                    for prop in &el.props {
                        match prop.kind {
                            PropKind::Scalar(ty) => {
                                r.read(ty).map_err(|m| at(r, format!("element {} #{e}: {m}", el.name)))?;
                            }
                            PropKind::List { count, item } => skip_list(r, count, item)
                                .map_err(|m| at(r, format!("element {} #{e}: {m}", el.name)))?,
                        }
                    }
                }
            }
        }
    }
    if !seen_vertex {
        return Err(invalid("PLY file has no vertex element".into()));
    }
    mesh.validate().map_err(invalid)?;
    Ok(mesh)
}

fn skip_list<R: ValueReader>(r: &mut R, count: Scalar, item: Scalar) -> Result<(), String> {
    let n = r.read(count)?;
    if !(0.0..=1e9).contains(&n) {
        return Err(format!("invalid list length {n}"));
    }
    for _ in 0..n as usize {
        r.read(item)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data_dir() -> Option<PathBuf> {
        let d = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data"));
        if d.is_dir() {
            Some(d)
        } else {
            println!("skipping: ../shared/data missing");
            None
        }
    }

    fn temp_file(tag: &str, ext: &str, contents: &[u8]) -> PathBuf {
        let p = std::env::temp_dir().join(format!("occlude-mesh-{tag}-{}.{ext}", std::process::id()));
        std::fs::write(&p, contents).expect("write temp file");
        p
    }

    #[test]
    fn bunny_obj_loads() {
        let Some(d) = data_dir() else { return };
        let m = TriMesh::load(&d.join("models/stanford-bunny.obj")).expect("bunny");
        assert_eq!(m.positions.len(), 35_947);
        assert_eq!(m.triangles.len(), 69_451);
        let (lo, hi) = m.bounds();
        assert!(lo.x < -0.09 && hi.x > 0.06 && hi.y > 0.18, "{lo} {hi}");
        let a = m.area();
        assert!(a > 0.05 && a < 0.06, "bunny area {a}");
    }

    #[test]
    fn replica_ply_loads() {
        let Some(d) = data_dir() else { return };
        let m = TriMesh::load(&d.join("replica-office0/office0_mesh.ply")).expect("replica");
        assert_eq!(m.positions.len(), 25_149);
        assert_eq!(m.triangles.len(), 50_000);
        let (lo, hi) = m.bounds();
        let size = hi - lo;
        assert!(size.min_element() > 2.0 && size.max_element() < 15.0, "office extent {size}");
    }

    #[test]
    fn obj_forms_negative_indices_and_polygons() {
        let text = "# quad + tri\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\n\
                    f 1/1/1 2/1/1 3//1 4\nv 0 0 1\nf -1 -4 -3\n";
        let m = TriMesh::from_obj_str(text, Path::new("t.obj")).expect("parse");
        assert_eq!(m.positions.len(), 5);
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3], [4, 1, 2]]);
        assert!((m.area() - (1.0 + 0.5 * 2f64.sqrt())).abs() < 1e-6, "{}", m.area());
    }

    #[test]
    fn obj_errors_name_file_and_line() {
        let cases = [
            ("v 0 0 0\nv 1 0\n", "line 2"),
            ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "line 4"),
            ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "line 4"),
            ("v 0 0 0\nv 1 0 0\nv 0 1 0\n\nf 0 1 2\n", "line 5"),
            ("v 0 0 0\nv x 0 0\n", "line 2"),
            ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -4\n", "line 4"),
        ];
        for (text, want) in cases {
            let p = temp_file("bad", "obj", text.as_bytes());
            let e = TriMesh::load(&p).expect_err(text).to_string();
            let _ = std::fs::remove_file(&p);
            assert!(e.contains(want) && e.contains("occlude-mesh-bad"), "{e}");
        }
        let e = TriMesh::load(Path::new("/nonexistent/mesh.obj")).expect_err("missing").to_string();
        assert!(e.contains("/nonexistent/mesh.obj"), "{e}");
        let e = TriMesh::load(Path::new("mesh.stl")).expect_err("ext").to_string();
        assert!(e.contains("mesh.stl"), "{e}");
    }

    fn cube_ply_ascii() -> String {
        "ply\nformat ascii 1.0\ncomment test\nelement vertex 4\nproperty float x\nproperty uchar red\n\
         property double y\nproperty float z\nelement edge 1\nproperty int a\nproperty list uchar float w\n\
         element face 2\nproperty uchar flags\nproperty list uchar int vertex_indices\nend_header\n\
         0 255 0 0\n1 0 0 0\n1 1 1 0\n0 2 1 0\n7 3 0.5 1 2\n0 3 0 1 2\n1 4 0 1 2 3\n"
            .to_string()
    }

    #[test]
    fn ply_ascii_with_extra_elements() {
        let m = TriMesh::from_ply_bytes(cube_ply_ascii().as_bytes(), Path::new("a.ply")).expect("ascii ply");
        assert_eq!(m.positions.len(), 4);
        assert_eq!(m.positions[2], Vec3::new(1.0, 1.0, 0.0));
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 1, 2], [0, 2, 3]]);
    }

    fn binary_ply(face_index_type: &str, bad_index: bool, truncate: bool) -> Vec<u8> {
        let mut b = format!(
            "ply\r\nformat binary_little_endian 1.0\r\nelement vertex 3\r\nproperty double x\r\n\
             property float y\r\nproperty float z\r\nproperty list ushort short extra\r\n\
             element material 2\r\nproperty int8 k\r\nproperty list uint8 uint16 stuff\r\n\
             element face 1\r\nproperty list uint8 {face_index_type} vertex_index\r\nproperty float q\r\nend_header\r\n"
        )
        .into_bytes();
        for (i, p) in [[0.0f64, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0]].iter().enumerate() {
            b.extend_from_slice(&p[0].to_le_bytes());
            b.extend_from_slice(&(p[1] as f32).to_le_bytes());
            b.extend_from_slice(&(p[2] as f32).to_le_bytes());
            b.extend_from_slice(&(i as u16).to_le_bytes());
            for _ in 0..i {
                b.extend_from_slice(&(-7i16).to_le_bytes());
            }
        }
        for n in [1u8, 0] {
            b.push(9);
            b.push(n);
            for _ in 0..n {
                b.extend_from_slice(&1234u16.to_le_bytes());
            }
        }
        b.push(3);
        for i in [0u32, 1, if bad_index { 3 } else { 2 }] {
            b.extend_from_slice(&i.to_le_bytes());
        }
        b.extend_from_slice(&1.5f32.to_le_bytes());
        if truncate {
            b.truncate(b.len() - 6);
        }
        b
    }

    #[test]
    fn ply_binary_skips_by_type() {
        for ty in ["int", "uint", "int32", "uint32"] {
            let m = TriMesh::from_ply_bytes(&binary_ply(ty, false, false), Path::new("b.ply")).expect(ty);
            assert_eq!(m.positions, vec![Vec3::ZERO, Vec3::new(2.0, 0.0, 0.0), Vec3::new(0.0, 2.0, 0.0)]);
            assert_eq!(m.triangles, vec![[0, 1, 2]]);
            assert!((m.area() - 2.0).abs() < 1e-9);
        }
    }

    #[test]
    fn ply_errors() {
        let e = TriMesh::from_ply_bytes(&binary_ply("int", true, false), Path::new("b.ply")).expect_err("range");
        assert!(e.to_string().contains("b.ply") && e.to_string().contains("vertex 3"), "{e}");
        let e = TriMesh::from_ply_bytes(&binary_ply("int", false, true), Path::new("b.ply")).expect_err("trunc");
        assert!(e.to_string().contains("end of file"), "{e}");
        let bad_ascii = cube_ply_ascii().replace("1 1 1 0\n", "1 1 oops 0\n");
        let e = TriMesh::from_ply_bytes(bad_ascii.as_bytes(), Path::new("a.ply")).expect_err("ascii").to_string();
        assert!(e.contains("a.ply line 18"), "{e}");
        let bad_header = cube_ply_ascii().replace("property double y", "property quad y");
        let e = TriMesh::from_ply_bytes(bad_header.as_bytes(), Path::new("a.ply")).expect_err("hdr").to_string();
        assert!(e.contains("a.ply line 7"), "{e}");
        let e = TriMesh::from_ply_bytes(b"ply\nformat ascii 1.0\n", Path::new("a.ply")).expect_err("no end");
        assert!(e.to_string().contains("end_header"), "{e}");
        let e = TriMesh::from_ply_bytes(b"hello", Path::new("a.ply")).expect_err("magic");
        assert!(e.to_string().contains("not a PLY"), "{e}");
    }

    #[test]
    fn sampling_is_uniform_and_deterministic() {
        // Two unit-area squares at different sizes: a 1x1 and a 2x2 (4x the area).
        let m = TriMesh {
            positions: vec![
                Vec3::new(0.0, 0.0, 0.0),
                Vec3::new(1.0, 0.0, 0.0),
                Vec3::new(1.0, 1.0, 0.0),
                Vec3::new(0.0, 1.0, 0.0),
                Vec3::new(10.0, 0.0, 5.0),
                Vec3::new(12.0, 0.0, 5.0),
                Vec3::new(12.0, 2.0, 5.0),
                Vec3::new(10.0, 2.0, 5.0),
                Vec3::new(20.0, 0.0, 0.0), // degenerate triangle below
            ],
            triangles: vec![[0, 1, 2], [0, 2, 3], [8, 8, 8], [4, 5, 6], [4, 6, 7]],
        };
        let s = m.sample_surface(20_000, 7);
        assert_eq!(s, m.sample_surface(20_000, 7));
        assert_ne!(s, m.sample_surface(20_000, 8));
        let big = s.iter().filter(|(p, _)| p.z > 1.0).count() as f64 / s.len() as f64;
        assert!((big - 0.8).abs() < 0.02, "fraction on the big square {big}");
        assert!(s.iter().all(|(_, n)| (*n - Vec3::Z).length() < 1e-6));
        let small: Vec<_> = s.iter().filter(|(p, _)| p.z < 1.0).collect();
        assert!(small.iter().all(|(p, _)| p.x >= 0.0 && p.x <= 1.0 && p.y >= 0.0 && p.y <= 1.0));
        let left = small.iter().filter(|(p, _)| p.x < 0.5).count() as f64 / small.len() as f64;
        assert!((left - 0.5).abs() < 0.03, "{left}");
        assert!(TriMesh::default().sample_surface(10, 1).is_empty());
    }
}
