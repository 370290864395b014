//! Field installs: a part is added or updated in a running cell by one
//! command, and the daemon switches to it without a restart — or keeps the
//! old one and says why.
//!
//! The key decision is **one atomic switch**: everything an install writes
//! goes to new, versioned files (`<name>.v<hash>.zbpm`, its grasp file, a
//! copy of the mesh under `sources/`), each written atomically and
//! verified by reading it back, and only then is `manifest.json` replaced
//! (temp file, fsync, rename, directory fsync) to point at them. A kill at
//! any moment therefore leaves the old manifest (pointing at the old,
//! untouched files) or the new one (pointing at complete files): never half
//! a model. The manifest records the SHA-256 of each file it points at, so
//! a reader can prove it has exactly what was installed. Files of versions
//! no longer referenced are removed after the switch; stray files from a
//! killed install are harmless and collected by the next one.
//!
//! When the store holds trusted keys (`trusted-keys/*.pub`), an install
//! must carry an ed25519 signature over the mesh's and grasp file's
//! SHA-256 (`zerobp cad sign`), so only the vendor's files reach the cell.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use ed25519_dalek::{Signature, Signer, SigningKey, Verifier, VerifyingKey};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::grasps::{GraspFileError, grasp_file_path, parse_grasp_file};
use crate::load::{LoadError, Units, sha256_hex};
use crate::store::{ModelStore, PrepareParams, StoreError, write_atomic};

/// File name of the manifest in the store.
pub const MANIFEST: &str = "manifest.json";
/// Folder of trusted public keys in the store.
pub const TRUSTED_KEYS: &str = "trusted-keys";
const SIGNED_CONTEXT: &str = "zerobp-install-v1";

/// Why an install (or reading the manifest) failed. Nothing was activated.
#[derive(Debug, Error)]
pub enum InstallError {
    #[error("cannot read {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("cannot write {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    #[error("{path} is damaged ({detail}): reinstall the parts (zerobp cad install) or restore it from a backup")]
    Manifest { path: PathBuf, detail: String },
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Load(#[from] LoadError),
    #[error(transparent)]
    Grasps(#[from] GraspFileError),
    #[error("'{name}' is not a valid part name: use letters, digits, '-' and '_'")]
    BadName { name: String },
    #[error(
        "the store trusts signing keys ({keys}) but {mesh} comes without a signature: sign it with `zerobp cad sign` and pass --signature FILE"
    )]
    Unsigned { mesh: PathBuf, keys: String },
    #[error(
        "the signature {sig} does not match {mesh} (and its grasp file) under any trusted key: the files were changed after signing, or signed by someone else"
    )]
    BadSignature { sig: PathBuf, mesh: PathBuf },
    #[error("{path}: {detail}")]
    Key { path: PathBuf, detail: String },
    #[error(
        "installed file {path} does not match the manifest (sha256 {found:.12}…, manifest says {expected:.12}…): reinstall part {part_id}"
    )]
    Tampered { path: PathBuf, part_id: u16, expected: String, found: String },
}

/// One installed part.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct InstalledPart {
    /// The part's name (what an operator calls it).
    pub name: String,
    /// The versioned model name in the store (`<name>.v<hash>`).
    pub model: String,
    pub artifact_sha256: String,
    /// The grasp file beside the artifact, if the part has one.
    pub grasps_sha256: Option<String>,
    /// Where the mesh came from, and the copy that was prepared.
    pub original: PathBuf,
    pub source_sha256: String,
    pub installed_unix_s: u64,
    /// File name of the trusted key that verified the signature.
    pub signed_by: Option<String>,
}

/// The store's table of installed parts, keyed by the PLC's part id.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Manifest {
    pub version: u32,
    pub parts: BTreeMap<u16, InstalledPart>,
}

/// What to install.
#[derive(Clone)]
pub struct InstallRequest<'a> {
    pub mesh: &'a Path,
    pub part_id: u16,
    /// Default: the mesh's file stem.
    pub name: Option<&'a str>,
    pub grasps: Option<&'a Path>,
    pub signature: Option<&'a Path>,
    pub units: Units,
    pub params: &'a PrepareParams,
    /// Descriptors of other backends (the learned network's backbone
    /// features) computed once here and stored with the model. An error
    /// (the backend cannot take this part) is reported as a step and the
    /// part installs without them: the daemon then uses the handcrafted
    /// backend or computes them at load.
    pub describe: Option<&'a Describe<'a>>,
}

