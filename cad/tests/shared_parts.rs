//! The loaders, measures and symmetry detection on the real industrial parts
//! in `../shared/data/parts/` (the development set), and on malformed
//! variants of them written by the tests.

use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use zerobp_cad::load::{MeshFormat, Units, load_mesh, load_mesh_bytes};
use zerobp_core::geometry::mesh::{SizeLimits, TriMesh};
use zerobp_core::geometry::symmetry::{SymmetryParams, detect_symmetries};

fn parts_dir() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/parts");
    assert!(
        dir.join("itodd").is_dir(),
        "the shared development parts are missing at {} — the tests expect the shared/ folder beside the repository",
        dir.display()
    );
    dir
}

fn part(name: &str) -> PathBuf {
    parts_dir().join(name)
}

fn all_parts() -> Vec<PathBuf> {
    let mut v = Vec::new();
    for sub in ["itodd", "sileane"] {
        let mut files: Vec<PathBuf> =
            std::fs::read_dir(parts_dir().join(sub)).expect("read parts dir").flatten().map(|e| e.path()).collect();
        files.sort();
        v.extend(files);
    }
    v
}

fn size_mm(m: &TriMesh) -> Vector3<f64> {
    m.aabb().size() * 1000.0
}

#[test]
fn every_shared_part_loads_with_plausible_geometry() {
    let parts = all_parts();
    assert_eq!(parts.len(), 15);
    for p in parts {
        let m = load_mesh(&p, Units::Millimetres).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(m.format, MeshFormat::StlBinary, "{}", p.display());
        // ITODD obj_18 is exported inside out; the loader flips it.
        assert!(m.mesh.signed_volume() > 0.0, "{} is wound inward", p.display());
        let d = m.mesh.diameter();
        // The README: bounding boxes from 15×20×50 mm to 118×179×69 mm.
        assert!((0.05..0.2).contains(&d), "{}: diameter {d}", p.display());
        assert!(d >= m.mesh.aabb().size().max());
        assert!(d <= m.mesh.aabb().size().norm() + 1e-12);
    }
}

#[test]
fn bounding_boxes_match_the_data_readme() {
    let check = |name: &str, expect: [f64; 3]| {
        let m = load_mesh(&part(name), Units::Millimetres).expect("loads").mesh;
        let mut got = [size_mm(&m).x, size_mm(&m).y, size_mm(&m).z];
        let mut want = expect;
        got.sort_by(f64::total_cmp);
        want.sort_by(f64::total_cmp);
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1.0, "{name}: {got:?} vs {want:?}");
        }
    };
    check("itodd/obj_10.stl", [15.0, 20.0, 50.0]);
    check("itodd/obj_16.stl", [118.0, 179.0, 69.0]);
    check("sileane/gear.stl", [114.0, 114.0, 61.0]);
}

#[test]
fn diameter_is_exact_on_real_parts() {
    for name in ["itodd/obj_10.stl", "itodd/obj_02.stl", "itodd/obj_27.stl"] {
        let m = load_mesh(&part(name), Units::Millimetres).expect("loads").mesh;
        let v = m.vertices();
        let mut brute = 0.0f64;
        for i in 0..v.len() {
            for j in i + 1..v.len() {
                brute = brute.max((v[i] - v[j]).norm_squared());
            }
        }
        assert_eq!(m.diameter(), brute.sqrt(), "{name}");
    }
}

/// Writes `m` (metres) as millimetre text in several formats.
fn ascii_stl(m: &TriMesh) -> String {
    let mut s = String::from("solid part\n");
    for t in m.triangles() {
        s += " facet normal 0 0 0\n  outer loop\n";
        for &i in t {
            let v = m.vertices()[i as usize] * 1000.0;
            s += &format!("   vertex {:e} {:e} {:e}\n", v.x as f32, v.y as f32, v.z as f32);
        }
        s += "  endloop\n endfacet\n";
    }
    s + "endsolid part\n"
}

fn binary_ply_bop_style(m: &TriMesh) -> Vec<u8> {
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment BOP-style model\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\nproperty float ny\nproperty float nz\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
        m.vertices().len(),
        m.triangles().len()
    );
    let mut b = header.into_bytes();
    for v in m.vertices() {
        for c in [v.x * 1000.0, v.y * 1000.0, v.z * 1000.0, 0.0, 0.0, 1.0] {
            b.extend((c as f32).to_le_bytes());
        }
    }
    for t in m.triangles() {
        b.push(3);
        for &i in t {
            b.extend((i as i32).to_le_bytes());
        }
    }
    b
}

