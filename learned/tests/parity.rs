//! Rust + ort against the golden I/O of the Python export (models/IO.md,
//! "Golden I/O": `backbone_scene`, `pa_layer1`, `pa_layer2`, `pa_layer3`,
//! `fine_scene`): fp32 within max |Δ| / max(1, max |ref|) ≤ 2e-4 on the
//! real rows, every PA layer's golden outputs far from the other layers'
//! graphs (so a swapped layer fails); int8 against fp32 on the same inputs
//! within the measured bounds below; and the whole learned registration on
//! the golden pair's padded inputs running end to end.
//!
//! Artifacts: the committed `models/manifest.json` + `models/golden/io/`,
//! else `target/learned-dev/` (learned/export-dev.sh), else the test prints
//! SKIPPED with the fix. ONNX Runtime missing = failure with the fix,
//! unless `ZEROBP_SKIP_ORT=1` (then SKIPPED).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;
use zerobp_learned::{Input, PacGraphs, Precision, SessionOptions, locate_library};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// (manifest, golden dir) of the first complete artifact set.
fn artifacts() -> Option<(PathBuf, PathBuf)> {
    let r = root();
    let sets = [
        (
            std::env::var_os("ZEROBP_LEARNED_MANIFEST").map(PathBuf::from),
            std::env::var_os("ZEROBP_LEARNED_GOLDEN").map(PathBuf::from),
        ),
        (Some(r.join("models/manifest.json")), Some(r.join("models/golden/io"))),
        (Some(r.join("target/learned-dev/artifacts/manifest.json")), Some(r.join("target/learned-dev/golden"))),
    ];
    sets.into_iter().find_map(|(m, g)| {
        let (m, g) = (m?, g?);
        (m.is_file() && g.join("golden.json").is_file()).then_some((m, g))
    })
}

/// The graphs at `precision`, or None when the test must be skipped.
fn open(precision: Precision) -> Option<(PacGraphs, PathBuf)> {
    let Some((manifest, golden)) = artifacts() else {
        println!(
            "SKIPPED: no exported network (models/manifest.json + models/golden/io/golden.json, or \
             target/learned-dev from learned/export-dev.sh)"
        );
        return None;
    };
    if let Err(e) = locate_library(None) {
        if std::env::var("ZEROBP_SKIP_ORT").is_ok_and(|v| v == "1") {
            println!("SKIPPED (ZEROBP_SKIP_ORT=1): {e}");
            return None;
        }
        panic!("{e}\n(set ZEROBP_SKIP_ORT=1 to skip the ONNX Runtime tests)");
    }
    let graphs = PacGraphs::open(&manifest, precision, None, &SessionOptions::default())
        .unwrap_or_else(|e| panic!("opening {}: {e}", manifest.display()));
    println!("artifacts: {} ({precision:?})", manifest.display());
    Some((graphs, golden))
}

struct Golden {
    index: Value,
    dir: PathBuf,
}

impl Golden {
    fn load(dir: &Path) -> Self {
        let text = std::fs::read_to_string(dir.join("golden.json")).expect("golden.json");
        Self { index: serde_json::from_str(&text).expect("golden.json parses"), dir: dir.to_path_buf() }
    }

    fn raw(&self, spec: &Value) -> Vec<u8> {
        std::fs::read(self.dir.join(spec["file"].as_str().expect("file"))).expect("golden tensor")
    }

    fn f32s(&self, spec: &Value) -> Vec<f32> {
        self.raw(spec).chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
    }

    fn input(&self, spec: &Value) -> Input {
        if spec["dtype"] == "int64" {
            let raw = self.raw(spec);
            let v = if spec["stored"] == "int32" {
                raw.chunks_exact(4).map(|c| i64::from(i32::from_le_bytes([c[0], c[1], c[2], c[3]]))).collect()
            } else {
                raw.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes"))).collect()
            };
            Input::I64(v)
        } else {
            Input::F32(self.f32s(spec))
        }
    }

    fn real(&self, side: &str, stage: usize) -> usize {
        self.index["real"][side][stage].as_u64().expect("real") as usize
    }

