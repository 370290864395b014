//! Reading CAD meshes from STL (binary and ASCII), PLY (ASCII and binary,
//! BOP models included) and OBJ files into a validated [`TriMesh`] in metres.
//!
//! Every failure names the file and says what to do: a field engineer adding
//! a part at the cell has only the error message to go on.

use std::io::{BufReader, Cursor};
use std::path::{Path, PathBuf};

use nalgebra::Point3;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use thiserror::Error;
use zerobp_core::geometry::mesh::{MeshError, SizeLimits, TriMesh};

/// The length unit a mesh file is written in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
pub enum Units {
    #[default]
    Millimetres,
    Centimetres,
    Metres,
    Inches,
}

impl Units {
    /// Metres per file unit.
    pub fn to_metres(self) -> f64 {
        match self {
            Units::Millimetres => 0.001,
            Units::Centimetres => 0.01,
            Units::Metres => 1.0,
            Units::Inches => 0.0254,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Units::Millimetres => "mm",
            Units::Centimetres => "cm",
            Units::Metres => "m",
            Units::Inches => "in",
        }
    }
}

impl std::str::FromStr for Units {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "mm" | "millimetre" | "millimetres" | "millimeter" | "millimeters" => Ok(Units::Millimetres),
            "cm" | "centimetre" | "centimetres" | "centimeter" | "centimeters" => Ok(Units::Centimetres),
            "m" | "metre" | "metres" | "meter" | "meters" => Ok(Units::Metres),
            "in" | "inch" | "inches" => Ok(Units::Inches),
            other => Err(format!("unknown unit '{other}': use mm, cm, m or in")),
        }
    }
}

impl std::fmt::Display for Units {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The file formats understood.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum MeshFormat {
    StlBinary,
    StlAscii,
    Ply,
    Obj,
}

impl std::fmt::Display for MeshFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            MeshFormat::StlBinary => "binary STL",
            MeshFormat::StlAscii => "ASCII STL",
            MeshFormat::Ply => "PLY",
            MeshFormat::Obj => "OBJ",
        })
    }
}

/// Why a mesh file could not be used.
#[derive(Debug, Error)]
pub enum LoadError {
    /// The file could not be read at all.
    #[error("cannot read mesh file {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    /// Neither the extension nor the content looks like a supported mesh.
    #[error("{path} is not a mesh file zerobp can read ({detail}); export the part as STL, PLY or OBJ")]
    NotAMesh { path: PathBuf, detail: String },
    /// The file looks like a mesh but is malformed.
    #[error("{path} is a malformed {format} file: {detail}; re-export it from the CAD tool")]
    Malformed { path: PathBuf, format: MeshFormat, detail: String },
    /// The file parsed but the geometry is unusable.
    #[error("{path} ({format}, read as {units}): {source}")]
    Geometry { path: PathBuf, format: MeshFormat, units: Units, source: MeshError },
}

/// A mesh read from a file, converted to metres.
#[derive(Debug, Clone)]
pub struct LoadedMesh {
    pub mesh: TriMesh,
    pub format: MeshFormat,
    pub units: Units,
    /// SHA-256 of the file's bytes, lower-case hex.
    pub source_sha256: String,
}

/// SHA-256 of `bytes` as lower-case hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    let digest = Sha256::digest(bytes);
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// Reads, parses, converts to metres and validates a mesh file, including
/// the plausible-size check.
pub fn load_mesh(path: &Path, units: Units) -> Result<LoadedMesh, LoadError> {
    let bytes = std::fs::read(path).map_err(|source| LoadError::Io { path: path.to_owned(), source })?;
    load_mesh_bytes(path, &bytes, units, SizeLimits::default())
}

/// [`load_mesh`] on bytes already in memory; `path` is only used to pick the
/// format by extension and in messages.
pub fn load_mesh_bytes(path: &Path, bytes: &[u8], units: Units, limits: SizeLimits) -> Result<LoadedMesh, LoadError> {
    let format = detect_format(path, bytes)?;
    let malformed = |detail: String| LoadError::Malformed { path: path.to_owned(), format, detail };
    let (vertices, triangles) = match format {
        MeshFormat::StlBinary | MeshFormat::StlAscii => parse_stl(bytes, format).map_err(malformed)?,
        MeshFormat::Ply => parse_ply(bytes).map_err(malformed)?,
        MeshFormat::Obj => parse_obj(bytes).map_err(malformed)?,
    };
    let scale = units.to_metres();
    let vertices = vertices.into_iter().map(|v| v * scale).collect();
    let geometry = |source| LoadError::Geometry { path: path.to_owned(), format, units, source };
    let mesh = TriMesh::try_new(vertices, triangles).map_err(geometry)?.oriented_outward();
    mesh.check_size(limits).map_err(geometry)?;
    Ok(LoadedMesh { mesh, format, units, source_sha256: sha256_hex(bytes) })
}

