//! The prepared-model store: CAD preprocessing done once, cached as a
//! versioned, checksummed artifact, and never used when it no longer matches
//! its source.
//!
//! Design decision: an artifact is *derived data* keyed by what it was
//! derived from — the SHA-256 of the mesh file's bytes and a hash of every
//! preprocessing parameter (units included) and of the format version. A
//! load that finds any of them different, or a checksum that fails, rebuilds
//! from the source and says why; it never silently serves a stale model.
//! Writes go to a temporary file that is fsynced and renamed over the old
//! artifact, so a crash leaves the old or the new artifact, never a mix.
//!
//! File layout (little-endian):
//! `"ZBPMODEL"` · u32 format version · u32 header length · header (postcard)
//! · u32 CRC-32 of the header · u64 body length · body (postcard) · u32
//! CRC-32 of the body. The header has its own checksum so that a damaged body
//! can still be rebuilt from the source path the header names.

use std::io::Write;
use std::path::{Path, PathBuf};

use nalgebra::Point3;
use serde::{Deserialize, Serialize};
use thiserror::Error;
use zerobp_core::geometry::mesh::{Aabb, SurfaceSamples, TriMesh};
use zerobp_core::geometry::symmetry::{Symmetries, SymmetryParams, detect_symmetries};
use zerobp_core::geometry::twins::{TWIN_BLOCK, TWIN_ROW, TwinSearch, near_symmetries, twins_to_rows};
use zerobp_core::registration::pyramid::{Pyramid, PyramidError, PyramidParams, build_pyramid};

use crate::load::{LoadError, Units, load_mesh_bytes, sha256_hex};

/// Version of the artifact layout and of the meaning of its fields. Bump it
/// whenever either changes: older artifacts are then rebuilt. (2: meshes
/// wound inside out are flipped outward on load.)
pub const FORMAT_VERSION: u32 = 2;
const MAGIC: &[u8; 8] = b"ZBPMODEL";
/// File extension of artifacts in a store directory.
pub const EXTENSION: &str = "zbpm";

/// Every parameter of CAD preprocessing; its hash is part of the cache key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrepareParams {
    /// Area-weighted surface samples kept in the artifact.
    pub surface_samples: usize,
    pub seed: u64,
    pub symmetry: SymmetryParams,
    pub pyramid: PyramidParams,
}

impl Default for PrepareParams {
    fn default() -> Self {
        Self {
            surface_samples: 20_000,
            seed: 0x7a65_726f_6270, // "zerobp"
            symmetry: SymmetryParams::default(),
            pyramid: PyramidParams::default(),
        }
    }
}

/// Hash of the parameters, the source units and the format version (16 hex).
pub fn params_hash(params: &PrepareParams, units: Units) -> String {
    let mut bytes = FORMAT_VERSION.to_le_bytes().to_vec();
    // Serialising plain data into a Vec cannot fail.
    bytes.extend(postcard::to_allocvec(&(params, units)).unwrap_or_default());
    sha256_hex(&bytes)[..16].to_owned()
}

/// The descriptor blocks cached with a model are plain data of the core
/// (`zerobp_core::registration::pac::DescriptorBlock`), so backends need not depend on
/// the store.
pub use zerobp_core::registration::pac::DescriptorBlock;

/// What an artifact was made from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArtifactHeader {
    pub format_version: u32,
    pub name: String,
    /// Absolute path of the mesh file at preparation time.
    pub source_path: PathBuf,
    pub source_sha256: String,
    pub units: Units,
    pub params: PrepareParams,
    pub params_hash: String,
    pub created_unix_s: u64,
    /// `zerobp <version>` that wrote it.
    pub producer: String,
}

/// The cached preprocessing of one CAD model; model frame, metres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelBody {
    /// The validated mesh, so an installed model does not need its source.
    pub vertices: Vec<Point3<f64>>,
    pub triangles: Vec<[u32; 3]>,
    pub samples: SurfaceSamples,
    pub diameter_m: f64,
    pub aabb: Aabb,
    pub area_m2: f64,
    pub symmetries: Symmetries,
    pub pyramid: Pyramid,
    pub descriptors: Vec<DescriptorBlock>,
}

