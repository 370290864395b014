//! The registration backend a subcommand runs, as `estimate` and `demo`
//! take it on the command line (the daemon reads the same from its
//! `[estimator]` table).

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::Args;
use zerobp_pipeline::Backend;

#[derive(Debug, Args)]
pub struct BackendArgs {
    /// Registration backend: fpfh (handcrafted), learned (ONNX fp32),
    /// learned-int8 (static-QDQ int8 graphs) or learned-dyn8 (dynamically
    /// quantized int8 graphs).
    #[arg(long, default_value_t = Backend::Fpfh)]
    pub backend: Backend,
    /// ONNX Runtime library (libonnxruntime.so.1.31.1); default: ORT_DYLIB_PATH,
    /// then .venv-models (scripts/setup-models.sh), then /usr/local/lib/zerobp.
    #[arg(long)]
    pub ort_lib: Option<PathBuf>,
    /// Manifest of the learned network's ONNX graphs.
    #[arg(long, default_value = zerobp_learned::DEFAULT_MANIFEST)]
    pub learned_manifest: PathBuf,
    /// ONNX Runtime intra-op threads per graph (registrations already run
    /// one per registration thread).
    #[arg(long, default_value_t = zerobp_learned::SessionOptions::default().intra_threads)]
    pub ort_threads: usize,
}

impl BackendArgs {
    /// The learned network's sessions when a learned backend was asked for
    /// (`None` for FPFH); an error naming the fix when they cannot be opened.
    pub fn graphs(&self) -> Result<Option<Arc<zerobp_learned::PacGraphs>>> {
        let Some(precision) = self.backend.precision() else { return Ok(None) };
        let options = zerobp_learned::SessionOptions { intra_threads: self.ort_threads };
        let graphs =
            zerobp_learned::PacGraphs::open(&self.learned_manifest, precision, self.ort_lib.as_deref(), &options)
                .context("the learned backend (use --backend fpfh for the handcrafted one)")?;
        Ok(Some(Arc::new(graphs)))
    }
}