fn binary_stl_len(bytes: &[u8]) -> Option<usize> {
    let count = u32::from_le_bytes(bytes.get(80..84)?.try_into().ok()?) as usize;
    84usize.checked_add(count.checked_mul(50)?)
}

/// Picks the format from the extension, confirmed (or, without a known
/// extension, decided) by the content.
pub fn detect_format(path: &Path, bytes: &[u8]) -> Result<MeshFormat, LoadError> {
    let not_a_mesh = |detail: &str| LoadError::NotAMesh { path: path.to_owned(), detail: detail.to_owned() };
    if bytes.is_empty() {
        return Err(not_a_mesh("the file is empty"));
    }
    let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    let head = &bytes[..bytes.len().min(512)];
    let looks_ascii_stl = head.starts_with(b"solid") && bytes.windows(5).take(4096).any(|w| w == b"facet");
    let is_binary_stl = binary_stl_len(bytes).is_some_and(|n| bytes.len() >= n && bytes.len() - n < 1024);
    let stl = || {
        if is_binary_stl {
            Ok(MeshFormat::StlBinary)
        } else if looks_ascii_stl {
            Ok(MeshFormat::StlAscii)
        } else if head.starts_with(b"solid") {
            Err(LoadError::Malformed {
                path: path.to_owned(),
                format: MeshFormat::StlAscii,
                detail: "starts with 'solid' but has no facets".into(),
            })
        } else {
            let expected = binary_stl_len(bytes).unwrap_or(84);
            Err(LoadError::Malformed {
                path: path.to_owned(),
                format: MeshFormat::StlBinary,
                detail: format!(
                    "{} bytes, but its triangle count needs {expected} (truncated or not an STL)",
                    bytes.len()
                ),
            })
        }
    };
    match ext.as_deref() {
        Some("stl") => stl(),
        Some("ply") => {
            if head.starts_with(b"ply") {
                Ok(MeshFormat::Ply)
            } else {
                Err(not_a_mesh("a .ply file must start with 'ply'"))
            }
        }
        Some("obj") => Ok(MeshFormat::Obj),
        _ => {
            if head.starts_with(b"ply") {
                Ok(MeshFormat::Ply)
            } else if looks_ascii_stl || is_binary_stl {
                stl()
            } else if std::str::from_utf8(head).is_ok_and(|t| t.lines().any(|l| l.starts_with("v "))) {
                Ok(MeshFormat::Obj)
            } else {
                Err(not_a_mesh("unknown extension and no STL, PLY or OBJ signature"))
            }
        }
    }
}

type Parsed = (Vec<Point3<f64>>, Vec<[u32; 3]>);

fn parse_stl(bytes: &[u8], format: MeshFormat) -> Result<Parsed, String> {
    // stl_io probes "solid " to choose ASCII; some exporters start binary
    // headers with "solid" too, so hide it once the size proved binary.
    let mut owned;
    let data = if format == MeshFormat::StlBinary && bytes.starts_with(b"solid") {
        owned = bytes.to_vec();
        owned[..5].copy_from_slice(b"SOLID");
        &owned[..]
    } else {
        bytes
    };
    let mesh = stl_io::read_stl(&mut Cursor::new(data)).map_err(|e| e.to_string())?;
    let vertices = mesh.vertices.iter().map(|v| Point3::new(v[0] as f64, v[1] as f64, v[2] as f64)).collect();
    let triangles = mesh.faces.iter().map(|f| f.vertices.map(|i| i as u32)).collect();
    Ok((vertices, triangles))
}