impl ModelBody {
    /// The mesh again (validated when the artifact was written).
    pub fn mesh(&self) -> Result<TriMesh, zerobp_core::geometry::mesh::MeshError> {
        TriMesh::try_new(self.vertices.clone(), self.triangles.clone())
    }
}

/// A prepared model: header and body.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PreparedModel {
    pub header: ArtifactHeader,
    pub body: ModelBody,
}

/// Why an artifact cannot be used as it is.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum Staleness {
    #[error("no artifact yet")]
    Missing,
    #[error("artifact is corrupt: {0}")]
    Corrupt(String),
    #[error("artifact has format version {found}, this zerobp writes {expected}")]
    FormatVersion { found: u32, expected: u32 },
    #[error("source mesh changed (sha256 {was:.12}… → {now:.12}…)")]
    SourceChanged { was: String, now: String },
    #[error("preprocessing parameters changed (hash {was} → {now})")]
    ParamsChanged { was: String, now: String },
}

/// Store failures that cannot be recovered by rebuilding.
#[derive(Debug, Error)]
pub enum StoreError {
    #[error("cannot use model store {dir}: {source}")]
    Dir { dir: PathBuf, source: std::io::Error },
    #[error("cannot write artifact {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    #[error("model '{name}' is not in the store {dir}: prepare it with `zerobp cad prepare <mesh> --name {name}`")]
    UnknownModel { name: String, dir: PathBuf },
    #[error(
        "artifact {path} cannot be used ({reason}) and its source {source_path} cannot be read ({io}): restore the mesh file or run `zerobp cad prepare <mesh>` again"
    )]
    SourceUnavailable { path: PathBuf, reason: Staleness, source_path: PathBuf, io: std::io::Error },
    #[error("artifact {path} is corrupt beyond its header ({reason}): run `zerobp cad prepare <mesh>` again")]
    Unrecoverable { path: PathBuf, reason: Staleness },
    #[error("'{name}' is not a valid model name: use letters, digits, '-', '_' and '.', not starting with '.'")]
    BadName { name: String },
    #[error(transparent)]
    Load(#[from] LoadError),
    #[error("cannot build the voxel pyramid of {path}: {source}")]
    Pyramid { path: PathBuf, source: PyramidError },
}

/// What a prepare or load did.
#[derive(Debug, Clone)]
pub struct Prepared {
    pub model: PreparedModel,
    pub path: PathBuf,
    /// `None` when the cached artifact was valid, else why it was (re)built.
    pub rebuilt: Option<Staleness>,
    /// Size of the artifact file in bytes.
    pub artifact_bytes: u64,
}

/// Computes the body for a validated mesh: the CPU-heavy part.
pub fn prepare_body(mesh: &TriMesh, params: &PrepareParams) -> Result<ModelBody, PyramidError> {
    let diameter_m = mesh.diameter();
    let samples = mesh.sample_surface(params.surface_samples, params.seed);
    let pyramid = build_pyramid(&samples.points, diameter_m, &params.pyramid)?;
    // The handcrafted backend's CAD-side descriptors, so loading a model
    // for registration does not recompute them.
    let mut descriptors = Vec::new();
    let pac_params = zerobp_core::registration::pac::PacParams::default();
    let fpfh = zerobp_core::registration::pac::FpfhBackend;
    if let Ok(m) =
        zerobp_core::registration::pac::PacModel::new(&samples.points, &samples.normals, diameter_m, &fpfh, &pac_params)
    {
        let rows = m.descriptors();
        let dim = rows.first().map_or(0, Vec::len);
        descriptors.push(DescriptorBlock {
            backend: "fpfh".into(),
            backend_version: zerobp_core::registration::pac::fpfh_cache_version(&pac_params),
            stage: 0,
            rows: rows.len() as u32,
            dim: dim as u32,
            data: rows.iter().flatten().copied().collect(),
        });
    }
    let symmetries = detect_symmetries(mesh, &params.symmetry);
    descriptors.push(twin_block(mesh, &symmetries));
    Ok(ModelBody {
        vertices: mesh.vertices().to_vec(),
        triangles: mesh.triangles().to_vec(),
        symmetries,
        diameter_m,
        aabb: mesh.aabb(),
        area_m2: mesh.area(),
        samples,
        pyramid,
        descriptors,
    })
}