    /// The `inputs` or `outputs` object of one graph; a golden set without
    /// the graph is a failure (older exports wrote only `pa_layer1`).
    fn specs(&self, graph: &str, kind: &str) -> &serde_json::Map<String, Value> {
        self.index["graphs"][graph][kind].as_object().unwrap_or_else(|| {
            panic!(
                "{}: no {kind} of {graph} (re-export with zerobp_pac.export, or add PA layers 2.. to an older set \
                 with `python -m zerobp_pac.golden_pa`, see models/IO.md)",
                self.dir.join("golden.json").display()
            )
        })
    }

    fn inputs(&self, graph: &str) -> Vec<(String, Input)> {
        self.specs(graph, "inputs").iter().map(|(k, spec)| (k.clone(), self.input(spec))).collect()
    }

    /// (name, reference, real rows, row width) of every output.
    fn outputs(&self, graph: &str) -> Vec<(String, Vec<f32>, usize, usize)> {
        self.specs(graph, "outputs")
            .iter()
            .map(|(k, spec)| {
                let shape: Vec<usize> = spec["shape"]
                    .as_array()
                    .expect("shape")
                    .iter()
                    .map(|v| v.as_u64().expect("dim") as usize)
                    .collect();
                (k.clone(), self.f32s(spec), shape[0], shape.iter().skip(1).product())
            })
            .collect()
    }

    /// Real rows (and, for `sim`, real columns) of one output. Every
    /// compared output must be listed: an empty block would compare nothing.
    fn real_block(&self, graph: &str, output: &str) -> (usize, Option<usize>) {
        let pa = graph.starts_with("pa_layer");
        match (graph, output) {
            ("backbone_scene", "feats_f") | ("fine_scene", "desc_f") => (self.real("scene", 0), None),
            ("backbone_scene", "feats_c" | "desc_c") => (self.real("scene", 2), None),
            (_, "feats_s_out") if pa => (self.real("scene", 2), None),
            (_, "feats_o_out") if pa => (self.real("model", 2), None),
            (_, "sim") if pa => (self.real("scene", 2), Some(self.real("model", 2))),
            _ => panic!("no real block for {graph}.{output}"),
        }
    }
}

fn run(graphs: &PacGraphs, golden: &Golden, graph: &str) -> BTreeMap<String, Vec<f32>> {
    run_on_inputs_of(graphs, golden, graph, graph)
}

/// Runs `graph` on the golden inputs of `inputs_of` (the same graph, or for
/// the negative control another PA layer with the same I/O).
fn run_on_inputs_of(graphs: &PacGraphs, golden: &Golden, graph: &str, inputs_of: &str) -> BTreeMap<String, Vec<f32>> {
    let inputs = golden.inputs(inputs_of);
    let named: Vec<(&str, Input)> = inputs.iter().map(|(k, v)| (k.as_str(), v.clone())).collect();
    graphs.run(graph, named).unwrap_or_else(|e| panic!("{graph}: {e}"))
}

/// Entries of the real block of a `rows × width` matrix.
fn block(v: &[f32], width: usize, rows: usize, cols: Option<usize>) -> Vec<f32> {
    (0..rows).flat_map(|r| v[r * width..r * width + cols.unwrap_or(width)].iter().copied()).collect()
}

/// max |Δ| / max(1, max |ref|) over the real block (models/IO.md).
fn relative_error(reference: &[f32], got: &[f32], width: usize, rows: usize, cols: Option<usize>) -> (f64, f64) {
    let r = block(reference, width, rows, cols);
    let g = block(got, width, rows, cols);
    assert!(!r.is_empty(), "empty real block");
    let max_ref = r.iter().fold(0f64, |m, &x| m.max(f64::from(x).abs()));
    let max_d = r.iter().zip(&g).fold(0f64, |m, (a, b)| m.max(f64::from(a - b).abs()));
    (max_d / max_ref.max(1.0), max_d)
}

/// The fp32 bound of models/IO.md, "Golden I/O".
const FP32_REL: f64 = 2e-4;

const PA_LAYERS: [&str; 3] = ["pa_layer1", "pa_layer2", "pa_layer3"];
const GRAPHS: [&str; 5] = ["backbone_scene", "pa_layer1", "pa_layer2", "pa_layer3", "fine_scene"];

