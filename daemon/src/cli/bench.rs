//! `zerobp bench`: micro-benchmarks of the geometry core and the model store.
//!
//! This machine is shared and noisy, so absolute times are only indicative:
//! every row times an operation and a baseline *interleaved in this process*
//! (A, B, A, B, …) and reports the ratio of their medians, which is what the
//! numbers in BENCHMARKS.md compare.

use std::hint::black_box;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use nalgebra::{DMatrix, Isometry3, Point3, Vector3};
use zerobp_cad::load::Units;
use zerobp_cad::store::{ModelStore, PrepareParams};
use zerobp_core::geometry::cloud::{normals_pca, voxel_subsample};
use zerobp_core::geometry::mesh::TriMesh;
use zerobp_core::geometry::spatial::{KdTree3, RadiusGrid, knn_brute_force};
use zerobp_core::geometry::wsvd::wsvd;
use zerobp_core::registration::icp::{IcpParams, PlaneTarget, icp_point_to_plane};
use zerobp_core::rng::SplitMix64;

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Directory of part meshes for the store rows [default: ../shared/data/parts].
    #[arg(long)]
    parts: Option<PathBuf>,
    /// Fewer repetitions and only two parts (a smoke run).
    #[arg(long)]
    quick: bool,
    /// Manifest of the learned network (rows skipped when absent).
    #[arg(long, default_value = zerobp_learned::DEFAULT_MANIFEST)]
    learned_manifest: PathBuf,
    /// ONNX Runtime library for the learned rows (see `estimate --ort-lib`).
    #[arg(long)]
    ort_lib: Option<PathBuf>,
}