/// The near-symmetric twins of the pipeline's default search, as a
/// descriptor block: as long to find as the rest of a part, so loading it
/// does not search them again.
pub fn twin_block(mesh: &TriMesh, symmetries: &Symmetries) -> DescriptorBlock {
    let search = TwinSearch::default();
    let twins = near_symmetries(mesh, symmetries, &search);
    DescriptorBlock {
        backend: TWIN_BLOCK.into(),
        backend_version: search.cache_version(),
        stage: 0,
        rows: twins.len() as u32,
        dim: TWIN_ROW as u32,
        data: twins_to_rows(&twins),
    }
}

/// Whether `body` caches the twins of the default search.
pub fn has_twin_block(body: &ModelBody) -> bool {
    let version = TwinSearch::default().cache_version();
    body.descriptors.iter().any(|b| b.backend == TWIN_BLOCK && b.backend_version == version)
}

/// Encodes an artifact (layout in the module docs).
pub fn encode(model: &PreparedModel) -> Vec<u8> {
    let header = postcard::to_allocvec(&model.header).unwrap_or_default();
    let body = postcard::to_allocvec(&model.body).unwrap_or_default();
    let mut out = Vec::with_capacity(32 + header.len() + body.len());
    out.extend_from_slice(MAGIC);
    out.extend(FORMAT_VERSION.to_le_bytes());
    out.extend((header.len() as u32).to_le_bytes());
    out.extend_from_slice(&header);
    out.extend(crc32fast::hash(&header).to_le_bytes());
    out.extend((body.len() as u64).to_le_bytes());
    out.extend_from_slice(&body);
    out.extend(crc32fast::hash(&body).to_le_bytes());
    out
}

/// The header alone, when its checksum holds (to learn the source of a
/// damaged artifact).
pub fn decode_header(bytes: &[u8]) -> Result<(ArtifactHeader, usize), Staleness> {
    let (header, at, version) = parse_header(bytes)?;
    if version != FORMAT_VERSION {
        return Err(Staleness::FormatVersion { found: version, expected: FORMAT_VERSION });
    }
    Ok((header, at))
}

/// Header, end offset and format version, for any version whose header
/// still decodes with today's layout.
fn parse_header(bytes: &[u8]) -> Result<(ArtifactHeader, usize, u32), Staleness> {
    let corrupt = |s: &str| Staleness::Corrupt(s.to_owned());
    if bytes.len() < 16 || &bytes[..8] != MAGIC {
        return Err(corrupt("not a zerobp model artifact (bad magic)"));
    }
    let version = u32::from_le_bytes(take4(bytes, 8));
    let header_len = u32::from_le_bytes(take4(bytes, 12)) as usize;
    let header_end =
        16usize.checked_add(header_len).filter(|&e| e + 4 <= bytes.len()).ok_or_else(|| corrupt("truncated header"))?;
    let header_bytes = &bytes[16..header_end];
    if crc32fast::hash(header_bytes) != u32::from_le_bytes(take4(bytes, header_end)) {
        return Err(corrupt("header checksum mismatch"));
    }
    let header: ArtifactHeader = postcard::from_bytes(header_bytes).map_err(|e| {
        if version == FORMAT_VERSION {
            Staleness::Corrupt(format!("header does not decode: {e}"))
        } else {
            Staleness::FormatVersion { found: version, expected: FORMAT_VERSION }
        }
    })?;
    Ok((header, header_end + 4, version))
}