/// int8 bounds, measured on two exports (static int8 / dyn8):
/// - models/artifacts, 2800 iterations, 24 calibration pairs: backbone
///   coarse features cosine 0.927 / 0.910, backbone fine features
///   0.617 / 0.598; PA features ≥ 0.998, PA sim max |Δ| 0.022 / 0.002,
///   fine descriptors 0.998 / 1.000;
/// - target/learned-dev, 1600 iterations, 6 pairs: 0.939 / 0.940,
///   0.737 / 0.665; PA ≥ 0.999, sim 0.015 / 0.001, fine 0.997 / 1.000;
/// - the shipped step-4400 models/artifacts on the golden pair: PA layers
///   1 / 2 / 3 features ≥ 0.998 / 0.999, sim max |Δ| int8
///   0.026 / 0.015 / 0.017, dyn8 0.005 / 0.010 / 0.004; fine descriptors
///   0.996 / 1.000.
///
/// The backbone (KPConv gathers + GroupNorm between the quantized MatMuls)
/// is where int8 loses accuracy; the committed manifest now ships no
/// quantized backbone (`quantized: none shipped`), so int8/dyn8 run it fp32
/// (cosine 1) and these backbone bounds only bind older exports.
fn min_cosine(graph: &str, output: &str) -> f64 {
    match (graph, output) {
        ("backbone_scene", "feats_f") => 0.50,
        ("backbone_scene", _) => 0.85,
        _ => 0.99,
    }
}
const SIM_MAX_ABS: f32 = 0.05;

#[test]
fn fp32_matches_the_golden_outputs() {
    let Some((graphs, dir)) = open(Precision::Fp32) else { return };
    let golden = Golden::load(&dir);
    let mut worst = 0f64;
    for graph in GRAPHS {
        let got = run(&graphs, &golden, graph);
        for (name, reference, _, width) in golden.outputs(graph) {
            let (rows, cols) = golden.real_block(graph, &name);
            let (rel, max_d) = relative_error(&reference, &got[&name], width, rows, cols);
            println!("fp32 {graph}.{name}: max |Δ| = {max_d:.3e}, relative {rel:.3e} over {rows} real rows");
            assert!(rel <= FP32_REL, "{graph}.{name}: relative error {rel:e} > {FP32_REL:e}");
            worst = worst.max(rel);
        }
    }
    println!("fp32 worst relative error {worst:.3e} (bound {FP32_REL:e})");
}

