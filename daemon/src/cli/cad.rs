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
    /// Install (or update) a part for a PLC part id in the field: validate,
    /// prepare, verify, then switch atomically; a running daemon takes it
    /// within a second, without a restart.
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
        "part {} = {} (model {}) installed in {:.2} s{}; a running daemon switches to it within a second",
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
