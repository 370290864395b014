//! `zerobp cad …`: the model store from the command line.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use serde::Serialize;
use zerobp_cad::load::Units;
use zerobp_cad::store::{EXTENSION, ModelStore, PrepareParams, Prepared, Staleness};

#[derive(Debug, Subcommand)]
pub enum CadCommand {
    /// Validate and preprocess mesh files (STL, PLY, OBJ) into the store,
    /// reusing valid cached artifacts.
    Prepare(PrepareArgs),
    /// Describe a prepared model (by name or artifact path) or a mesh file
    /// (prepared on the fly into the store).
    Info(InfoArgs),
    /// List the models in the store and whether each is usable.
    List(ListArgs),
    /// A part's grasps as the daemon resolves them (grasp file or automatic
    /// suction grasps), the orientations they cover and, with --out, a
    /// picture of the part from the six axis views with the grasps drawn.
    Grasps(GraspsArgs),
    /// Install (or update) a part for a PLC part id in the field: validate,
    /// prepare, verify, then switch atomically; a running daemon notices it
    /// within a second and switches once it has loaded it, without a restart.
    Install(InstallArgs),
    /// The installed parts (manifest.json), each verified against its sha256.
    Installed(ListArgs),
    /// Sign a mesh (and its grasp file) for stores that trust a key.
    Sign(SignArgs),
    /// Make an ed25519 key pair for signing installs (PREFIX.key, PREFIX.pub);
    /// put the .pub into the store's trusted-keys/ folder.
    Keygen {
        /// Path prefix of the two files.
        prefix: PathBuf,
    },
}

#[derive(Debug, Args)]
pub struct InstallArgs {
    /// The part's mesh (STL, PLY or OBJ).
    mesh: PathBuf,
    /// The PLC's part id for it.
    #[arg(long)]
    id: u16,
    /// The part's name [default: the file stem].
    #[arg(long)]
    name: Option<String>,
    /// Grasp file (see docs: part.grasps.toml); without it the part gets
    /// automatic suction grasps.
    #[arg(long)]
    grasps: Option<PathBuf>,
    /// Signature from `zerobp cad sign` (required once the store trusts a key).
    #[arg(long)]
    signature: Option<PathBuf>,
    #[arg(long, default_value = "mm")]
    units: Units,
    /// Cache the learned network's model-side backbone features (fp32 and
    /// int8 graphs of this manifest, e.g. models/manifest.json) in the store,
    /// so a daemon with `[estimator] backend = "learned…"` loads the part
    /// without running the backbone.
    #[arg(long)]
    learned_manifest: Option<PathBuf>,
    /// ONNX Runtime library for --learned-manifest (default: ORT_DYLIB_PATH,
    /// then .venv-models, then /usr/local/lib/zerobp).
    #[arg(long)]
    ort_lib: Option<PathBuf>,
    #[command(flatten)]
    store: StoreArg,
}