fn parse_ply(bytes: &[u8]) -> Result<Parsed, String> {
    use ply_rs_bw::parser::Parser;
    use ply_rs_bw::ply::{DefaultElement, Property};
    let parser = Parser::<DefaultElement>::new();
    let ply = parser.read_ply(&mut BufReader::new(Cursor::new(bytes))).map_err(|e| format!("PLY parse error: {e}"))?;
    let scalar = |p: &Property| -> Option<f64> {
        Some(match *p {
            Property::Char(v) => v as f64,
            Property::UChar(v) => v as f64,
            Property::Short(v) => v as f64,
            Property::UShort(v) => v as f64,
            Property::Int(v) => v as f64,
            Property::UInt(v) => v as f64,
            Property::Float(v) => v as f64,
            Property::Double(v) => v,
            _ => return None,
        })
    };
    let list = |p: &Property| -> Option<Vec<i64>> {
        Some(match p {
            Property::ListChar(v) => v.iter().map(|&x| x as i64).collect(),
            Property::ListUChar(v) => v.iter().map(|&x| x as i64).collect(),
            Property::ListShort(v) => v.iter().map(|&x| x as i64).collect(),
            Property::ListUShort(v) => v.iter().map(|&x| x as i64).collect(),
            Property::ListInt(v) => v.iter().map(|&x| x as i64).collect(),
            Property::ListUInt(v) => v.iter().map(|&x| x as i64).collect(),
            _ => return None,
        })
    };
    let vertex_elements = ply.payload.get("vertex").ok_or("no 'vertex' element")?;
    let mut vertices = Vec::with_capacity(vertex_elements.len());
    for (i, v) in vertex_elements.iter().enumerate() {
        let coord = |k: &str| v.get(k).and_then(scalar).ok_or_else(|| format!("vertex {i} has no numeric '{k}'"));
        vertices.push(Point3::new(coord("x")?, coord("y")?, coord("z")?));
    }
    let faces = ply.payload.get("face").ok_or("no 'face' element (a point cloud, not a mesh)")?;
    let mut triangles = Vec::with_capacity(faces.len());
    for (i, f) in faces.iter().enumerate() {
        let idx = f
            .get("vertex_indices")
            .or_else(|| f.get("vertex_index"))
            .and_then(list)
            .ok_or_else(|| format!("face {i} has no 'vertex_indices' list"))?;
        if idx.len() < 3 {
            return Err(format!("face {i} has {} vertices", idx.len()));
        }
        let idx: Vec<u32> = idx
            .iter()
            .map(|&k| u32::try_from(k).map_err(|_| format!("face {i} has vertex index {k}")))
            .collect::<Result<_, _>>()?;
        // Fan triangulation of polygons (convex faces, as CAD exports write).
        for k in 1..idx.len() - 1 {
            triangles.push([idx[0], idx[k], idx[k + 1]]);
        }
    }
    Ok((vertices, triangles))
}

fn parse_obj(bytes: &[u8]) -> Result<Parsed, String> {
    // Texture coordinates and normals are not used. tobj 4.0.5 checks a
    // face's vt/vn index with an unchecked `vt * 2 + 1` (`vn * 3 + 2`), an
    // overflow panic for a huge or too negative index, and skips them when
    // the file has none: so drop those lines (split as tobj's `lines()`).
    let geometry: Vec<u8> = bytes
        .split_inclusive(|&b| b == b'\n')
        .filter(|line| {
            !std::str::from_utf8(line).is_ok_and(|l| matches!(l.split_whitespace().next(), Some("vt" | "vn")))
        })
        .flatten()
        .copied()
        .collect();
    let options = tobj::LoadOptions { triangulate: true, single_index: true, ..Default::default() };
    // Materials are irrelevant for geometry; never touch other files.
    let (models, _) = tobj::load_obj_buf(&mut BufReader::new(Cursor::new(geometry)), &options, |_| {
        Ok((Vec::new(), Default::default()))
    })
    .map_err(|e| format!("OBJ parse error: {e}"))?;
    let mut vertices = Vec::new();
    let mut triangles = Vec::new();
    for m in models {
        let offset = vertices.len() as u32;
        vertices.extend(m.mesh.positions.chunks_exact(3).map(|c| Point3::new(c[0] as f64, c[1] as f64, c[2] as f64)));
        triangles.extend(m.mesh.indices.chunks_exact(3).map(|c| [c[0] + offset, c[1] + offset, c[2] + offset]));
    }
    Ok((vertices, triangles))
}