/// The shipped graphs take any row count (IO.md, "Row padding"): the
/// golden inputs cut to their real rows rounded up to the host's bucket
/// (the pad index rewritten to the rows fed) give the golden outputs on the
/// real rows, and the fine graph embeds a subset of rows as it embeds them
/// among all, which is what the host feeds it.
#[test]
fn the_graphs_take_the_rows_the_host_feeds() {
    let Some((graphs, dir)) = open(Precision::Fp32) else { return };
    assert!(graphs.manifest.dynamic_rows, "the shipped manifest has rows \"dynamic\"");
    let golden = Golden::load(&dir);
    let bucket = |n: usize| n.div_ceil(zerobp_learned::register::ROW_BUCKET) * zerobp_learned::register::ROW_BUCKET;
    let scene = |s: usize| golden.real("scene", s);
    let (fixed, cut) = {
        let f = &graphs.manifest.sizes.scene;
        ([f[0], f[1], f[2]], [bucket(scene(0)), bucket(scene(1)), bucket(scene(2))])
    };
    assert!(cut.iter().zip(&fixed).all(|(c, f)| c < f), "the golden pair fills the fixed sizes: nothing is cut");
    let mut outs = Vec::new();
    for graph in GRAPHS {
        let pa = graph.starts_with("pa_layer");
        let model2 = bucket(golden.real("model", 2));
        let inputs: Vec<(String, Input)> = golden
            .inputs(graph)
            .into_iter()
            .map(|(name, input)| {
                // (the stage whose rows it has, the stage it indexes) of a backbone input.
                let stages = |n: &str| match n {
                    "points0" | "normals0" => (0, None),
                    "points1" => (1, None),
                    "points2" => (2, None),
                    "neigh0" => (0, Some(0)),
                    "neigh1" => (1, Some(1)),
                    "neigh2" => (2, Some(2)),
                    "pool1" => (1, Some(0)),
                    "pool2" => (2, Some(1)),
                    "up0" => (0, Some(1)),
                    "up1" => (1, Some(2)),
                    other => panic!("backbone input {other}"),
                };
                let (rows, from, indexes) = if graph == "backbone_scene" {
                    let (s, i) = stages(&name);
                    (cut[s], fixed[s], i)
                } else if pa {
                    if name.ends_with("_s") {
                        (cut[2], fixed[2], None)
                    } else {
                        (model2, graphs.manifest.sizes.model[2], None)
                    }
                } else {
                    (cut[0], fixed[0], None)
                };
                let cut_input = match input {
                    Input::F32(v) => {
                        let w = v.len() / from;
                        Input::F32(v[..rows * w].to_vec())
                    }
                    Input::I64(v) => {
                        let w = v.len() / from;
                        let (old, new) = indexes.map_or((i64::MAX, 0), |i| (fixed[i] as i64, cut[i] as i64));
                        Input::I64(v[..rows * w].iter().map(|&x| if x == old { new } else { x }).collect())
                    }
                };
                (name, cut_input)
            })
            .collect();
        let named: Vec<(&str, Input)> = inputs.iter().map(|(k, v)| (k.as_str(), v.clone())).collect();
        let got = graphs.run(graph, named).unwrap_or_else(|e| panic!("{graph} on cut rows: {e}"));
        for (name, reference, _, width) in golden.outputs(graph) {
            let (rows, cols) = golden.real_block(graph, &name);
            // `sim` comes back `cut[2] × model2` wide, the golden `fixed × fixed`.
            let got_block: Vec<f32> = if name == "sim" {
                (0..rows).flat_map(|r| got[&name][r * model2..r * model2 + cols.unwrap_or(0)].iter().copied()).collect()
            } else {
                block(&got[&name], width, rows, cols)
            };
            let reference = block(&reference, width, rows, cols);
            let (rel, max_d) = relative_error(&reference, &got_block, cols.unwrap_or(width), rows, None);
            println!("fp32 {graph}.{name} on {rows} real rows of a bucket: max |Δ| = {max_d:.3e}, relative {rel:.3e}");
            assert!(rel <= FP32_REL, "{graph}.{name} on cut rows: relative error {rel:e} > {FP32_REL:e}");
            outs.push(rel);
        }
    }
    // Every third real row of the fine graph's input on its own.
    let full = run(&graphs, &golden, "fine_scene");
    let inputs = golden.inputs("fine_scene");
    let pick: Vec<usize> = (0..scene(0)).step_by(3).collect();
    let gather = |name: &str, w: usize| -> Vec<f32> {
        let Some((_, Input::F32(v))) = inputs.iter().find(|(k, _)| k == name) else { panic!("fine_scene.{name}") };
        let mut out: Vec<f32> = pick.iter().flat_map(|&r| v[r * w..(r + 1) * w].iter().copied()).collect();
        out.resize(bucket(pick.len()) * w, 0.0);
        out
    };
    let (f, mut d) = (gather("feats_f", 64), gather("dir_f", 3));
    for r in pick.len()..bucket(pick.len()) {
        d[r * 3 + 2] = 1.0;
    }
    let sub =
        graphs.run("fine_scene", vec![("feats_f", Input::F32(f)), ("dir_f", Input::F32(d))]).expect("fine subset");
    let want: Vec<f32> = pick.iter().flat_map(|&r| full["desc_f"][r * 64..(r + 1) * 64].iter().copied()).collect();
    let (rel, _) = relative_error(&want, &sub["desc_f"][..want.len()], 64, pick.len(), None);
    assert!(rel <= FP32_REL, "fine_scene on a subset of rows: relative error {rel:e}");
    assert!(!outs.is_empty());
}