impl std::fmt::Debug for InstallRequest<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("InstallRequest")
            .field("mesh", &self.mesh)
            .field("part_id", &self.part_id)
            .field("name", &self.name)
            .field("grasps", &self.grasps)
            .field("signature", &self.signature)
            .field("units", &self.units)
            .field("describe", &self.describe.is_some())
            .finish_non_exhaustive()
    }
}

/// See [`InstallRequest::describe`].
pub type Describe<'a> = dyn Fn(&crate::store::ModelBody) -> Result<Vec<crate::store::DescriptorBlock>, String> + 'a;

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> InstallError + '_ {
    move |source| InstallError::Io { path: path.to_owned(), source }
}

fn wr(path: &Path) -> impl FnOnce(std::io::Error) -> InstallError + '_ {
    move |source| InstallError::Write { path: path.to_owned(), source }
}

/// Reads the manifest; a store without one has no installed parts.
pub fn read_manifest(store_dir: &Path) -> Result<Manifest, InstallError> {
    let path = store_dir.join(MANIFEST);
    match std::fs::read(&path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Manifest { version: 1, parts: BTreeMap::new() }),
        Err(e) => Err(io(&path)(e)),
        Ok(bytes) => serde_json::from_slice(&bytes)
            .map_err(|e| InstallError::Manifest { path: path.clone(), detail: e.to_string() }),
    }
}

/// Proves that the files `part` points at are exactly what was installed.
pub fn verify_installed(store: &ModelStore, part_id: u16, part: &InstalledPart) -> Result<(), InstallError> {
    let check = |path: PathBuf, expected: &str| -> Result<(), InstallError> {
        let bytes = std::fs::read(&path).map_err(io(&path))?;
        let found = sha256_hex(&bytes);
        if found != expected {
            return Err(InstallError::Tampered { path, part_id, expected: expected.to_owned(), found });
        }
        Ok(())
    };
    check(store.path_of(&part.model), &part.artifact_sha256)?;
    if let Some(g) = &part.grasps_sha256 {
        check(grasp_file_path(&store.path_of(&part.model)), g)?;
    }
    Ok(())
}

fn signed_message(mesh_sha: &str, grasps_sha: Option<&str>) -> Vec<u8> {
    format!("{SIGNED_CONTEXT}\nmesh {mesh_sha}\ngrasps {}\n", grasps_sha.unwrap_or("-")).into_bytes()
}

fn read_hex(path: &Path, len: usize) -> Result<Vec<u8>, InstallError> {
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    let word = text.split_whitespace().find(|w| w.len() == 2 * len).unwrap_or("");
    let bytes: Option<Vec<u8>> =
        (0..len).map(|i| word.get(2 * i..2 * i + 2).and_then(|h| u8::from_str_radix(h, 16).ok())).collect();
    bytes.ok_or_else(|| InstallError::Key {
        path: path.to_owned(),
        detail: format!("expected {len} bytes as {} hex digits", 2 * len),
    })
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The store's trusted keys: (file name, key).
pub fn trusted_keys(store_dir: &Path) -> Result<Vec<(String, VerifyingKey)>, InstallError> {
    let dir = store_dir.join(TRUSTED_KEYS);
    let Ok(entries) = std::fs::read_dir(&dir) else { return Ok(Vec::new()) };
    let mut keys = Vec::new();
    for e in entries.flatten() {
        let path = e.path();
        if path.extension().is_none_or(|x| x != "pub") {
            continue;
        }
        let raw = read_hex(&path, 32)?;
        let arr: [u8; 32] = raw.try_into().unwrap_or([0; 32]);
        let key = VerifyingKey::from_bytes(&arr)
            .map_err(|e| InstallError::Key { path: path.clone(), detail: format!("not an ed25519 public key: {e}") })?;
        keys.push((e.file_name().to_string_lossy().into_owned(), key));
    }
    keys.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(keys)
}

/// Writes a new key pair: `<prefix>.key` (secret, mode 0600) and `<prefix>.pub`.
pub fn generate_key(prefix: &Path) -> Result<(PathBuf, PathBuf), InstallError> {
    let mut seed = [0u8; 32];
    let urandom = Path::new("/dev/urandom");
    use std::io::Read;
    std::fs::File::open(urandom).and_then(|mut f| f.read_exact(&mut seed)).map_err(io(urandom))?;
    let sk = SigningKey::from_bytes(&seed);
    let (secret, public) = (prefix.with_extension("key"), prefix.with_extension("pub"));
    write_atomic(&secret, format!("{}\n", hex(&seed)).as_bytes()).map_err(wr(&secret))?;
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&secret, std::fs::Permissions::from_mode(0o600)).map_err(wr(&secret))?;
    write_atomic(&public, format!("{} zerobp-ed25519\n", hex(sk.verifying_key().as_bytes())).as_bytes())
        .map_err(wr(&public))?;
    Ok((secret, public))
}

