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
    #[command(flatten)]
    pub segmenter: SegmenterArgs,
}

/// How a subcommand segments its frames.
#[derive(Debug, Args)]
pub struct SegmenterArgs {
    /// Segmentation: geometric (region growing on depth and normals alone)
    /// or learned (the same, and each segment's pieces where the boundary
    /// network of --boundary-manifest sees parts end, registered when no
    /// pose explains the whole segment). Default: learned, and geometric
    /// with a warning when ONNX Runtime or the network cannot be loaded;
    /// named explicitly, a network that cannot be loaded is an error.
    #[arg(long, value_enum)]
    pub segmenter: Option<Segmenter>,
    /// Manifest of the learned boundary network.
    #[arg(long, default_value = zerobp_learned::DEFAULT_BOUNDARY_MANIFEST)]
    pub boundary_manifest: PathBuf,
}

impl SegmenterArgs {
    /// The boundary network unless `--segmenter geometric`; `None` with a
    /// warning when the default cannot open it, an error naming the fix
    /// when `--segmenter learned` cannot.
    pub fn open(
        &self,
        ort_lib: Option<&std::path::Path>,
        threads: usize,
    ) -> Result<Option<Arc<zerobp_learned::BoundaryNet>>> {
        if self.segmenter == Some(Segmenter::Geometric) {
            return Ok(None);
        }
        match (self.segmenter, zerobp_learned::BoundaryNet::open(&self.boundary_manifest, ort_lib, threads)) {
            (_, Ok(net)) => Ok(Some(Arc::new(net))),
            (None, Err(e)) => {
                eprintln!("warning: the learned segmenter cannot be used ({e}); segmenting geometrically");
                Ok(None)
            }
            (Some(_), Err(e)) => Err(anyhow::Error::new(e)
                .context("the learned segmenter (use --segmenter geometric for region growing alone)")),
        }
    }
}

/// How the frame is cut into part candidates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Segmenter {
    Geometric,
    Learned,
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

    /// The boundary network of `--segmenter` (see [`SegmenterArgs::open`]).
    pub fn boundary_net(&self) -> Result<Option<Arc<zerobp_learned::BoundaryNet>>> {
        self.segmenter.open(self.ort_lib.as_deref(), self.ort_threads)
    }
}

/// The boundary network as the pipeline takes it.
pub fn as_source(net: &Option<Arc<zerobp_learned::BoundaryNet>>) -> Option<&dyn zerobp_pipeline::BoundarySource> {
    net.as_deref().map(|n| n as &dyn zerobp_pipeline::BoundarySource)
}