/// The PA golden comparisons above can fail: each layer has its own
/// weights, so running any other PA layer's graph on a layer's golden
/// inputs must miss that layer's golden outputs by far more than the fp32
/// bound (a swapped or stale layer file, or golden data written for the
/// wrong layer, would not pass `fp32_matches_the_golden_outputs`).
#[test]
fn pa_layer_goldens_tell_the_layers_apart() {
    let Some((graphs, dir)) = open(Precision::Fp32) else { return };
    let golden = Golden::load(&dir);
    for layer in PA_LAYERS {
        for other in PA_LAYERS.into_iter().filter(|o| *o != layer) {
            let got = run_on_inputs_of(&graphs, &golden, other, layer);
            let mut least = f64::INFINITY;
            for (name, reference, _, width) in golden.outputs(layer) {
                let (rows, cols) = golden.real_block(layer, &name);
                least = least.min(relative_error(&reference, &got[&name], width, rows, cols).0);
            }
            println!("{other} on {layer}'s golden inputs: least relative error {least:.3e}");
            assert!(
                least > 100.0 * FP32_REL,
                "{other} reproduces {layer}'s golden outputs ({least:e}): the layers' goldens are not distinct"
            );
        }
    }
}

/// int8 (static QDQ) and dyn8 against fp32 on the golden inputs of every
/// golden graph (the three PA layers included). The same measures as
/// models/README.md's quantization checks (`zerobp_pac.parity`): mean cosine
/// of the real rows and PA similarity max |Δ|, here with tighter bounds per
/// graph measured on the golden pair (see [`min_cosine`]); parity.py
/// enforces the documented 0.95 descriptor cosine (`bounds.INT8_DESC_COS_MIN`)
/// and 0.25 similarity bounds over held-out pairs.
#[test]
fn int8_stays_close_to_fp32() {
    let Some((fp32, dir)) = open(Precision::Fp32) else { return };
    let golden = Golden::load(&dir);
    let mut failures = Vec::new();
    for precision in [Precision::Int8, Precision::Dyn8] {
        let Some((int8, _)) = open(precision) else { return };
        for graph in GRAPHS {
            let a = run(&fp32, &golden, graph);
            let b = run(&int8, &golden, graph);
            for (name, _, _, width) in golden.outputs(graph) {
                let (rows, cols) = golden.real_block(graph, &name);
                let x = block(&a[&name], width, rows, cols);
                let y = block(&b[&name], width, rows, cols);
                if name == "sim" {
                    let max_d = x.iter().zip(&y).fold(0f32, |m, (p, q)| m.max((p - q).abs()));
                    println!("{precision:?} {graph}.{name}: max |Δ| vs fp32 = {max_d:.4}");
                    failures
                        .extend((max_d > SIM_MAX_ABS).then(|| format!("{graph}.sim: max |Δ| {max_d} > {SIM_MAX_ABS}")));
                    continue;
                }
                let w = cols.unwrap_or(width);
                let cos: f64 = (0..rows)
                    .map(|r| {
                        let (p, q) = (&x[r * w..(r + 1) * w], &y[r * w..(r + 1) * w]);
                        let dot: f64 = p.iter().zip(q).map(|(a, b)| f64::from(a * b)).sum();
                        let n = |v: &[f32]| v.iter().map(|a| f64::from(a * a)).sum::<f64>().sqrt().max(1e-12);
                        dot / (n(p) * n(q))
                    })
                    .sum::<f64>()
                    / rows.max(1) as f64;
                println!("{precision:?} {graph}.{name}: mean row cosine vs fp32 = {cos:.4}");
                let min = min_cosine(graph, &name);
                failures
                    .extend((cos < min).then(|| format!("{precision:?} {graph}.{name}: mean cosine {cos} < {min}")));
            }
        }
    }
    assert!(failures.is_empty(), "int8 too far from fp32: {failures:?}");
}

/// The camera-facing half of `mesh` at `camera_from_model`.
fn view(
    mesh: &zerobp_core::geometry::mesh::TriMesh,
    camera_from_model: &zerobp_core::geometry::transform::Rigid3,
) -> Vec<nalgebra::Point3<f64>> {
    mesh.sample_surface(6000, 9).facing_camera(camera_from_model)
}

/// An L-bracket: asymmetric, 80 × 50 × 30 mm.
fn l_bracket() -> zerobp_core::geometry::mesh::TriMesh {
    use nalgebra::Point3;
    use zerobp_core::geometry::mesh::TriMesh;
    TriMesh::cuboid(Point3::new(0.0, 0.0, 0.0), Point3::new(0.08, 0.05, 0.01))
        .merged(&TriMesh::cuboid(Point3::new(0.0, 0.0, 0.01), Point3::new(0.01, 0.05, 0.03)))
}