/// Signs a mesh (and its grasp file) with the secret key at `key`; returns
/// the signature as hex, to be written to a `.sig` file.
pub fn sign(key: &Path, mesh: &Path, grasps: Option<&Path>) -> Result<String, InstallError> {
    let seed: [u8; 32] = read_hex(key, 32)?.try_into().unwrap_or([0; 32]);
    let sk = SigningKey::from_bytes(&seed);
    let mesh_sha = sha256_hex(&std::fs::read(mesh).map_err(io(mesh))?);
    let grasps_sha = grasps.map(|g| std::fs::read(g).map(|b| sha256_hex(&b)).map_err(io(g))).transpose()?;
    Ok(hex(&sk.sign(&signed_message(&mesh_sha, grasps_sha.as_deref())).to_bytes()))
}

fn now_unix_s() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0)
}

/// Validates, prepares and atomically activates a part (see the module
/// essay). On error the previous state of the part is untouched.
/// `on_step` hears each step (for progress output).
pub fn install(
    store: &ModelStore,
    req: &InstallRequest<'_>,
    on_step: &mut dyn FnMut(&str),
) -> Result<InstalledPart, InstallError> {
    let dir = store.dir().to_owned();
    let name = match req.name {
        Some(n) => n.to_owned(),
        None => crate::store::default_name(req.mesh),
    };
    if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
        return Err(InstallError::BadName { name });
    }
    on_step("reading");
    let mesh_bytes = std::fs::read(req.mesh).map_err(io(req.mesh))?;
    let mesh_sha = sha256_hex(&mesh_bytes);
    let grasps = match req.grasps {
        Some(g) => {
            let text = std::fs::read_to_string(g).map_err(io(g))?;
            parse_grasp_file(g, &text)?;
            Some(text)
        }
        None => None,
    };
    let grasps_sha = grasps.as_deref().map(|t| sha256_hex(t.as_bytes()));
    let keys = trusted_keys(&dir)?;
    let signed_by = if keys.is_empty() {
        None
    } else {
        on_step("checking the signature");
        let Some(sig_path) = req.signature else {
            let names: Vec<&str> = keys.iter().map(|k| k.0.as_str()).collect();
            return Err(InstallError::Unsigned { mesh: req.mesh.to_owned(), keys: names.join(", ") });
        };
        let raw: [u8; 64] = read_hex(sig_path, 64)?.try_into().unwrap_or([0; 64]);
        let sig = Signature::from_bytes(&raw);
        let msg = signed_message(&mesh_sha, grasps_sha.as_deref());
        let Some((key_name, _)) = keys.iter().find(|(_, k)| k.verify(&msg, &sig).is_ok()) else {
            return Err(InstallError::BadSignature { sig: sig_path.to_owned(), mesh: req.mesh.to_owned() });
        };
        Some(key_name.clone())
    };
    // The version: what was installed, not when.
    let version = sha256_hex(
        format!(
            "{mesh_sha}|{}|{:?}|{}",
            grasps_sha.as_deref().unwrap_or("-"),
            req.units,
            crate::store::params_hash(req.params, req.units)
        )
        .as_bytes(),
    );
    let model = format!("{name}.v{}", &version[..12]);
    let ext = req.mesh.extension().and_then(|e| e.to_str()).unwrap_or("stl").to_ascii_lowercase();
    let sources = dir.join("sources");
    std::fs::create_dir_all(&sources).map_err(wr(&sources))?;
    let source_copy = sources.join(format!("{model}.{ext}"));
    on_step("copying the mesh into the store");
    write_atomic(&source_copy, &mesh_bytes).map_err(wr(&source_copy))?;
    on_step("preparing (sampling, symmetries, pyramid)");
    let mut prepared = store.prepare(&source_copy, Some(&model), req.units, req.params)?;
    if let Some(describe) = req.describe {
        on_step("caching the learned backbone features");
        match describe(&prepared.model.body) {
            Ok(blocks) if !blocks.is_empty() => prepared = store.add_descriptors(&model, blocks)?,
            Ok(_) => {}
            Err(e) => on_step(&format!("learned features not cached ({e}); the part installs without them")),
        }
    }
    if let Some(text) = &grasps {
        let path = grasp_file_path(&store.path_of(&model));
        write_atomic(&path, text.as_bytes()).map_err(wr(&path))?;
    }
    on_step("verifying what was written");
    let artifact_bytes = std::fs::read(&prepared.path).map_err(io(&prepared.path))?;
    let verified = store.load(&model, Some(req.params))?;
    if verified.rebuilt.is_some() {
        return Err(InstallError::Manifest {
            path: prepared.path.clone(),
            detail: "the artifact did not read back as written".into(),
        });
    }
    let entry = InstalledPart {
        name: name.clone(),
        model: model.clone(),
        artifact_sha256: sha256_hex(&artifact_bytes),
        grasps_sha256: grasps_sha,
        original: req.mesh.to_owned(),
        source_sha256: mesh_sha,
        installed_unix_s: now_unix_s(),
        signed_by,
    };
    on_step("activating");
    let mut manifest = read_manifest(&dir)?;
    manifest.version = 1;
    manifest.parts.insert(req.part_id, entry.clone());
    let path = dir.join(MANIFEST);
    let json = serde_json::to_vec_pretty(&manifest)
        .map_err(|e| InstallError::Manifest { path: path.clone(), detail: e.to_string() })?;
    write_atomic(&path, &json).map_err(wr(&path))?;
    collect_garbage(store, &manifest);
    Ok(entry)
}

