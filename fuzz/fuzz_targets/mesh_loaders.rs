//! The CAD mesh loaders (`zerobp_cad::load::load_mesh_bytes`: binary and
//! ASCII STL, ASCII and binary PLY, OBJ) on arbitrary bytes under each file
//! extension, in each unit.
//!
//! Input: one selector byte (extension, units), then the file's bytes.
//!
//! Invariants: no panic; an error names the file; a loaded mesh passes the
//! `TriMesh` validation again (finite vertices, indices in range, positive
//! area) and the size limits it was loaded under.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use zerobp_cad::load::{Units, load_mesh_bytes};
use zerobp_core::geometry::mesh::{SizeLimits, TriMesh};

const EXTENSIONS: [&str; 6] = ["stl", "ply", "obj", "STL", "mesh", ""];
const UNITS: [Units; 4] = [Units::Millimetres, Units::Centimetres, Units::Metres, Units::Inches];

fuzz_target!(|data: &[u8]| {
    let Some((&sel, bytes)) = data.split_first() else { return };
    let ext = EXTENSIONS[(sel & 7) as usize % EXTENSIONS.len()];
    let units = UNITS[((sel >> 3) & 3) as usize];
    let name = if ext.is_empty() { "fuzz".to_string() } else { format!("fuzz.{ext}") };
    let path = Path::new(&name);
    // The loader's default limits, and none at all (every finite size).
    let wide = SizeLimits { min_m: 0.0, max_m: f64::MAX };
    for limits in [SizeLimits::default(), wide] {
        match load_mesh_bytes(path, bytes, units, limits) {
            Ok(m) => {
                let mesh = &m.mesh;
                let again = TriMesh::try_new(mesh.vertices().to_vec(), mesh.triangles().to_vec());
                assert!(again.is_ok(), "loaded mesh fails validation: {:?}", again.err());
                let area = mesh.area();
                assert!(area.is_finite() && area > 0.0, "loaded mesh has area {area}");
                assert!(mesh.check_size(limits).is_ok(), "loaded mesh breaks its limits {limits:?}");
                assert_eq!(m.units, units);
                assert_eq!(m.source_sha256.len(), 64);
            }
            Err(e) => {
                let msg = e.to_string();
                assert!(msg.contains(&name), "error does not name the file: {msg}");
            }
        }
    }
});