#[derive(Debug, Args)]
pub struct SignArgs {
    mesh: PathBuf,
    #[arg(long)]
    grasps: Option<PathBuf>,
    /// The secret key (PREFIX.key from `zerobp cad keygen`).
    #[arg(long)]
    key: PathBuf,
    /// Where to write the signature [default: MESH.sig].
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct StoreArg {
    /// Model store directory [default: $ZEROBP_STORE, the systemd
    /// StateDirectory, or ~/.local/share/zerobp/models].
    #[arg(long, env = "ZEROBP_STORE")]
    store: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct PrepareArgs {
    /// Mesh files.
    #[arg(required = true)]
    meshes: Vec<PathBuf>,
    /// Name in the store [default: the file stem]; only with one mesh.
    #[arg(long)]
    name: Option<String>,
    /// Unit the mesh files are written in: mm, cm, m or in.
    #[arg(long, default_value = "mm")]
    units: Units,
    /// Surface samples kept per model.
    #[arg(long, default_value_t = PrepareParams::default().surface_samples)]
    samples: usize,
    /// Symmetry tolerance as a fraction of the diameter: a rotation is a
    /// symmetry when 99 % of the rotated surface lies within it (raise it to
    /// treat fine threads or knurling as round).
    #[arg(long, default_value_t = PrepareParams::default().symmetry.tolerance_frac)]
    symmetry_tolerance: f64,
    #[command(flatten)]
    store: StoreArg,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct InfoArgs {
    /// Model name, artifact path (.zbpm) or mesh file.
    model: String,
    /// Unit of a mesh file given directly.
    #[arg(long, default_value = "mm")]
    units: Units,
    #[command(flatten)]
    store: StoreArg,
    #[arg(long)]
    json: bool,
    /// Also print the evidence of the symmetry detection per principal axis.
    #[arg(long)]
    explain: bool,
}

#[derive(Debug, Args)]
pub struct GraspsArgs {
    /// Mesh file (STL, PLY, OBJ; its grasp file is PART.grasps.toml beside
    /// it), model name in the store or artifact path (.zbpm).
    part: String,
    /// The gripper whose grasps to show: a [[gripper]] of the grasp file, or
    /// "suction" (the daemon's default pick.gripper).
    #[arg(long, default_value = "suction")]
    gripper: String,
    /// Draw the part from the six axis views with its grasps into this PNG.
    #[arg(long, value_name = "PNG")]
    out: Option<PathBuf>,
    /// Unit of a mesh file given directly.
    #[arg(long, default_value = "mm")]
    units: Units,
    /// Largest tilt of the approach from straight down (degrees), for a part
    /// without a grasp file (a grasp file's [approach] wins) [default: 45].
    #[arg(long)]
    max_tilt_deg: Option<f64>,
    #[command(flatten)]
    store: StoreArg,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct ListArgs {
    #[command(flatten)]
    store: StoreArg,
    #[arg(long)]
    json: bool,
}

pub fn run(cmd: CadCommand) -> Result<()> {
    match cmd {
        CadCommand::Prepare(a) => prepare(a),
        CadCommand::Info(a) => info(a),
        CadCommand::List(a) => list(a),
        CadCommand::Grasps(a) => grasps(a),
        CadCommand::Install(a) => install(a),
        CadCommand::Installed(a) => installed(a),
        CadCommand::Sign(a) => {
            let sig = zerobp_cad::install::sign(&a.key, &a.mesh, a.grasps.as_deref())?;
            let out = a.out.clone().unwrap_or_else(|| {
                let mut p = a.mesh.clone().into_os_string();
                p.push(".sig");
                PathBuf::from(p)
            });
            zerobp_cad::store::write_atomic(&out, format!("{sig}\n").as_bytes())
                .with_context(|| format!("cannot write {}", out.display()))?;
            println!("signature of {} written to {}", a.mesh.display(), out.display());
            Ok(())
        }
        CadCommand::Keygen { prefix } => {
            let (secret, public) = zerobp_cad::install::generate_key(&prefix)?;
            println!("secret key {} (keep it off the cell), public key {}", secret.display(), public.display());
            println!("trust it on a cell: copy {} into <store>/trusted-keys/", public.display());
            Ok(())
        }
    }
}

/// The learned network's graphs of `manifest` at both precisions, for
/// caching backbone features at install time.
fn learned_graphs(manifest: &Path, ort_lib: Option<&Path>) -> Result<Vec<zerobp_learned::PacGraphs>> {
    let options = zerobp_learned::SessionOptions::default();
    [zerobp_learned::Precision::Fp32, zerobp_learned::Precision::Int8]
        .into_iter()
        .map(|p| {
            zerobp_learned::PacGraphs::open(manifest, p, ort_lib, &options)
                .with_context(|| format!("--learned-manifest {} ({p:?} graphs)", manifest.display()))
        })
        .collect()
}

fn install(a: InstallArgs) -> Result<()> {
    let store = open_store(&a.store)?;
    let params = PrepareParams::default();
    let graphs = match &a.learned_manifest {
        Some(m) => learned_graphs(m, a.ort_lib.as_deref())?,
        None => Vec::new(),
    };
    let describe = |body: &zerobp_cad::store::ModelBody| -> Result<Vec<zerobp_cad::store::DescriptorBlock>, String> {
        let mut blocks = Vec::new();
        for g in &graphs {
            let m = zerobp_learned::LearnedModel::new(
                g,
                &body.samples.points,
                &body.samples.normals,
                body.diameter_m,
                &zerobp_learned::LearnedParams::default(),
            )
            .map_err(|e| e.to_string())?;
            blocks.extend(m.descriptor_blocks());
        }
        Ok(blocks)
    };
    let req = zerobp_cad::install::InstallRequest {
        describe: if graphs.is_empty() { None } else { Some(&describe) },
        mesh: &a.mesh,
        part_id: a.id,
        name: a.name.as_deref(),
        grasps: a.grasps.as_deref(),
        signature: a.signature.as_deref(),
        units: a.units,
        params: &params,
    };
    let t = Instant::now();
    let done = zerobp_cad::install::install(&store, &req, &mut |step| {
        eprintln!("[{:5.2} s] {step}", t.elapsed().as_secs_f64())
    })
    .with_context(|| format!("installing {} as part {} (nothing was changed)", a.mesh.display(), a.id))?;
    println!(
        "part {} = {} (model {}) installed in {:.2} s{}; a running daemon notices it within a second and switches once it has loaded it",
        a.id,
        done.name,
        done.model,
        t.elapsed().as_secs_f64(),
        done.signed_by.map(|k| format!(", signature verified with {k}")).unwrap_or_default()
    );
    Ok(())
}

fn installed(a: ListArgs) -> Result<()> {
    let store = open_store(&a.store)?;
    let manifest = zerobp_cad::install::read_manifest(store.dir())?;
    let mut rows = Vec::new();
    for (id, p) in &manifest.parts {
        let check = zerobp_cad::install::verify_installed(&store, *id, p);
        rows.push(serde_json::json!({
            "part_id": id, "name": p.name, "model": p.model, "ok": check.is_ok(),
            "problem": check.err().map(|e| e.to_string()), "signed_by": p.signed_by,
            "original": p.original, "installed_unix_s": p.installed_unix_s,
        }));
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else if rows.is_empty() {
        println!("no installed parts in {}", store.dir().display());
    } else {
        for r in &rows {
            println!(
                "part {:>5}  {:<20} {:<28} {}",
                r["part_id"],
                r["name"].as_str().unwrap_or(""),
                r["model"].as_str().unwrap_or(""),
                r["problem"].as_str().map(|p| format!("DAMAGED: {p}")).unwrap_or_else(|| "ok".into())
            );
        }
    }
    Ok(())
}

fn open_store(arg: &StoreArg) -> Result<ModelStore> {
    let dir = crate::paths::resolve_store(arg.store.clone());
    Ok(ModelStore::open(&dir)?)
}

fn prepare(a: PrepareArgs) -> Result<()> {
    if a.name.is_some() && a.meshes.len() > 1 {
        bail!("--name can only be used with a single mesh ({} given)", a.meshes.len());
    }
    let store = open_store(&a.store)?;
    if !(a.symmetry_tolerance > 0.0 && a.symmetry_tolerance < 0.5) {
        bail!("--symmetry-tolerance must be in (0, 0.5), got {}", a.symmetry_tolerance);
    }
    if a.samples < 100 {
        bail!("--samples must be at least 100, got {}", a.samples);
    }
    let mut params = PrepareParams { surface_samples: a.samples, ..PrepareParams::default() };
    params.symmetry.tolerance_frac = a.symmetry_tolerance;
    let mut failed = 0;
    let mut summaries = Vec::new();
    for mesh in &a.meshes {
        let t = Instant::now();
        match store.prepare(mesh, a.name.as_deref(), a.units, &params) {
            Ok(p) => {
                let s = Summary::of(&p, t.elapsed().as_secs_f64());
                if !a.json {
                    print!("{}", s.text());
                }
                summaries.push(s);
            }
            Err(e) => {
                // Keep going: one bad file must not stop a batch.
                eprintln!("error: {:#}", anyhow::Error::from(e).context(format!("preparing {}", mesh.display())));
                failed += 1;
            }
        }
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summaries)?);
    }
    if failed > 0 {
        bail!("{failed} of {} meshes could not be prepared", a.meshes.len());
    }
    Ok(())
}

fn info(a: InfoArgs) -> Result<()> {
    let store = open_store(&a.store)?;
    let t = Instant::now();
    let path = Path::new(&a.model);
    let prepared = if path.extension().and_then(|e| e.to_str()) == Some(EXTENSION) {
        let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        let name = path.file_stem().and_then(|s| s.to_str()).context("artifact path has no file name")?;
        ModelStore::open(dir)?.load(name, None)?
    } else if path.is_file() {
        // Show the artifact already made from this very file, whatever its
        // parameters; prepare it with the defaults otherwise.
        let sha = zerobp_cad::load::sha256_hex(
            &std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?,
        );
        let name = zerobp_cad::store::default_name(path);
        match store.load(&name, None) {
            Ok(p) if p.model.header.source_sha256 == sha && p.model.header.units == a.units => p,
            _ => store.prepare(path, None, a.units, &PrepareParams::default())?,
        }
    } else {
        store.load(&a.model, None)?
    };
    let s = Summary::of(&prepared, t.elapsed().as_secs_f64());
    if a.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        print!("{}", s.text());
    }
    if a.explain {
        let mesh = prepared.model.body.mesh()?;
        let (tolerance, axes) =
            zerobp_core::geometry::symmetry::explain_symmetries(&mesh, &prepared.model.header.params.symmetry);
        println!(
            "symmetry evidence ({:.0}th-percentile deviation of rotated surface samples; tolerance {:.3} mm)",
            prepared.model.header.params.symmetry.quantile * 100.0,
            tolerance * 1e3
        );
        for e in axes {
            let orders: Vec<String> = e.best_orders.iter().map(|(n, d)| format!("{n}-fold {:.3}", d * 1e3)).collect();
            println!(
                "  axis ({:+.3}, {:+.3}, {:+.3})  moment {:.1} mm²  continuous {:.3} mm  best: {} mm",
                e.axis.x,
                e.axis.y,
                e.axis.z,
                e.moment_m2 * 1e6,
                e.continuous_deviation_m * 1e3,
                orders.join(", ")
            );
        }
        // The twins the pipeline judges each pose against: rotations that
        // map most of the surface onto itself without being symmetries.
        let view = crate::parts::prepared_view(&prepared.model.body, Some(&mesh));
        let (twins, cached) = zerobp_pipeline::part::twins_of(&view, &zerobp_pipeline::PipelineParams::default().twins);
        let from = if cached {
            "cached in the artifact"
        } else {
            "searched now: not cached in this artifact; `zerobp cad prepare` caches them (for an installed part, `zerobp cad install` again)"
        };
        println!("near-symmetric twins judged per pose: {} ({from})", twins.len());
        for t in twins {
            let w = t.rotation.scaled_axis();
            let angle = w.norm();
            let axis = if angle > 0.0 { w / angle } else { w };
            println!("  {:.1}° about ({:+.3}, {:+.3}, {:+.3})", angle.to_degrees(), axis.x, axis.y, axis.z);
        }
    }
    Ok(())
}

fn list(a: ListArgs) -> Result<()> {
    let store = open_store(&a.store)?;
    let entries = store.list()?;
    #[derive(Serialize)]
    struct Row {
        name: String,
        path: PathBuf,
        bytes: u64,
        usable: bool,
        problem: Option<String>,
        source_matches: Option<bool>,
        diameter_mm: Option<f64>,
        symmetry: Option<String>,
    }
    let rows: Vec<Row> = entries
        .into_iter()
        .map(|e| Row {
            usable: e.status.is_ok(),
            problem: e.status.as_ref().err().map(|s| s.to_string()),
            diameter_mm: e.status.as_ref().ok().map(|m| m.body.diameter_m * 1000.0),
            symmetry: e.status.as_ref().ok().map(|m| m.body.symmetries.summary()),
            name: e.name,
            path: e.path,
            bytes: e.bytes,
            source_matches: e.source_matches,
        })
        .collect();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    println!("store {}", store.dir().display());
    if rows.is_empty() {
        println!("  (empty: add models with `zerobp cad prepare <mesh>`)");
    }
    for r in rows {
        let state = match (&r.problem, r.source_matches) {
            (Some(p), _) => format!("UNUSABLE: {p}"),
            (None, Some(true)) => "ok".into(),
            (None, _) => "ok (source missing or changed: rebuilt on next load if it changed)".into(),
        };
        println!(
            "  {:<16} {:>9.1} mm  {:>8} KiB  {:<44} {state}",
            r.name,
            r.diameter_mm.unwrap_or(f64::NAN),
            r.bytes / 1024,
            r.symmetry.unwrap_or_default()
        );
    }
    Ok(())
}

/// What `prepare` and `info` report about a model.
#[derive(Debug, Serialize)]
struct Summary {
    name: String,
    artifact: PathBuf,
    artifact_bytes: u64,
    source: PathBuf,
    source_sha256: String,
    units: Units,
    /// "cache hit" or why the artifact was (re)built.
    cache: String,
    seconds: f64,
    vertices: usize,
    triangles: usize,
    area_cm2: f64,
    size_mm: [f64; 3],
    diameter_mm: f64,
    symmetry: String,
    continuous_axes: usize,
    discrete_symmetries: usize,
    surface_samples: usize,
    stages: Vec<StageSummary>,
    /// Cached descriptor blocks: "backend (version…): rows × dim, stage s".
    descriptors: Vec<String>,
}

#[derive(Debug, Serialize)]
struct StageSummary {
    voxel_mm: f64,
    points: usize,
    neighbour_limit: usize,
    neighbour_count_p80: usize,
}

impl Summary {
    fn of(p: &Prepared, seconds: f64) -> Self {
        let h = &p.model.header;
        let b = &p.model.body;
        let size = b.aabb.size() * 1000.0;
        Self {
            name: h.name.clone(),
            artifact: p.path.clone(),
            artifact_bytes: p.artifact_bytes,
            source: h.source_path.clone(),
            source_sha256: h.source_sha256.clone(),
            units: h.units,
            cache: match &p.rebuilt {
                None => "cache hit".into(),
                Some(Staleness::Missing) => "built".into(),
                Some(reason) => format!("rebuilt: {reason}"),
            },
            seconds,
            vertices: b.vertices.len(),
            triangles: b.triangles.len(),
            area_cm2: b.area_m2 * 1e4,
            size_mm: [size.x, size.y, size.z],
            diameter_mm: b.diameter_m * 1000.0,
            symmetry: b.symmetries.summary(),
            continuous_axes: b.symmetries.continuous.len(),
            discrete_symmetries: b.symmetries.discrete.len(),
            surface_samples: b.samples.points.len(),
            stages: b
                .pyramid
                .stages
                .iter()
                .map(|s| StageSummary {
                    voxel_mm: s.voxel_m * 1000.0,
                    points: s.points.len(),
                    neighbour_limit: s.neighbours.width,
                    neighbour_count_p80: s.neighbour_counts_p80,
                })
                .collect(),
            descriptors: b
                .descriptors
                .iter()
                .map(|d| {
                    let v: String = d.backend_version.chars().take(12).collect();
                    format!("{} ({v}…): {} × {}, stage {}", d.backend, d.rows, d.dim, d.stage)
                })
                .collect(),
        }
    }

    fn text(&self) -> String {
        let mut s = format!(
            "model     {}  ({}, {:.2} s)\n\
             source    {}  [{}]  sha256 {:.16}…\n\
             mesh      {} vertices, {} triangles, area {:.1} cm²\n\
             size      {:.1} × {:.1} × {:.1} mm, diameter {:.2} mm\n\
             symmetry  {}\n\
             samples   {} surface points with normals\n",
            self.name,
            self.cache,
            self.seconds,
            self.source.display(),
            self.units,
            self.source_sha256,
            self.vertices,
            self.triangles,
            self.area_cm2,
            self.size_mm[0],
            self.size_mm[1],
            self.size_mm[2],
            self.diameter_mm,
            self.symmetry,
            self.surface_samples,
        );
        for (i, st) in self.stages.iter().enumerate() {
            s += &format!(
                "pyramid   stage {i}: voxel {:.2} mm, {} points, neighbours ≤ {} (p80 {})\n",
                st.voxel_mm, st.points, st.neighbour_limit, st.neighbour_count_p80
            );
        }
        for d in &self.descriptors {
            s += &format!("cached    {d}\n");
        }
        s += &format!("artifact  {} ({} KiB)\n\n", self.artifact.display(), self.artifact_bytes / 1024);
        s
    }
}

/// A part for `cad grasps`: its mesh, surface samples and symmetries, and
/// where the daemon looks for its grasp file.
struct GraspPart {
    name: String,
    mesh: zerobp_core::geometry::mesh::TriMesh,
    body: zerobp_cad::store::ModelBody,
    grasp_files: Vec<PathBuf>,
}

/// `part` as a mesh file (prepared on the fly, not stored), an artifact
/// path or a model of the store.
fn grasp_part(a: &GraspsArgs) -> Result<GraspPart> {
    use zerobp_cad::grasps::grasp_file_path;
    let path = Path::new(&a.part);
    let from_store = |store: &ModelStore, name: &str| -> Result<GraspPart> {
        let prepared = store.load(name, None)?;
        let source = prepared.model.header.source_path.clone();
        let body = prepared.model.body;
        let mesh = body.mesh().with_context(|| format!("the mesh of model '{name}'"))?;
        // As the daemon: beside the artifact, then beside the CAD file.
        let grasp_files = vec![grasp_file_path(&store.path_of(name)), grasp_file_path(&source)];
        Ok(GraspPart { name: name.to_string(), mesh, body, grasp_files })
    };
    if path.extension().and_then(|e| e.to_str()) == Some(EXTENSION) {
        let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        let name = path.file_stem().and_then(|s| s.to_str()).context("artifact path has no file name")?;
        return from_store(&ModelStore::open(dir)?, name);
    }
    if path.is_file() {
        let mesh = zerobp_cad::load::load_mesh(path, a.units)
            .with_context(|| format!("cannot load the mesh {}", path.display()))?
            .mesh;
        let body = zerobp_cad::store::prepare_body(&mesh, &PrepareParams::default())
            .with_context(|| format!("preparing {}", path.display()))?;
        let name = zerobp_cad::store::default_name(path);
        return Ok(GraspPart { name, mesh, body, grasp_files: vec![grasp_file_path(path)] });
    }
    let mesh_like = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| ["stl", "ply", "obj"].contains(&e.to_ascii_lowercase().as_str()));
    if mesh_like || path.components().count() > 1 {
        bail!("{}: no such file", path.display());
    }
    from_store(&open_store(&a.store)?, &a.part)
}

/// What `cad grasps` reports (millimetres, degrees).
#[derive(Debug, Serialize)]
struct GraspsReport {
    part: String,
    diameter_mm: f64,
    symmetry: String,
    /// The grasp file's path, or "automatic suction grasps".
    from: String,
    gripper: GripperReport,
    approach: ApproachReport,
    continuous_steps: usize,
    grasps: Vec<GraspRow>,
    /// The grasps with their copies over the part's symmetries, less the
    /// cups off the surface (as the daemon serves them).
    expanded_grasps: usize,
    /// The fraction of part orientations with a grasp within the tilt limit
    /// of straight down.
    orientation_coverage: f64,
    picture: Option<PathBuf>,
}

#[derive(Debug, Serialize)]
struct GripperReport {
    name: String,
    /// "suction" or "parallel-jaw".
    kind: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    radius_mm: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    length_mm: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    max_opening_mm: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    finger_mm: Option<[f64; 3]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    palm_mm: Option<[f64; 3]>,
}

#[derive(Debug, Serialize)]
struct ApproachReport {
    max_tilt_deg: f64,
    wall_clearance_mm: f64,
    approach_distance_mm: f64,
    /// "grasp file" or "--max-tilt-deg".
    set_by: &'static str,
}

#[derive(Debug, Serialize)]
struct GraspRow {
    /// 1, 2, … as drawn in the picture.
    number: usize,
    name: String,
    priority: u32,
    /// The tool centre point in the model frame.
    tcp_mm: [f64; 3],
    /// The direction the gripper moves in (unit vector, model frame).
    approach: [f64; 3],
    /// The gripper's x (the jaws' closing axis), model frame.
    closing: [f64; 3],
    #[serde(skip_serializing_if = "Option::is_none")]
    cup_radius_mm: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    opening_mm: Option<f64>,
}

fn grasps(a: GraspsArgs) -> Result<()> {
    use zerobp_core::grasp::{ApproachLimits, GripperShape, PickModel, orientation_coverage};
    let max_tilt_deg = a.max_tilt_deg.unwrap_or(ApproachLimits::default().max_tilt_rad.to_degrees());
    if !(max_tilt_deg.is_finite() && max_tilt_deg > 0.0 && max_tilt_deg <= 180.0) {
        bail!("--max-tilt-deg must be in (0, 180], got {max_tilt_deg}");
    }
    let part = grasp_part(&a)?;
    let file = crate::parts::find_grasp_file(&part.grasp_files)?;
    let g = crate::parts::resolve_grasps(
        file.as_ref(),
        &a.gripper,
        &part.body.samples.points,
        &part.body.samples.normals,
        &part.body.symmetries,
        &crate::parts::OwnCup::default(),
        ApproachLimits { max_tilt_rad: max_tilt_deg.to_radians(), ..ApproachLimits::default() },
    )
    .with_context(|| format!("grasps of {} for gripper '{}'", part.name, a.gripper))?;
    if let (Some(deg), Some((_, path))) = (a.max_tilt_deg, &file)
        && (deg - g.approach.max_tilt_rad.to_degrees()).abs() > 1e-9
    {
        tracing::warn!(
            "--max-tilt-deg {deg} ignored: the grasp file {} sets the approach limits (max tilt {:.1}°)",
            path.display(),
            g.approach.max_tilt_rad.to_degrees()
        );
    }
    // Expanded over the symmetries and thinned as the daemon serves them.
    let mut pick = PickModel::new(
        &g.grasps,
        &part.body.symmetries,
        g.continuous_steps,
        g.approach,
        part.body.samples.points.clone(),
    )
    .with_context(|| format!("grasps of {}", part.name))?;
    crate::parts::drop_unsupported_cups(&mut pick, &g.gripper, &part.name);
    let expanded = pick.grasps();
    let coverage = orientation_coverage(expanded, g.approach.max_tilt_rad, 500);
    let mm = |v: f64| v * 1000.0;
    let gripper = match g.gripper.shape {
        GripperShape::Suction { radius_m, length_m } => GripperReport {
            name: g.gripper.name.clone(),
            kind: "suction",
            radius_mm: Some(mm(radius_m)),
            length_mm: Some(mm(length_m)),
            max_opening_mm: None,
            finger_mm: None,
            palm_mm: None,
        },
        GripperShape::ParallelJaw { max_opening_m, finger_m, palm_m } => GripperReport {
            name: g.gripper.name.clone(),
            kind: "parallel-jaw",
            radius_mm: None,
            length_mm: None,
            max_opening_mm: Some(mm(max_opening_m)),
            finger_mm: Some(finger_m.map(mm)),
            palm_mm: Some(palm_m.map(mm)),
        },
    };
    let rows: Vec<GraspRow> = g
        .grasps
        .iter()
        .enumerate()
        .map(|(i, x)| {
            let t = x.model_from_grasp.translation.vector * 1000.0;
            let d = x.approach_in_model();
            let c = x.model_from_grasp.rotation * nalgebra::Vector3::x();
            let (cup_radius_mm, opening_mm) = match g.gripper.shape {
                GripperShape::Suction { radius_m, .. } => (Some(mm(radius_m)), None),
                GripperShape::ParallelJaw { max_opening_m, .. } => {
                    (None, Some(mm(x.opening_m.unwrap_or(max_opening_m).min(max_opening_m))))
                }
            };
            GraspRow {
                number: i + 1,
                name: x.name.clone(),
                priority: x.priority,
                tcp_mm: [t.x, t.y, t.z],
                approach: [d.x, d.y, d.z],
                closing: [c.x, c.y, c.z],
                cup_radius_mm,
                opening_mm,
            }
        })
        .collect();
    if let Some(out) = &a.out {
        if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("cannot create the folder {}", dir.display()))?;
        }
        crate::overlay::grasp_views(&part.mesh, &g.gripper, &g.grasps)
            .save_with_format(out, image::ImageFormat::Png)
            .with_context(|| format!("cannot write the picture {}", out.display()))?;
    }
    let report = GraspsReport {
        part: part.name,
        diameter_mm: mm(part.body.diameter_m),
        symmetry: part.body.symmetries.summary(),
        from: g.from,
        gripper,
        approach: ApproachReport {
            max_tilt_deg: g.approach.max_tilt_rad.to_degrees(),
            wall_clearance_mm: mm(g.approach.wall_clearance_m),
            approach_distance_mm: mm(g.approach.approach_distance_m),
            set_by: if file.is_some() { "grasp file" } else { "--max-tilt-deg" },
        },
        continuous_steps: g.continuous_steps,
        grasps: rows,
        expanded_grasps: expanded.len(),
        orientation_coverage: coverage,
        picture: a.out.clone(),
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.text(file.is_none().then(|| part.grasp_files[0].as_path())));
    }
    Ok(())
}