/// An ASCII PLY point cloud of `points` (x, y, z as float properties of
/// the `vertex` element), written by the same PLY crate the loader reads
/// with; e.g. the segments `zerobp estimate --export-segments` hands to
/// peer methods.
pub fn point_cloud_ply(points: &[[f32; 3]]) -> std::io::Result<Vec<u8>> {
    use ply_rs_bw::ply::{
        Addable, DefaultElement, ElementDef, Encoding, Ply, Property, PropertyDef, PropertyType, ScalarType,
    };
    let mut ply = Ply::<DefaultElement>::new();
    ply.header.encoding = Encoding::Ascii;
    let mut vertex = ElementDef::new("vertex".to_string());
    for axis in ["x", "y", "z"] {
        vertex.properties.add(PropertyDef::new(axis.to_string(), PropertyType::Scalar(ScalarType::Float)));
    }
    ply.header.elements.add(vertex);
    let rows = points
        .iter()
        .map(|p| {
            let mut e = DefaultElement::new();
            for (axis, v) in ["x", "y", "z"].into_iter().zip(p) {
                e.insert(axis.to_string(), Property::Float(*v));
            }
            e
        })
        .collect();
    ply.payload.insert("vertex".to_string(), rows);
    let mut out = Vec::new();
    ply_rs_bw::writer::Writer::new().write_ply(&mut out, &mut ply)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube_obj() -> String {
        let mut s = String::from("# cube 10 mm\n");
        for z in [0, 10] {
            for (x, y) in [(0, 0), (10, 0), (10, 10), (0, 10)] {
                s += &format!("v {x} {y} {z}\n");
            }
        }
        for f in ["1 3 2", "1 4 3", "5 6 7", "5 7 8", "1 2 6 5", "2 3 7 6", "3 4 8 7", "4 1 5 8"] {
            s += &format!("f {f}\n");
        }
        s
    }

    fn binary_stl(tris: &[[[f32; 3]; 3]], header: &[u8]) -> Vec<u8> {
        let mut b = vec![0u8; 80];
        b[..header.len()].copy_from_slice(header);
        b.extend((tris.len() as u32).to_le_bytes());
        for t in tris {
            b.extend([0u8; 12]);
            for v in t {
                for c in v {
                    b.extend(c.to_le_bytes());
                }
            }
            b.extend([0u8; 2]);
        }
        b
    }

    const TRI: [[f32; 3]; 3] = [[0.0, 0.0, 0.0], [20.0, 0.0, 0.0], [0.0, 20.0, 0.0]];

    #[test]
    fn obj_quads_are_triangulated() {
        let m = load_mesh_bytes(Path::new("c.obj"), cube_obj().as_bytes(), Units::Millimetres, SizeLimits::default())
            .expect("loads");
        assert_eq!(m.format, MeshFormat::Obj);
        assert_eq!(m.mesh.triangles().len(), 12);
        assert!((m.mesh.aabb().size().max() - 0.01).abs() < 1e-12);
    }

    #[test]
    fn binary_stl_with_solid_header() {
        let b = binary_stl(&[TRI], b"solid but binary");
        let m = load_mesh_bytes(Path::new("x.stl"), &b, Units::Millimetres, SizeLimits::default()).expect("loads");
        assert_eq!(m.format, MeshFormat::StlBinary);
        assert_eq!(m.mesh.triangles().len(), 1);
    }

    #[test]
    fn ascii_stl_and_units() {
        let s = "solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 3 0 0\nvertex 0 3 0\nendloop\nendfacet\nendsolid t\n";
        let m = load_mesh_bytes(Path::new("t.stl"), s.as_bytes(), Units::Centimetres, SizeLimits::default())
            .expect("loads");
        assert_eq!(m.format, MeshFormat::StlAscii);
        assert!((m.mesh.aabb().size().max() - 0.03).abs() < 1e-12);
        // The same numbers read as metres are a 3 m part: questioned.
        let e = load_mesh_bytes(Path::new("t.stl"), s.as_bytes(), Units::Metres, SizeLimits::default())
            .expect_err("too big");
        assert!(e.to_string().contains("--units"), "{e}");
    }

    #[test]
    fn ply_ascii_polygons() {
        let s = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n10 0 0\n10 10 0\n0 10 0\n4 0 1 2 3\n";
        let m = load_mesh_bytes(Path::new("q.ply"), s.as_bytes(), Units::Millimetres, SizeLimits::default())
            .expect("loads");
        assert_eq!(m.mesh.triangles().len(), 2);
        assert!((m.mesh.area() - 1e-4).abs() < 1e-12);
    }

    #[test]
    fn malformed_inputs_name_the_problem() {
        let lim = SizeLimits::default();
        let check = |name: &str, bytes: &[u8], needle: &str| {
            let e = load_mesh_bytes(Path::new(name), bytes, Units::Millimetres, lim).expect_err(name);
            let msg = e.to_string();
            assert!(msg.contains(name), "{msg}");
            assert!(msg.contains(needle), "{name}: '{msg}' lacks '{needle}'");
        };
        check("empty.stl", b"", "empty");
        check("noise.stl", &[7u8; 300], "truncated");
        let mut truncated = binary_stl(&[TRI, TRI], b"");
        truncated.truncate(120);
        check("short.stl", &truncated, "truncated");
        check("nofacets.stl", b"solid x\nendsolid x\n", "no facets");
        check("photo.png", b"\x89PNG\r\n\x1a\n....", "not a mesh");
        check("bad.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nend_header\n", "PLY");
        check("cloud.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n", "no 'face'");
        check("noface.obj", b"v 0 0 0\nv 1 0 0\n", "empty");
        check("nan.obj", b"v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", "not finite");
        check("flat.obj", b"v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", "zero area");
        check("index.obj", b"v 0 0 0\nv 10 0 0\nv 0 10 0\nf 1 2 9\n", "OBJ");
        let zero = binary_stl(&[[[0.0; 3], [0.0; 3], [0.0; 3]]], b"");
        check("zero.stl", &zero, "zero area");
        let tiny = binary_stl(&[[[0.0; 3], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0]]], b"");
        check("tiny.stl", &tiny, "--units");
    }

    /// fuzz/mesh_loaders (with size limits wide open): finite double
    /// coordinates near 1e300 overflowed the triangle area to inf (or NaN,
    /// which `area <= 0` let through), and the mesh was accepted.
    #[test]
    fn fuzz_ply_huge_coordinates_are_rejected() {
        let wide = SizeLimits { min_m: 0.0, max_m: f64::MAX };
        let header = "ply\nformat ascii 1.0\nelement vertex 3\nproperty double x\nproperty double y\nproperty double z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n";
        for (name, verts) in
            [("inf.ply", "0 0 0\n1e300 0 0\n0 1e300 0\n"), ("nan.ply", "0 0 0\n1e300 1e300 0\n1e300 1e300 1\n")]
        {
            let text = format!("{header}{verts}3 0 1 2\n");
            let e = load_mesh_bytes(Path::new(name), text.as_bytes(), Units::Metres, wide).expect_err(name);
            assert!(matches!(e, LoadError::Geometry { source: MeshError::NonFiniteArea { .. }, .. }), "{name}: {e}");
            assert!(e.to_string().contains(name), "{e}");
        }
    }

    /// fuzz/mesh_loaders: a face's texture-coordinate index of -10 (with one
    /// `vt`) made tobj compute `vt * 2 + 1` on a wrapped usize: an overflow
    /// panic. Texture coordinates and normals are now dropped before parsing.
    #[test]
    fn fuzz_obj_negative_texcoord_index_does_not_panic() {
        let lim = SizeLimits::default();
        let e =
            load_mesh_bytes(Path::new("vt.obj"), b"v 0 0 2\nvt 9 1\nf 1/-10", Units::Inches, lim).expect_err("no mesh");
        assert!(e.to_string().contains("vt.obj"), "{e}");
        let e = load_mesh_bytes(Path::new("vn.obj"), b"v 0 0 2\nvn 0 0 1\nf 1//-10", Units::Inches, lim)
            .expect_err("no mesh");
        assert!(e.to_string().contains("vn.obj"), "{e}");
        // Texture coordinates and normals, with indices, still load.
        let obj = "v 0 0 0\nv 10 0 0\nv 0 10 0\nvt 0 0\nvt 1 0\r\n  vt 0 1\nvn 0 0 1\nf 1/1/1 2/2/1 3/3/1\nf 1/-3/-1 2/-2/-1 3/-1/-1\n";
        let m = load_mesh_bytes(Path::new("t.obj"), obj.as_bytes(), Units::Millimetres, lim).expect("loads");
        assert_eq!(m.mesh.triangles().len(), 2);
    }

    #[test]
    fn units_parse() {
        assert_eq!("MM".parse::<Units>(), Ok(Units::Millimetres));
        assert_eq!("inch".parse::<Units>(), Ok(Units::Inches));
        assert!("furlong".parse::<Units>().is_err());
    }

    #[test]
    fn point_clouds_are_written_as_ascii_ply() {
        let pts = [[1.5f32, -2.0, 300.25], [0.0, 4.0, 5.0], [7.0, 8.0, 9.0]];
        let bytes = point_cloud_ply(&pts).expect("encode");
        let text = String::from_utf8(bytes).expect("ascii");
        assert!(text.starts_with("ply\nformat ascii 1.0") && text.contains("element vertex 3"), "{text}");
        assert!(text.contains("300.25"), "{text}");
    }
}