/// One expectation against every precision: the whole learned chain runs
/// on a partial view and returns a proper rigid pose that explains part of
/// the view; an instance too large for the fixed sizes is registered on a
/// reported random subset, never truncated silently.
#[test]
fn registration_runs_end_to_end_at_every_precision() {
    use nalgebra::Vector3;
    use zerobp_core::geometry::transform::Rigid3;
    use zerobp_learned::LearnedModel;
    use zerobp_learned::register::{LearnedParams, register_report};

    let mesh = l_bracket();
    let d = mesh.diameter();
    let samples = mesh.sample_surface(20_000, 1);
    let truth = Rigid3::new(Vector3::new(0.01, -0.02, 0.6), Vector3::new(0.3, 2.0, -0.4));
    let scene = view(&mesh, &truth);
    for precision in [Precision::Fp32, Precision::Int8] {
        let Some((graphs, _)) = open(precision) else { return };
        let params = LearnedParams::default();
        let model = LearnedModel::new(&graphs, &samples.points, &samples.normals, d, &params).expect("model side");
        let blocks = model.descriptor_blocks();
        let again = LearnedModel::with_cache(&graphs, &samples.points, &samples.normals, d, &params, &blocks)
            .expect("from cached blocks");
        assert_eq!(again.descriptor_blocks(), blocks, "{precision:?}: cached features round-trip");
        let r = register_report(&model, &scene, &graphs, &params).expect("registers");
        let pose = r.result.camera_from_model;
        let rot = pose.rotation.to_rotation_matrix();
        assert!((rot.matrix().determinant() - 1.0).abs() < 1e-9);
        assert!(pose.translation.vector.iter().all(|x| x.is_finite()));
        assert!(r.result.inlier_fraction > 0.0, "{precision:?}: no inliers");
        assert!(r.subset.is_none());
        assert_eq!(r.coarse_poses.len(), 4, "initial pose + 3 PA layers");
        let add = zerobp_core::metrics::add(mesh.vertices(), &pose, &truth);
        println!(
            "{precision:?}: ADD {:.1} % of d, inliers {:.2}, timings {:?}",
            100.0 * add / d,
            r.result.inlier_fraction,
            r.timings
        );

        // Three copies side by side: too many stage points for the scene sizes.
        let wide: Vec<_> = (0..3)
            .flat_map(|k| scene.iter().map(move |p| p + Vector3::new(0.12 * f64::from(k), 0.0, 0.0)))
            .chain((0..3).flat_map(|k| scene.iter().map(move |p| p + Vector3::new(0.12 * f64::from(k), 0.12, 0.0))))
            .collect();
        match register_report(&model, &wide, &graphs, &params) {
            Ok(r) => {
                let (kept, of) = r.subset.expect("a subset is reported");
                assert!(kept < of);
                println!("{precision:?}: oversized instance registered on {kept} of {of} points");
            }
            Err(e) => assert!(matches!(e, zerobp_learned::LearnedError::SceneTooLarge { .. }), "{e}"),
        }
    }
}

/// The pipeline runs the learned registrar on several threads at once:
/// registrations run side by side through the same sessions give exactly
/// the poses they give one after another.
#[test]
fn registrations_side_by_side_match_one_after_another() {
    use nalgebra::Vector3;
    use zerobp_core::geometry::transform::Rigid3;
    use zerobp_core::registration::pac::Registrar;
    use zerobp_learned::register::LearnedParams;
    use zerobp_learned::{LearnedModel, LearnedRegistrar};

    let mesh = l_bracket();
    let d = mesh.diameter();
    let samples = mesh.sample_surface(20_000, 1);
    let views: Vec<_> = [
        Rigid3::new(Vector3::new(0.01, -0.02, 0.6), Vector3::new(0.3, 2.0, -0.4)),
        Rigid3::new(Vector3::new(-0.05, 0.0, 0.7), Vector3::new(-1.2, 0.2, 0.9)),
        Rigid3::new(Vector3::new(0.0, 0.03, 0.65), Vector3::new(2.5, -0.5, 0.1)),
        Rigid3::new(Vector3::new(0.02, 0.01, 0.62), Vector3::new(0.0, 0.0, 1.5)),
    ]
    .iter()
    .map(|t| view(&mesh, t))
    .collect();
    let Some((graphs, _)) = open(Precision::Int8) else { return };
    let params = LearnedParams::default();
    let model = LearnedModel::new(&graphs, &samples.points, &samples.normals, d, &params).expect("model side");
    let registrar = LearnedRegistrar::new(std::sync::Arc::new(graphs), model, params);
    let pose = |v: &Vec<nalgebra::Point3<f64>>| registrar.register(v).map(|r| r.camera_from_model).ok();
    let in_turn: Vec<_> = views.iter().map(pose).collect();
    assert!(in_turn.iter().all(Option::is_some), "{in_turn:?}");
    for _ in 0..2 {
        let side_by_side: Vec<_> = std::thread::scope(|s| {
            let handles: Vec<_> = views.iter().map(|v| s.spawn(move || pose(v))).collect();
            handles.into_iter().map(|h| h.join().expect("registration thread")).collect()
        });
        assert_eq!(side_by_side, in_turn);
    }
}