fn obj_text(m: &TriMesh) -> String {
    let mut s = String::new();
    for v in m.vertices() {
        let v = v * 1000.0;
        s += &format!("v {} {} {}\n", v.x as f32, v.y as f32, v.z as f32);
    }
    for t in m.triangles() {
        s += &format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1);
    }
    s
}

#[test]
fn the_same_part_in_every_format_is_the_same_mesh() {
    let reference = load_mesh(&part("itodd/obj_27.stl"), Units::Millimetres).expect("loads").mesh;
    let lim = SizeLimits::default();
    let variants = [
        ("obj_27.stl", ascii_stl(&reference).into_bytes(), MeshFormat::StlAscii),
        ("obj_27.ply", binary_ply_bop_style(&reference), MeshFormat::Ply),
        ("obj_27.obj", obj_text(&reference).into_bytes(), MeshFormat::Obj),
    ];
    for (name, bytes, format) in variants {
        let m = load_mesh_bytes(Path::new(name), &bytes, Units::Millimetres, lim).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(m.format, format);
        assert_eq!(m.mesh.triangles().len(), reference.triangles().len(), "{name}");
        assert!((m.mesh.area() - reference.area()).abs() < 1e-6 * reference.area(), "{name}");
        assert!((m.mesh.diameter() - reference.diameter()).abs() < 1e-6, "{name}");
    }
}

#[test]
fn malformed_real_parts_are_named_and_explained() {
    let path = part("itodd/obj_01.stl");
    let bytes = std::fs::read(&path).expect("read");
    let lim = SizeLimits::default();
    let truncated = load_mesh_bytes(Path::new("obj_01_cut.stl"), &bytes[..bytes.len() / 2], Units::Millimetres, lim)
        .expect_err("truncated");
    assert!(
        truncated.to_string().contains("obj_01_cut.stl") && truncated.to_string().contains("truncated"),
        "{truncated}"
    );
    let metres = load_mesh(&path, Units::Metres).expect_err("64 m part");
    assert!(metres.to_string().contains("obj_01.stl") && metres.to_string().contains("--units"), "{metres}");
    let missing = load_mesh(&part("itodd/obj_99.stl"), Units::Millimetres).expect_err("missing");
    assert!(missing.to_string().contains("obj_99.stl"), "{missing}");
}

/// Measured on the development parts and checked against renders of each:
/// the gear is 2-fold (its bore has two keyways; the helical teeth alone
/// would allow more), the five-spoke wheel obj_08 is 5-fold, and every other
/// part has a feature (keyway, hole pattern, thread) that breaks symmetry at
/// the default 1 % tolerance.
#[test]
fn symmetries_of_the_development_parts() {
    let params = SymmetryParams::default();
    for p in all_parts() {
        let m = load_mesh(&p, Units::Millimetres).expect("loads").mesh;
        let s = detect_symmetries(&m, &params);
        let name = p.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_owned();
        assert!(s.continuous.is_empty(), "{name}: {}", s.summary());
        let expected = match name.as_str() {
            "gear" => 1,
            "obj_08" => 4,
            _ => 0,
        };
        assert_eq!(s.discrete.len(), expected, "{name}: {}", s.summary());
        // All elements share one axis through the centroid and form C_n.
        let n = s.discrete.len() + 1;
        for g in &s.discrete {
            let k = g.rotation.angle() / (std::f64::consts::TAU / n as f64);
            assert!((k - k.round()).abs() < 1e-6, "{name}: angle {}", g.rotation.angle());
            let c = m.surface_centroid();
            assert!((g * c - c).norm() < 1e-9);
        }
    }
}

#[test]
fn a_thread_is_round_at_a_looser_tolerance() {
    // obj_23's thread (1.7 mm deep, 3 % of its diameter) makes it helical,
    // not round, at 1 %; a user who wants it treated as a body of revolution
    // raises the tolerance.
    let m = load_mesh(&part("itodd/obj_23.stl"), Units::Millimetres).expect("loads").mesh;
    let loose = SymmetryParams { tolerance_frac: 0.04, ..SymmetryParams::default() };
    let s = detect_symmetries(&m, &loose);
    assert!(!s.is_asymmetric(), "{}", s.summary());
}