/// Decodes and verifies a whole artifact.
pub fn decode(bytes: &[u8]) -> Result<PreparedModel, Staleness> {
    let corrupt = |s: &str| Staleness::Corrupt(s.to_owned());
    let (header, at) = decode_header(bytes)?;
    let len_bytes: [u8; 8] =
        bytes.get(at..at + 8).and_then(|s| s.try_into().ok()).ok_or_else(|| corrupt("truncated body"))?;
    let body_len = u64::from_le_bytes(len_bytes) as usize;
    let start = at + 8;
    let end = start
        .checked_add(body_len)
        .filter(|&e| e + 4 == bytes.len())
        .ok_or_else(|| corrupt("truncated or over-long body"))?;
    let body_bytes = &bytes[start..end];
    if crc32fast::hash(body_bytes) != u32::from_le_bytes(take4(bytes, end)) {
        return Err(corrupt("body checksum mismatch"));
    }
    let body: ModelBody =
        postcard::from_bytes(body_bytes).map_err(|e| Staleness::Corrupt(format!("body does not decode: {e}")))?;
    Ok(PreparedModel { header, body })
}

fn take4(b: &[u8], at: usize) -> [u8; 4] {
    let mut out = [0u8; 4];
    if let Some(s) = b.get(at..at + 4) {
        out.copy_from_slice(s);
    }
    out
}