/// The network pooled with FPFH: its hypotheses and FPFH's refined in one
/// ICP pass. On every view the pooled pose is right where either backend
/// alone gets it right (ADD below 10 % of d, the benchmark's criterion),
/// and the hypotheses it pooled are the network's own, best first.
#[test]
fn pooled_registration_is_right_where_either_backend_is() {
    use nalgebra::Vector3;
    use zerobp_core::geometry::transform::Rigid3;
    use zerobp_core::registration::pac::{FpfhBackend, FpfhRegistrar, PacModel, PacParams, Registrar};
    use zerobp_learned::register::{LearnedParams, pose_hypotheses};
    use zerobp_learned::{LearnedModel, LearnedRegistrar, PooledRegistrar};

    let mesh = l_bracket();
    let d = mesh.diameter();
    let samples = mesh.sample_surface(20_000, 1);
    let Some((graphs, _)) = open(Precision::Int8) else { return };
    let graphs = std::sync::Arc::new(graphs);
    let params = LearnedParams::default();
    let side = || LearnedModel::new(&graphs, &samples.points, &samples.normals, d, &params).expect("model side");
    let pac = PacParams::default();
    let fpfh = std::sync::Arc::new(FpfhRegistrar {
        model: PacModel::new(&samples.points, &samples.normals, d, &FpfhBackend, &pac).expect("FPFH side"),
        params: pac,
    });
    let alone = LearnedRegistrar::new(graphs.clone(), side(), params);
    let pooled = PooledRegistrar::new(LearnedRegistrar::new(graphs.clone(), side(), params), fpfh.clone());
    assert_eq!(pooled.name(), "pac-int8+fpfh");
    let right = |r: &dyn Registrar, view: &[nalgebra::Point3<f64>], truth: &Rigid3| {
        r.register(view)
            .is_ok_and(|p| zerobp_core::metrics::add(mesh.vertices(), &p.camera_from_model, truth) < 0.1 * d)
    };
    let mut counts = [0usize; 3];
    for truth in [
        Rigid3::new(Vector3::new(0.01, -0.02, 0.6), Vector3::new(0.3, 2.0, -0.4)),
        Rigid3::new(Vector3::new(-0.05, 0.0, 0.7), Vector3::new(-1.2, 0.2, 0.9)),
        Rigid3::new(Vector3::new(0.0, 0.03, 0.65), Vector3::new(2.5, -0.5, 0.1)),
        Rigid3::new(Vector3::new(0.02, 0.01, 0.62), Vector3::new(0.0, 0.0, 1.5)),
    ] {
        let v = view(&mesh, &truth);
        let hyps = pose_hypotheses(&pooled.learned.model, &v, &graphs, &params).expect("the network's hypotheses");
        assert!(hyps.len() > params.hypotheses, "{} hypotheses", hyps.len());
        let (a, f, p) = (right(&alone, &v, &truth), right(fpfh.as_ref(), &v, &truth), right(&pooled, &v, &truth));
        println!("network alone {a}, FPFH alone {f}, pooled {p}");
        assert!(p || !(a || f), "pooled wrong where one backend alone is right");
        for (c, ok) in counts.iter_mut().zip([a, f, p]) {
            *c += usize::from(ok);
        }
    }
    assert!(counts[2] >= 3, "pooled right on {} of 4 views", counts[2]);
}