/// Removes versioned files (`*.v<12 hex>.*`) the manifest no longer names.
fn collect_garbage(store: &ModelStore, manifest: &Manifest) {
    let live: Vec<&str> = manifest.parts.values().map(|p| p.model.as_str()).collect();
    let is_versioned = |stem: &str| {
        stem.rsplit_once(".v").is_some_and(|(_, v)| v.len() == 12 && v.chars().all(|c| c.is_ascii_hexdigit()))
    };
    for dir in [store.dir().to_owned(), store.dir().join("sources")] {
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        for e in entries.flatten() {
            let fname = e.file_name().to_string_lossy().into_owned();
            // The model name is everything before the first extension after the version.
            let Some(model) = fname.split_once(".v").and_then(|(n, rest)| rest.get(..12).map(|v| format!("{n}.v{v}")))
            else {
                continue;
            };
            if is_versioned(&model) && !live.contains(&model.as_str()) && !fname.starts_with('.') {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

/// Part id → model name, and the installed parts left out (with why).
pub type PartTable = (BTreeMap<u16, String>, Vec<(u16, InstallError)>);

/// Which models serve which part ids: the config's table overlaid with the
/// installed parts (an install is how a table entry is added or updated in
/// the field). Installed entries whose files fail [`verify_installed`] are
/// left out and reported.
pub fn part_table(store: &ModelStore, configured: &BTreeMap<u16, String>) -> Result<PartTable, InstallError> {
    let manifest = read_manifest(store.dir())?;
    let mut table = configured.clone();
    let mut bad = Vec::new();
    for (id, p) in &manifest.parts {
        match verify_installed(store, *id, p) {
            Ok(()) => {
                table.insert(*id, p.model.clone());
            }
            Err(e) => bad.push((*id, e)),
        }
    }
    Ok((table, bad))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube_stl(path: &Path, size: f32) {
        let h = size as f64 / 2000.0;
        let mesh = zerobp_core::geometry::mesh::TriMesh::cuboid(
            nalgebra::Point3::new(-h, -h, -h),
            nalgebra::Point3::new(h, h, h),
        );
        let mut s = String::from("solid c\n");
        for t in mesh.triangles() {
            s += "facet normal 0 0 0\nouter loop\n";
            for &i in t {
                let v = mesh.vertices()[i as usize] * 1000.0;
                s += &format!("vertex {} {} {}\n", v.x, v.y, v.z);
            }
            s += "endloop\nendfacet\n";
        }
        s += "endsolid c\n";
        std::fs::write(path, s).expect("write the test fixture");
    }

    fn req<'a>(mesh: &'a Path, params: &'a PrepareParams) -> InstallRequest<'a> {
        InstallRequest {
            mesh,
            part_id: 7,
            name: Some("block"),
            grasps: None,
            signature: None,
            units: Units::Millimetres,
            params,
            describe: None,
        }
    }

    #[test]
    fn described_blocks_are_stored_and_a_failing_backend_does_not_block_the_install() {
        let tmp = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let store = ModelStore::open(tmp.path().join("store")).unwrap_or_else(|e| panic!("{e}"));
        let a = tmp.path().join("a.stl");
        cube_stl(&a, 40.0);
        let p = small();
        let block = |version: &str, value: f32| crate::store::DescriptorBlock {
            backend: "test-net/model".into(),
            backend_version: version.into(),
            stage: 0,
            rows: 2,
            dim: 1,
            data: vec![value, value],
        };
        let describe = |_: &crate::store::ModelBody| Ok(vec![block("k1", 1.0)]);
        let r = InstallRequest { describe: Some(&describe), ..req(&a, &p) };
        let done = install(&store, &r, &mut |_| {}).unwrap_or_else(|e| panic!("{e}"));
        let loaded = store.load(&done.model, Some(&p)).unwrap_or_else(|e| panic!("{e}"));
        let mine: Vec<_> = loaded.model.body.descriptors.iter().filter(|b| b.backend == "test-net/model").collect();
        assert_eq!(mine.len(), 1);
        assert_eq!(mine[0].data, vec![1.0, 1.0]);
        assert!(loaded.model.body.descriptors.iter().any(|b| b.backend == "fpfh"), "the FPFH block stays");
        verify_installed(&store, 7, &done).unwrap_or_else(|e| panic!("the manifest hashes the final artifact: {e}"));
        // The same backend and version again replaces the block.
        let again = store.add_descriptors(&done.model, vec![block("k1", 2.0)]).unwrap_or_else(|e| panic!("{e}"));
        let mine: Vec<_> = again.model.body.descriptors.iter().filter(|b| b.backend == "test-net/model").collect();
        assert_eq!((mine.len(), mine[0].data[0]), (1, 2.0));
        // A backend that cannot take the part: installed anyway, and said so.
        let b = tmp.path().join("b.stl");
        cube_stl(&b, 50.0);
        let failing = |_: &crate::store::ModelBody| Err("too large for the network".to_string());
        let r = InstallRequest { describe: Some(&failing), name: Some("other"), ..req(&b, &p) };
        let mut steps = Vec::new();
        install(&store, &r, &mut |s| steps.push(s.to_owned())).unwrap_or_else(|e| panic!("{e}"));
        assert!(steps.iter().any(|s| s.contains("too large for the network")), "{steps:?}");
    }

    fn small() -> PrepareParams {
        PrepareParams { surface_samples: 2000, ..PrepareParams::default() }
    }

    #[test]
    fn install_update_and_garbage_collection() {
        let tmp = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let store = ModelStore::open(tmp.path().join("store")).unwrap_or_else(|e| panic!("{e}"));
        let (a, b) = (tmp.path().join("a.stl"), tmp.path().join("b.stl"));
        cube_stl(&a, 40.0);
        cube_stl(&b, 60.0);
        let p = small();
        let first = install(&store, &req(&a, &p), &mut |_| {}).unwrap_or_else(|e| panic!("{e}"));
        let m = read_manifest(store.dir()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(m.parts[&7], first);
        verify_installed(&store, 7, &first).unwrap_or_else(|e| panic!("{e}"));
        let second = install(&store, &req(&b, &p), &mut |_| {}).unwrap_or_else(|e| panic!("{e}"));
        assert_ne!(first.model, second.model);
        assert!(!store.path_of(&first.model).exists(), "the old version is collected");
        assert!(store.path_of(&second.model).exists());
        let (table, bad) =
            part_table(&store, &BTreeMap::from([(1, "other".to_string())])).unwrap_or_else(|e| panic!("{e}"));
        assert!(bad.is_empty());
        assert_eq!(table.get(&7), Some(&second.model));
        assert_eq!(table.get(&1).map(String::as_str), Some("other"));
        // A changed artifact is caught.
        let path = store.path_of(&second.model);
        let mut bytes = std::fs::read(&path).expect("read the test fixture");
        let n = bytes.len();
        bytes[n / 2] ^= 1;
        std::fs::write(&path, bytes).expect("write the test fixture");
        let (table, bad) = part_table(&store, &BTreeMap::new()).unwrap_or_else(|e| panic!("{e}"));
        assert!(table.is_empty() && matches!(bad[0].1, InstallError::Tampered { part_id: 7, .. }));
    }

    #[test]
    fn a_failed_install_leaves_the_old_part() {
        let tmp = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let store = ModelStore::open(tmp.path().join("store")).unwrap_or_else(|e| panic!("{e}"));
        let a = tmp.path().join("a.stl");
        cube_stl(&a, 40.0);
        let p = small();
        let first = install(&store, &req(&a, &p), &mut |_| {}).unwrap_or_else(|e| panic!("{e}"));
        let bad = tmp.path().join("bad.stl");
        std::fs::write(&bad, "solid x\nendsolid x\n").expect("write the test fixture");
        assert!(install(&store, &req(&bad, &p), &mut |_| {}).is_err());
        let grasps = tmp.path().join("g.toml");
        std::fs::write(&grasps, "[[grasp]]\nname = 1\n").expect("write the test fixture");
        let r = InstallRequest { grasps: Some(&grasps), ..req(&a, &p) };
        assert!(matches!(install(&store, &r, &mut |_| {}), Err(InstallError::Grasps(_))));
        assert_eq!(read_manifest(store.dir()).unwrap_or_default().parts[&7], first);
        verify_installed(&store, 7, &first).unwrap_or_else(|e| panic!("{e}"));
    }

    #[test]
    fn signatures_are_required_once_a_key_is_trusted() {
        let tmp = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let store = ModelStore::open(tmp.path().join("store")).unwrap_or_else(|e| panic!("{e}"));
        let a = tmp.path().join("a.stl");
        cube_stl(&a, 40.0);
        let (secret, public) = generate_key(&tmp.path().join("vendor")).unwrap_or_else(|e| panic!("{e}"));
        let keys = store.dir().join(TRUSTED_KEYS);
        std::fs::create_dir_all(&keys).expect("write the test fixture");
        std::fs::copy(&public, keys.join("vendor.pub")).expect("write the test fixture");
        let p = small();
        assert!(matches!(install(&store, &req(&a, &p), &mut |_| {}), Err(InstallError::Unsigned { .. })));
        let sig = tmp.path().join("a.sig");
        std::fs::write(&sig, sign(&secret, &a, None).expect("sign")).expect("write the test fixture");
        let r = InstallRequest { signature: Some(&sig), ..req(&a, &p) };
        let ok = install(&store, &r, &mut |_| {}).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(ok.signed_by.as_deref(), Some("vendor.pub"));
        // The mesh changed after signing.
        cube_stl(&a, 41.0);
        assert!(matches!(install(&store, &r, &mut |_| {}), Err(InstallError::BadSignature { .. })));
    }
}
