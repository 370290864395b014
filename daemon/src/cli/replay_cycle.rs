//! `zerobp replay-cycle DIR`: runs one cycle the daemon's black box
//! recorded again — the same depth, bin prior, `base_from_camera`, poses
//! reused from the cycle before, tunables and grasp settings, the model
//! from the store — and compares the result with the one the daemon sent.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use zerobp_cad::store::ModelStore;
use zerobp_pipeline::{CycleFrame, pick_in_frame};

use crate::serve::blackbox::{RecordedOutcome, read_depth, read_recall, read_record};
use crate::serve::worker::{load_part, outcome_of};

#[derive(Debug, Args)]
pub struct ReplayCycleArgs {
    /// A recorded cycle: `<blackbox_dir>/test/<cycle>` (`cycle.json`,
    /// `depth.f32`, …).
    dir: PathBuf,
    /// The model store holding the cycle's model (default: the daemon's,
    /// `$STATE_DIRECTORY/models` under systemd, else ./models).
    #[arg(long)]
    store: Option<PathBuf>,
    /// The boundary network, for a cycle that ran the learned segmenter
    /// (its sha256 must be the recorded one).
    #[arg(long, default_value = zerobp_learned::DEFAULT_BOUNDARY_MANIFEST)]
    boundary_manifest: PathBuf,
    /// ONNX Runtime library for it (see `estimate --ort-lib`).
    #[arg(long)]
    ort_lib: Option<PathBuf>,
}

pub fn run(a: &ReplayCycleArgs) -> Result<()> {
    let rec = read_record(&a.dir)?;
    let depth = read_depth(&a.dir, rec.intrinsics)?;
    let recall = read_recall(&a.dir, &rec)?;
    if rec.backend != "fpfh" {
        bail!(
            "cycle {} was estimated with the {} backend; replay-cycle replays the handcrafted (fpfh) backend only",
            rec.cycle,
            rec.backend
        );
    }
    let store_dir = crate::paths::resolve_store(a.store.clone());
    let store = ModelStore::open(&store_dir)?;
    let installed = store.load(&rec.model, None).with_context(|| format!("model '{}' of the cycle", rec.model))?;
    if installed.model.header.source_sha256 != rec.model_source_sha256 {
        bail!(
            "model '{}' in {} is not the one cycle {} used (CAD sha256 {:.12}… now, {:.12}… then): install that \
             version to replay it",
            rec.model,
            store_dir.display(),
            rec.cycle,
            installed.model.header.source_sha256,
            rec.model_source_sha256
        );
    }
    let boundaries = match &rec.boundary_sha256 {
        None => None,
        Some(sha) => {
            let net = zerobp_learned::BoundaryNet::open(&a.boundary_manifest, a.ort_lib.as_deref(), 1).with_context(
                || {
                    format!(
                        "cycle {} ran the learned segmenter; its boundary network is needed to replay it",
                        rec.cycle
                    )
                },
            )?;
            if &net.sha256 != sha {
                bail!(
                    "cycle {} ran the boundary network {:.12}…, {} is {:.12}…: give --boundary-manifest of that one",
                    rec.cycle,
                    sha,
                    a.boundary_manifest.display(),
                    net.sha256
                );
            }
            Some(std::sync::Arc::new(net))
        }
    };
    let part = load_part(&store, &rec.model, &rec.gripper, &rec.params, None)?;
    let frame = CycleFrame {
        depth: &depth,
        prior: &rec.prior,
        base_from_camera: &rec.base_from_camera,
        last: recall.as_ref(),
        boundaries: crate::cli::backend::as_source(&boundaries),
    };
    let t = std::time::Instant::now();
    let fp = pick_in_frame(&frame, &part, &rec.params, &rec.pick, &|| false, &mut |_| {});
    let ms = t.elapsed().as_millis();
    let got = RecordedOutcome::of(&outcome_of(&fp.outcome, fp.found, &rec.capture));
    let was = &rec.outcome;
    let pose = |o: &RecordedOutcome| match o.grasp {
        Some(g) => format!(
            "[{:.2}, {:.2}, {:.2}] mm, q [{:.5}, {:.5}, {:.5}, {:.5}]",
            g.x_mm, g.y_mm, g.z_mm, g.qw, g.qx, g.qy, g.qz
        ),
        None => "none".into(),
    };
    println!(
        "cycle {} (seq {}, part {} = '{}', frame {}{})",
        rec.cycle,
        rec.seq,
        rec.part_id,
        rec.model,
        rec.capture,
        if recall.is_some() { ", with the poses it reused" } else { "" }
    );
    println!("| | recorded | replayed |");
    println!("|---|---|---|");
    println!("| status | {} | {} |", was.status, got.status);
    println!("| grasp | {} | {} |", pose(was), pose(&got));
    println!("| score | {} | {} |", was.score, got.score);
    println!("| candidates | {} | {} |", was.candidates, got.candidates);
    println!("| vision time | {} ms | {ms} ms |", rec.vision_ms);
    let same = (was.code, was.grasp, was.score.to_bits(), was.candidates, &was.text)
        == (got.code, got.grasp, got.score.to_bits(), got.candidates, &got.text);
    if !same {
        bail!("the replay differs from what the daemon sent (see the table; texts: {:?} / {:?})", was.text, got.text);
    }
    println!("reproduced exactly");
    Ok(())
}