/// Writes `bytes` to `path` atomically: temp file in the same directory,
/// fsync, rename, fsync of the directory.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    // A bare file name has the empty path as its parent: that is ".".
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let file_name = path.file_name().and_then(|n| n.to_str()).unwrap_or("artifact");
    let nanos =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.subsec_nanos()).unwrap_or(0);
    let tmp = dir.join(format!(".{file_name}.tmp-{}-{nanos}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, path)?;
        std::fs::File::open(dir)?.sync_all()
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// A directory of prepared models, one `<name>.zbpm` each.
#[derive(Debug, Clone)]
pub struct ModelStore {
    dir: PathBuf,
}

/// One artifact found by [`ModelStore::list`].
#[derive(Debug)]
pub struct ListEntry {
    pub name: String,
    pub path: PathBuf,
    pub bytes: u64,
    /// The verified model, or why it cannot be used as it is.
    pub status: Result<PreparedModel, Staleness>,
    /// Whether the source file still exists and matches (None: not checked
    /// because the artifact is unusable).
    pub source_matches: Option<bool>,
}

fn check_name(name: &str) -> Result<(), StoreError> {
    let ok = !name.is_empty()
        && !name.starts_with('.')
        && name.len() <= 128
        && name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    if ok { Ok(()) } else { Err(StoreError::BadName { name: name.to_owned() }) }
}

/// Default artifact name for a mesh file: its file stem.
pub fn default_name(mesh_path: &Path) -> String {
    mesh_path
        .file_stem()
        .and_then(|s| s.to_str())
        .map(|s| {
            s.chars().map(|c| if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') { c } else { '_' }).collect()
        })
        .unwrap_or_else(|| "model".into())
}

impl ModelStore {
    /// Opens (creating if needed) a store directory.
    pub fn open(dir: impl Into<PathBuf>) -> Result<Self, StoreError> {
        let dir = dir.into();
        std::fs::create_dir_all(&dir).map_err(|source| StoreError::Dir { dir: dir.clone(), source })?;
        Ok(Self { dir })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn path_of(&self, name: &str) -> PathBuf {
        self.dir.join(format!("{name}.{EXTENSION}"))
    }

    /// Prepares `mesh_path` under `name` (default: the file stem), reusing a
    /// valid cached artifact with the same source bytes and parameters.
    pub fn prepare(
        &self,
        mesh_path: &Path,
        name: Option<&str>,
        units: Units,
        params: &PrepareParams,
    ) -> Result<Prepared, StoreError> {
        let name = name.map(str::to_owned).unwrap_or_else(|| default_name(mesh_path));
        check_name(&name)?;
        let source = std::fs::read(mesh_path).map_err(|source| LoadError::Io { path: mesh_path.to_owned(), source })?;
        let path = self.path_of(&name);
        let staleness = match std::fs::read(&path) {
            Err(_) => Staleness::Missing,
            Ok(bytes) => match decode(&bytes) {
                Ok(mut model) => match freshness(&model.header, &sha256_hex(&source), params, units) {
                    None => {
                        // Valid, but its twins are from another search, or
                        // from before they were cached: search them again.
                        let mut artifact_bytes = bytes.len() as u64;
                        if !has_twin_block(&model.body)
                            && let Ok(mesh) = model.body.mesh()
                        {
                            model.body.descriptors.retain(|b| b.backend != TWIN_BLOCK);
                            model.body.descriptors.push(twin_block(&mesh, &model.body.symmetries));
                            let bytes = encode(&model);
                            write_atomic(&path, &bytes)
                                .map_err(|source| StoreError::Write { path: path.clone(), source })?;
                            artifact_bytes = bytes.len() as u64;
                        }
                        return Ok(Prepared { model, path, rebuilt: None, artifact_bytes });
                    }
                    Some(s) => s,
                },
                Err(s) => s,
            },
        };
        self.build(&name, mesh_path, &source, units, params, staleness)
    }

    /// Loads model `name`, verifying it against its source when the source is
    /// still there, and rebuilding it (from the source path and units its
    /// header names) when it is stale or damaged. `required` are the
    /// preprocessing parameters this caller needs (the pipeline's, which must
    /// match the network); `None` accepts those the artifact was made with.
    pub fn load(&self, name: &str, required: Option<&PrepareParams>) -> Result<Prepared, StoreError> {
        check_name(name)?;
        let path = self.path_of(name);
        let bytes = std::fs::read(&path)
            .map_err(|_| StoreError::UnknownModel { name: name.to_owned(), dir: self.dir.clone() })?;
        let (header, reason) = match decode(&bytes) {
            Ok(model) => {
                let params = required.cloned().unwrap_or_else(|| model.header.params.clone());
                // A model installed without its source stays usable as written.
                let Ok(source) = std::fs::read(&model.header.source_path) else {
                    let now = params_hash(&params, model.header.units);
                    if model.header.params_hash == now {
                        return Ok(Prepared { model, path, rebuilt: None, artifact_bytes: bytes.len() as u64 });
                    }
                    let was = model.header.params_hash.clone();
                    return self.rebuild_from_header(
                        &path,
                        model.header,
                        &params,
                        Staleness::ParamsChanged { was, now },
                    );
                };
                match freshness(&model.header, &sha256_hex(&source), &params, model.header.units) {
                    None => {
                        return Ok(Prepared { model, path, rebuilt: None, artifact_bytes: bytes.len() as u64 });
                    }
                    Some(reason) => (model.header, reason),
                }
            }
            Err(reason) => match decode_header_any_version(&bytes) {
                Some(header) => (header, reason),
                None => return Err(StoreError::Unrecoverable { path, reason }),
            },
        };
        let params = required.cloned().unwrap_or_else(|| header.params.clone());
        self.rebuild_from_header(&path, header, &params, reason)
    }

    fn rebuild_from_header(
        &self,
        path: &Path,
        header: ArtifactHeader,
        params: &PrepareParams,
        reason: Staleness,
    ) -> Result<Prepared, StoreError> {
        let source = std::fs::read(&header.source_path).map_err(|io| StoreError::SourceUnavailable {
            path: path.to_owned(),
            reason: reason.clone(),
            source_path: header.source_path.clone(),
            io,
        })?;
        self.build(&header.name, &header.source_path, &source, header.units, params, reason)
    }

    fn build(
        &self,
        name: &str,
        mesh_path: &Path,
        source: &[u8],
        units: Units,
        params: &PrepareParams,
        reason: Staleness,
    ) -> Result<Prepared, StoreError> {
        if reason != Staleness::Missing {
            tracing::warn!(model = name, %reason, "rebuilding prepared model");
        }
        let loaded = load_mesh_bytes(mesh_path, source, units, Default::default())?;
        let body = prepare_body(&loaded.mesh, params)
            .map_err(|source| StoreError::Pyramid { path: mesh_path.to_owned(), source })?;
        let source_path = std::path::absolute(mesh_path).unwrap_or_else(|_| mesh_path.to_owned());
        let model = PreparedModel {
            header: ArtifactHeader {
                format_version: FORMAT_VERSION,
                name: name.to_owned(),
                source_path,
                source_sha256: loaded.source_sha256,
                units,
                params: params.clone(),
                params_hash: params_hash(params, units),
                created_unix_s: std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map(|d| d.as_secs())
                    .unwrap_or(0),
                producer: format!("zerobp {}", env!("CARGO_PKG_VERSION")),
            },
            body,
        };
        let bytes = encode(&model);
        let path = self.path_of(name);
        write_atomic(&path, &bytes).map_err(|source| StoreError::Write { path: path.clone(), source })?;
        Ok(Prepared { model, path, rebuilt: Some(reason), artifact_bytes: bytes.len() as u64 })
    }

    /// Adds `blocks` to model `name`'s artifact (replacing blocks of the same
    /// backend and version) and rewrites it atomically: descriptors another
    /// backend computed for the model once, at install time, so loading it
    /// for registration does not recompute them.
    pub fn add_descriptors(&self, name: &str, blocks: Vec<DescriptorBlock>) -> Result<Prepared, StoreError> {
        check_name(name)?;
        let path = self.path_of(name);
        let bytes = std::fs::read(&path)
            .map_err(|_| StoreError::UnknownModel { name: name.to_owned(), dir: self.dir.clone() })?;
        let mut model = decode(&bytes).map_err(|reason| StoreError::Unrecoverable { path: path.clone(), reason })?;
        let replaced = |b: &DescriptorBlock| {
            blocks.iter().any(|n| n.backend == b.backend && n.backend_version == b.backend_version)
        };
        model.body.descriptors.retain(|b| !replaced(b));
        model.body.descriptors.extend(blocks);
        let bytes = encode(&model);
        write_atomic(&path, &bytes).map_err(|source| StoreError::Write { path: path.clone(), source })?;
        Ok(Prepared { model, path, rebuilt: None, artifact_bytes: bytes.len() as u64 })
    }

    /// Every artifact in the store with its state; never modifies anything.
    pub fn list(&self) -> Result<Vec<ListEntry>, StoreError> {
        let read = std::fs::read_dir(&self.dir).map_err(|source| StoreError::Dir { dir: self.dir.clone(), source })?;
        let mut out = Vec::new();
        for entry in read.flatten() {
            let path = entry.path();
            if path.extension().and_then(|e| e.to_str()) != Some(EXTENSION) {
                continue;
            }
            let name = path.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_owned();
            let bytes = std::fs::read(&path).unwrap_or_default();
            let status = decode(&bytes);
            let source_matches = status
                .as_ref()
                .ok()
                .map(|m| std::fs::read(&m.header.source_path).is_ok_and(|s| sha256_hex(&s) == m.header.source_sha256));
            out.push(ListEntry { name, path, bytes: bytes.len() as u64, status, source_matches });
        }
        out.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(out)
    }
}

/// Why `header` does not match the current source and parameters, if it
/// does not.
fn freshness(header: &ArtifactHeader, source_sha256: &str, params: &PrepareParams, units: Units) -> Option<Staleness> {
    if header.source_sha256 != source_sha256 {
        return Some(Staleness::SourceChanged { was: header.source_sha256.clone(), now: source_sha256.to_owned() });
    }
    let now = params_hash(params, units);
    (header.params_hash != now).then(|| Staleness::ParamsChanged { was: header.params_hash.clone(), now })
}

/// The header of an artifact whose body is damaged or of another format
/// version, when the header itself is intact and still decodes; without it
/// the source is unknown and `load` cannot rebuild.
fn decode_header_any_version(bytes: &[u8]) -> Option<ArtifactHeader> {
    parse_header(bytes).ok().map(|(h, _, _)| h)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_box(path: &Path, size_mm: f64) {
        let m = TriMesh::cuboid(Point3::origin(), Point3::new(size_mm, size_mm * 0.6, size_mm * 0.3));
        let mut s = String::from("solid box\n");
        for t in m.triangles() {
            s += "facet normal 0 0 0\nouter loop\n";
            for &i in t {
                let v = m.vertices()[i as usize];
                s += &format!("vertex {} {} {}\n", v.x, v.y, v.z);
            }
            s += "endloop\nendfacet\n";
        }
        s += "endsolid box\n";
        std::fs::write(path, s).expect("write test mesh");
    }

    fn quick() -> PrepareParams {
        PrepareParams {
            surface_samples: 3000,
            symmetry: SymmetryParams {
                probe_points: 400,
                reference_points: 4000,
                max_order: 8,
                ..SymmetryParams::default()
            },
            ..PrepareParams::default()
        }
    }

    #[test]
    fn round_trip_and_cache_hit() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mesh = dir.path().join("part.stl");
        write_box(&mesh, 40.0);
        let store = ModelStore::open(dir.path().join("store")).expect("open");
        let first = store.prepare(&mesh, None, Units::Millimetres, &quick()).expect("prepare");
        assert_eq!(first.rebuilt, Some(Staleness::Missing));
        assert_eq!(first.model.header.name, "part");
        assert_eq!(first.model.body.symmetries.discrete.len(), 3);
        let second = store.prepare(&mesh, None, Units::Millimetres, &quick()).expect("prepare");
        assert_eq!(second.rebuilt, None, "cache hit");
        assert_eq!(second.model, first.model);
        let loaded = store.load("part", Some(&quick())).expect("load");
        assert_eq!(loaded.rebuilt, None);
        assert_eq!(loaded.model, first.model);
        // No temporary files are left behind.
        let names: Vec<_> = std::fs::read_dir(store.dir()).expect("ls").flatten().map(|e| e.file_name()).collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }

    #[test]
    fn twins_are_cached_and_added_to_an_artifact_from_before() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mesh = dir.path().join("part.stl");
        write_box(&mesh, 40.0);
        let store = ModelStore::open(dir.path()).expect("open");
        let first = store.prepare(&mesh, None, Units::Millimetres, &quick()).expect("prepare");
        assert!(has_twin_block(&first.model.body), "prepared with its twins");
        // An artifact written before twins were cached: same key, no block.
        let mut old = first.model.clone();
        old.body.descriptors.retain(|b| b.backend != TWIN_BLOCK);
        assert!(!has_twin_block(&old.body));
        // Or with twins of another search: replaced, not kept beside.
        let mut other = first.model.clone();
        other.body.descriptors.iter_mut().filter(|b| b.backend == TWIN_BLOCK).for_each(|b| b.backend_version += "-old");
        assert!(!has_twin_block(&other.body));
        write_atomic(&store.path_of("part"), &encode(&other)).expect("write");
        let again = store.prepare(&mesh, None, Units::Millimetres, &quick()).expect("prepare");
        assert_eq!(again.model, first.model, "the other search's block replaced");
        write_atomic(&store.path_of("part"), &encode(&old)).expect("write");
        assert_eq!(store.load("part", Some(&quick())).expect("load").model, old, "loads as it is");
        // Preparing it again adds the block and keeps everything else.
        let again = store.prepare(&mesh, None, Units::Millimetres, &quick()).expect("prepare");
        assert!(has_twin_block(&again.model.body));
        assert_eq!(again.model, first.model);
        assert_eq!(store.load("part", Some(&quick())).expect("load").model, first.model, "written");
    }

    #[test]
    fn changed_mesh_params_or_units_rebuild() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mesh = dir.path().join("part.stl");
        write_box(&mesh, 40.0);
        let store = ModelStore::open(dir.path()).expect("open");
        store.prepare(&mesh, None, Units::Millimetres, &quick()).expect("prepare");
        write_box(&mesh, 50.0);
        let p = store.load("part", Some(&quick())).expect("load");
        assert!(matches!(p.rebuilt, Some(Staleness::SourceChanged { .. })), "{:?}", p.rebuilt);
        assert!((p.model.body.aabb.size().x - 0.05).abs() < 1e-9);
        let mut other = quick();
        other.seed += 1;
        let p = store.load("part", Some(&other)).expect("load");
        assert!(matches!(p.rebuilt, Some(Staleness::ParamsChanged { .. })));
        // Accepting the recorded parameters keeps the artifact as it is.
        let p = store.load("part", None).expect("load");
        assert_eq!(p.rebuilt, None);
        assert_eq!(p.model.header.params, other);
        let p = store.prepare(&mesh, None, Units::Centimetres, &other).expect("prepare");
        assert!(matches!(p.rebuilt, Some(Staleness::ParamsChanged { .. })), "units are part of the key");
        assert!((p.model.body.aabb.size().x - 0.5).abs() < 1e-9);
    }

    #[test]
    fn corrupt_artifacts_are_rebuilt_never_used() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mesh = dir.path().join("part.stl");
        write_box(&mesh, 40.0);
        let store = ModelStore::open(dir.path()).expect("open");
        let good = store.prepare(&mesh, None, Units::Millimetres, &quick()).expect("prepare");
        let path = store.path_of("part");
        let clean = std::fs::read(&path).expect("read");
        // Flip one byte in the body, then truncate: both rebuilt.
        let mut flipped = clean.clone();
        let n = flipped.len();
        flipped[n - 100] ^= 0x40;
        std::fs::write(&path, &flipped).expect("write");
        let p = store.load("part", Some(&quick())).expect("load");
        assert_eq!(p.rebuilt, Some(Staleness::Corrupt("body checksum mismatch".into())));
        assert_eq!(p.model.body, good.model.body);
        std::fs::write(&path, &clean[..clean.len() / 2]).expect("write");
        let p = store.prepare(&mesh, None, Units::Millimetres, &quick()).expect("prepare");
        assert!(matches!(p.rebuilt, Some(Staleness::Corrupt(_))));
        // Garbage with no header and no source to go back to: a clear error.
        std::fs::write(&path, b"garbage").expect("write");
        let e = store.load("part", Some(&quick())).expect_err("unrecoverable");
        assert!(e.to_string().contains("cad prepare"), "{e}");
        // A damaged artifact whose source is gone: a clear error, not a model.
        store.prepare(&mesh, None, Units::Millimetres, &quick()).expect("prepare");
        let mut bytes = std::fs::read(&path).expect("read");
        let n = bytes.len();
        bytes[n - 10] ^= 1;
        std::fs::write(&path, &bytes).expect("write");
        std::fs::remove_file(&mesh).expect("rm");
        let e = store.load("part", Some(&quick())).expect_err("no source");
        assert!(matches!(e, StoreError::SourceUnavailable { .. }), "{e}");
    }

    #[test]
    fn installed_model_without_source_still_loads() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mesh = dir.path().join("part.stl");
        write_box(&mesh, 40.0);
        let store = ModelStore::open(dir.path().join("s")).expect("open");
        store.prepare(&mesh, None, Units::Millimetres, &quick()).expect("prepare");
        std::fs::remove_file(&mesh).expect("rm");
        let p = store.load("part", Some(&quick())).expect("load");
        assert_eq!(p.rebuilt, None);
        assert!(p.model.body.mesh().is_ok());
        let listed = store.list().expect("list");
        assert_eq!(listed.len(), 1);
        assert_eq!(listed[0].source_matches, Some(false));
    }

    #[test]
    fn names_are_checked() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = ModelStore::open(dir.path()).expect("open");
        for bad in ["", ".hidden", "a/b", "../x", "sp ace"] {
            assert!(matches!(store.load(bad, Some(&quick())), Err(StoreError::BadName { .. })), "{bad}");
        }
        assert!(matches!(store.load("absent", None), Err(StoreError::UnknownModel { .. })));
    }

    #[test]
    fn an_older_format_version_is_rebuilt_from_its_source() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mesh = dir.path().join("part.stl");
        write_box(&mesh, 40.0);
        let store = ModelStore::open(dir.path()).expect("open");
        store.prepare(&mesh, None, Units::Millimetres, &quick()).expect("prepare");
        let path = store.path_of("part");
        let mut bytes = std::fs::read(&path).expect("read");
        bytes[8..12].copy_from_slice(&(FORMAT_VERSION + 7).to_le_bytes());
        std::fs::write(&path, &bytes).expect("write");
        let p = store.load("part", Some(&quick())).expect("load");
        assert!(matches!(p.rebuilt, Some(Staleness::FormatVersion { .. })), "{:?}", p.rebuilt);
        assert!(decode(&std::fs::read(&path).expect("read")).is_ok());
    }

    #[test]
    fn other_format_versions_are_rejected() {
        let mut bytes = MAGIC.to_vec();
        bytes.extend(99u32.to_le_bytes());
        bytes.extend([0u8; 16]);
        assert_eq!(decode(&bytes), Err(Staleness::FormatVersion { found: 99, expected: FORMAT_VERSION }));
    }
}