struct Row {
    name: String,
    ours: f64,
    baseline_name: &'static str,
    baseline: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median seconds of `a` and `b` over `reps` interleaved runs.
fn interleaved(reps: usize, mut a: impl FnMut(), mut b: impl FnMut()) -> (f64, f64) {
    let (mut ta, mut tb) = (Vec::with_capacity(reps), Vec::with_capacity(reps));
    for _ in 0..reps {
        let t = Instant::now();
        a();
        ta.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        b();
        tb.push(t.elapsed().as_secs_f64());
    }
    (median(ta), median(tb))
}

fn fmt_time(s: f64) -> String {
    if s < 1e-6 {
        format!("{:.0} ns", s * 1e9)
    } else if s < 1e-3 {
        format!("{:.1} µs", s * 1e6)
    } else if s < 1.0 {
        format!("{:.2} ms", s * 1e3)
    } else {
        format!("{s:.2} s")
    }
}

/// Textbook Kabsch with heap matrices: the baseline of the WSVD row.
fn kabsch_dense(src: &[Point3<f64>], dst: &[Point3<f64>]) -> nalgebra::Matrix3<f64> {
    let n = src.len();
    let mut a = DMatrix::<f64>::zeros(3, n);
    let mut b = DMatrix::<f64>::zeros(3, n);
    for i in 0..n {
        for k in 0..3 {
            a[(k, i)] = src[i][k];
            b[(k, i)] = dst[i][k];
        }
    }
    let ca = a.column_mean();
    let cb = b.column_mean();
    for i in 0..n {
        for k in 0..3 {
            a[(k, i)] -= ca[k];
            b[(k, i)] -= cb[k];
        }
    }
    let h = &b * a.transpose();
    let svd = h.svd(true, true);
    let (u, vt) =
        (svd.u.unwrap_or_else(|| DMatrix::identity(3, 3)), svd.v_t.unwrap_or_else(|| DMatrix::identity(3, 3)));
    let r = u * vt;
    nalgebra::Matrix3::from_iterator(r.iter().copied())
}

/// Voxel subsampling by sorting voxel keys: the baseline of the voxel row.
fn voxel_by_sort(points: &[Point3<f64>], voxel: f64) -> usize {
    let mut keys: Vec<((i64, i64, i64), usize)> = points
        .iter()
        .enumerate()
        .map(|(i, p)| (((p.x / voxel).floor() as i64, (p.y / voxel).floor() as i64, (p.z / voxel).floor() as i64), i))
        .collect();
    keys.sort_unstable();
    let mut out = Vec::new();
    let mut i = 0;
    while i < keys.len() {
        let mut j = i;
        let mut sum = Vector3::zeros();
        while j < keys.len() && keys[j].0 == keys[i].0 {
            sum += points[keys[j].1].coords;
            j += 1;
        }
        out.push(Point3::from(sum / (j - i) as f64));
        i = j;
    }
    out.len()
}

pub fn run(args: &BenchArgs) -> Result<()> {
    let reps = if args.quick { 5 } else { 25 };
    let mut rows = Vec::new();
    let mut rng = SplitMix64::new(11);

    // The reference part for the cloud rows: the first shared part, or a box.
    let parts_dir = args.parts.clone().unwrap_or_else(crate::paths::default_parts_dir);
    let parts = crate::paths::shared_parts(&parts_dir).context("pass --parts DIR with the shared parts")?;
    let reference_mesh = match parts.first() {
        Some(p) => zerobp_cad::load::load_mesh(p, Units::Millimetres)?.mesh,
        None => TriMesh::cuboid(Point3::origin(), Point3::new(0.08, 0.05, 0.02)),
    };
    let diameter = reference_mesh.diameter();

    // WSVD on 256 weighted pairs.
    let truth = Isometry3::new(Vector3::new(0.01, 0.02, 0.5), Vector3::new(0.3, -0.2, 0.1));
    let src: Vec<Point3<f64>> =
        (0..256).map(|_| Point3::new(rng.next_f64(), rng.next_f64(), rng.next_f64()) * 0.1).collect();
    let dst: Vec<Point3<f64>> = src.iter().map(|p| truth * p).collect();
    let w: Vec<f64> = (0..256).map(|_| rng.next_f64()).collect();
    let (a, b) = interleaved(
        reps * 40,
        || {
            black_box(wsvd(black_box(&src), black_box(&dst), Some(&w)).ok());
        },
        || {
            black_box(kabsch_dense(black_box(&src), black_box(&dst)));
        },
    );
    rows.push(Row {
        name: "WSVD, 256 weighted pairs".into(),
        ours: a,
        baseline_name: "dense-matrix Kabsch",
        baseline: b,
    });

    // kNN, k = 16, on 20 k points: 1000 queries vs brute force on 1000.
    let cloud = reference_mesh.sample_surface(20_000, 1).points;
    let queries = reference_mesh.sample_surface(1000, 2).points;
    let mut tree = None;
    let (build, _) = interleaved(reps, || tree = Some(KdTree3::new(black_box(&cloud))), || {});
    let tree = tree.context("tree built")?;
    let brute_queries = &queries[..if args.quick { 20 } else { 100 }];
    let (a, b) = interleaved(
        reps.min(9),
        || {
            for q in &queries {
                black_box(tree.knn(q, 16));
            }
        },
        || {
            for q in brute_queries {
                black_box(knn_brute_force(&cloud, q, 16));
            }
        },
    );
    let per_query = (a / queries.len() as f64, b / brute_queries.len() as f64);
    rows.push(Row {
        name: "kNN k=16 on 20 k points, per query".into(),
        ours: per_query.0,
        baseline_name: "brute force",
        baseline: per_query.1,
    });
    let (a, b) = interleaved(
        reps,
        || {
            for q in &queries {
                black_box(tree.within(q, 0.05 * diameter));
            }
        },
        || {
            for q in &queries {
                black_box(tree.knn(q, 16));
            }
        },
    );
    rows.push(Row {
        name: "radius 5 % d on 20 k points, per query".into(),
        ours: a / 1000.0,
        baseline_name: "kNN k=16 (same tree)",
        baseline: b / 1000.0,
    });
    rows.push(Row { name: "k-d tree build, 20 k points".into(), ours: build, baseline_name: "-", baseline: f64::NAN });

    // Voxel subsampling of 100 k points at 2.5 % of the diameter.
    let dense = reference_mesh.sample_surface(100_000, 3).points;
    let (a, b) = interleaved(
        reps,
        || {
            black_box(voxel_subsample(black_box(&dense), 0.025 * diameter).ok());
        },
        || {
            black_box(voxel_by_sort(black_box(&dense), 0.025 * diameter));
        },
    );
    rows.push(Row {
        name: "voxel subsample, 100 k points".into(),
        ours: a,
        baseline_name: "sort-based grid",
        baseline: b,
    });

    // PCA normals on 20 k points, k = 16, vs the kNN queries alone.
    let (a, b) = interleaved(
        reps.min(9),
        || {
            black_box(normals_pca(&cloud, 16, &Point3::new(0.0, 0.0, 1.0)).ok());
        },
        || {
            for q in &cloud {
                black_box(tree.knn(q, 16));
            }
        },
    );
    rows.push(Row {
        name: "PCA normals k=16, 20 k points".into(),
        ours: a,
        baseline_name: "the 20 k kNN queries alone",
        baseline: b,
    });

    // ICP on 5 k points from a 5°, 5 mm offset.
    let target = reference_mesh.sample_surface(20_000, 4);
    let source = reference_mesh.sample_surface(5000, 5).points;
    let plane = PlaneTarget::new(&target.points, &target.normals)?;
    let start = Isometry3::new(Vector3::new(0.005, 0.0, 0.0), Vector3::new(0.0, 0.0, 5f64.to_radians()));
    let params = IcpParams::for_diameter(diameter);
    let mut report = None;
    let (a, b) = interleaved(
        reps.min(9),
        || report = icp_point_to_plane(&source, &plane, &start, &params).ok(),
        || {
            for p in &source {
                black_box(tree.nearest(&(start * p)));
            }
        },
    );
    let (iters, stop, err_deg, err_mm) = report.as_ref().map_or((0, "failed".to_owned(), f64::NAN, f64::NAN), |r| {
        (
            r.iterations,
            format!("{:?}", r.stop),
            r.target_from_source.rotation.angle().to_degrees(),
            r.target_from_source.translation.vector.norm() * 1e3,
        )
    });
    rows.push(Row {
        name: format!(
            "ICP point-to-plane, 5 k points, 5°/5 mm start ({iters} it., {stop}, error {err_deg:.3}° {err_mm:.3} mm)"
        ),
        ours: a,
        baseline_name: "one nearest-neighbour pass",
        baseline: b,
    });

    // ICP against a part model's surface (2 k points, as the pipeline's
    // fine model points), its tree with the nearest grid against without:
    // the same answer, the queries from the grid.
    let model = reference_mesh.sample_surface(2000, 6);
    let gridded = KdTree3::with_nearest_grid(
        &model.points,
        zerobp_core::registration::pac::ICP_REACH_FRAC * diameter,
        0.025 * diameter,
    );
    let plain = KdTree3::new(&model.points);
    let with_grid = PlaneTarget::with_tree(&model.points, &model.normals, &gridded)?;
    let without = PlaneTarget::with_tree(&model.points, &model.normals, &plain)?;
    let (mut r_grid, mut r_tree) = (None, None);
    let (a, b) = interleaved(
        reps.min(9),
        || r_grid = icp_point_to_plane(&source, &with_grid, &start, &params).ok(),
        || r_tree = icp_point_to_plane(&source, &without, &start, &params).ok(),
    );
    let same = match (&r_grid, &r_tree) {
        (Some(g), Some(t)) => g.target_from_source == t.target_from_source && g.iterations == t.iterations,
        _ => false,
    };
    anyhow::ensure!(same, "ICP with the nearest grid gave {r_grid:?}, without it {r_tree:?}: the grid must be exact");
    rows.push(Row {
        name: format!(
            "ICP onto a 2 k-point model with the nearest grid ({} KiB; the same pose as the k-d tree's)",
            gridded.nearest_grid_bytes() / 1024
        ),
        ours: a,
        baseline_name: "the same ICP on the k-d tree alone",
        baseline: b,
    });

    // Inlier count: 5 k surface points a little off the 20 k target, at a
    // 1 %-of-diameter radius (the twin judge's), by the fixed-radius grid
    // against the k-d tree's nearest-point test.
    let radius = 0.01 * diameter;
    let grid = RadiusGrid::new(&target.points, radius);
    let target_tree = KdTree3::new(&target.points);
    let off = Isometry3::new(Vector3::new(0.2 * radius, 0.0, 0.0), Vector3::zeros());
    let (mut n_grid, mut n_tree) = (0, 0);
    let (a, b) = interleaved(
        reps * 2,
        || n_grid = grid.count_within(black_box(&source), &off),
        || n_tree = target_tree.count_within(black_box(&source), &off, radius),
    );
    anyhow::ensure!(n_grid == n_tree, "the grid counted {n_grid} inliers, the k-d tree {n_tree}");
    rows.push(Row {
        name: format!("inlier count, 5 k queries at r = 1 % of d, 20 k points ({n_grid} inliers, both)"),
        ours: a,
        baseline_name: "k-d tree nearest point",
        baseline: b,
    });

    // Prepare (cold) and warm load of each shared part.
    let store_dir = tempdir_in_target()?;
    let store = ModelStore::open(&store_dir)?;
    let params = PrepareParams::default();
    let selected: Vec<&PathBuf> = if args.quick { parts.iter().take(2).collect() } else { parts.iter().collect() };
    let mut store_rows = Vec::new();
    for (i, part) in selected.iter().enumerate() {
        eprintln!("[{}/{}] preparing {}", i + 1, selected.len(), part.display());
        let name = format!(
            "{}-{}",
            part.parent().and_then(|p| p.file_name()).and_then(|s| s.to_str()).unwrap_or("part"),
            zerobp_cad::store::default_name(part)
        );
        let t = Instant::now();
        let prepared = store.prepare(part, Some(&name), Units::Millimetres, &params)?;
        let cold = t.elapsed().as_secs_f64();
        let mut warm = Vec::new();
        for _ in 0..reps.min(11) {
            let t = Instant::now();
            let p = store.load(&name, Some(&params))?;
            warm.push(t.elapsed().as_secs_f64());
            anyhow::ensure!(p.rebuilt.is_none(), "warm load of {name} rebuilt the artifact");
        }
        store_rows.push((name, prepared.model.body.triangles.len(), prepared.artifact_bytes, cold, median(warm)));
    }
    let _ = std::fs::remove_dir_all(&store_dir);

    println!("| operation | zerobp | baseline | baseline time | baseline / zerobp |");
    println!("|---|---:|---|---:|---:|");
    for r in &rows {
        let ratio = if r.baseline.is_nan() { "-".into() } else { format!("{:.2}×", r.baseline / r.ours) };
        let bt = if r.baseline.is_nan() { "-".into() } else { fmt_time(r.baseline) };
        println!("| {} | {} | {} | {} | {} |", r.name, fmt_time(r.ours), r.baseline_name, bt, ratio);
    }
    println!();
    println!("| part | triangles | artifact | prepare (cold) | warm load | cold / warm |");
    println!("|---|---:|---:|---:|---:|---:|");
    for (name, tris, bytes, cold, warm) in &store_rows {
        println!(
            "| {name} | {tris} | {} KiB | {} | {} | {:.0}× |",
            bytes / 1024,
            fmt_time(*cold),
            fmt_time(*warm),
            cold / warm
        );
    }
    let learned_parts = &parts[..parts.len().min(if args.quick { 1 } else { 2 })];
    crate::cli::bench_learned::run(
        learned_parts,
        if args.quick { 1 } else { 3 },
        &args.learned_manifest,
        args.ort_lib.as_deref(),
    )?;
    Ok(())
}

fn tempdir_in_target() -> Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("zerobp-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    Ok(dir)
}