impl GraspsReport {
    /// The report as text; `missing_file`: where a grasp file would go when
    /// the part has none.
    fn text(&self, missing_file: Option<&Path>) -> String {
        let r = &self.gripper;
        let shape = match r.kind {
            "suction" => format!(
                "suction cup, radius {:.1} mm, length {:.1} mm",
                r.radius_mm.unwrap_or(f64::NAN),
                r.length_mm.unwrap_or(f64::NAN)
            ),
            _ => {
                let f = r.finger_mm.unwrap_or([f64::NAN; 3]);
                format!(
                    "parallel jaw, opening up to {:.1} mm, fingers {:.1} × {:.1} × {:.1} mm",
                    r.max_opening_mm.unwrap_or(f64::NAN),
                    f[0],
                    f[1],
                    f[2]
                )
            }
        };
        let ap = &self.approach;
        let mut s = format!(
            "part      {}  (diameter {:.1} mm, symmetry {})\n\
             grasps    {}\n\
             gripper   {}: {shape}\n\
             approach  max tilt {:.1}°, wall clearance {:.1} mm, approach distance {:.1} mm ({})\n",
            self.part,
            self.diameter_mm,
            self.symmetry,
            self.from,
            r.name,
            ap.max_tilt_deg,
            ap.wall_clearance_mm,
            ap.approach_distance_mm,
            if ap.set_by == "grasp file" { "from the grasp file" } else { "--max-tilt-deg; no grasp file" },
        );
        if self.grasps.is_empty() {
            s += "          none";
            if let Some(p) = missing_file {
                s += &format!(": no patch the cup seals on; give the part a grasp file ({})", p.display());
            }
            s += "\n";
        } else {
            let last = if r.kind == "suction" { "cup r (mm)" } else { "opening (mm)" };
            s += &format!(
                "  {:>3}  {:<16} {:>4}  {:<27}  {:<24}  {last}\n",
                "#", "name", "prio", "TCP x, y, z (mm)", "approach (unit)"
            );
            for g in &self.grasps {
                let [x, y, z] = g.tcp_mm;
                // Rounded first, so that no "-0.000" shows.
                let [ax, ay, az] = g.approach.map(|v| (v * 1000.0).round() / 1000.0 + 0.0);
                s += &format!(
                    "  {:>3}  {:<16} {:>4}  ({x:>7.2}, {y:>7.2}, {z:>7.2})  ({ax:>+6.3}, {ay:>+6.3}, {az:>+6.3})  {:>6.1}\n",
                    g.number,
                    g.name,
                    g.priority,
                    g.cup_radius_mm.or(g.opening_mm).unwrap_or(f64::NAN),
                );
            }
        }
        s += &format!(
            "coverage  {:.1} % of part orientations have a grasp within {:.0}° of straight down \
             ({} grasp{} counting symmetric copies)\n",
            self.orientation_coverage * 100.0,
            ap.max_tilt_deg,
            self.expanded_grasps,
            if self.expanded_grasps == 1 { "" } else { "s" },
        );
        if let Some(p) = &self.picture {
            s += &format!("picture   {}\n", p.display());
        }
        s
    }
}
