//! The seven ONNX sessions of one network at one precision, and a typed
//! way to run them.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Mutex;

use ort::session::{Session, SessionInputValue};
use ort::value::Tensor;
use thiserror::Error;

use crate::manifest::{GRAPHS, Manifest, ManifestError, Precision};
use crate::runtime::{RuntimeError, init_runtime, open_session};

/// Why a graph could not be opened or run.
#[derive(Debug, Error)]
pub enum GraphError {
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    /// An input's length does not match the manifest's shape.
    #[error("{graph}.{input}: {found} values given, shape {shape:?} needs {expected}")]
    InputShape { graph: String, input: String, shape: Vec<usize>, expected: usize, found: usize },
    /// An output is missing or not f32.
    #[error("{graph}: output {output}: {reason}")]
    Output { graph: String, output: String, reason: String },
    /// ONNX Runtime failed while running a graph.
    #[error("running {graph}: {reason}")]
    Run { graph: String, reason: String },
}

/// One input tensor, row-major, with its shape taken from the manifest.
#[derive(Debug, Clone)]
pub enum Input {
    F32(Vec<f32>),
    I64(Vec<i64>),
}

impl Input {
    fn len(&self) -> usize {
        match self {
            Input::F32(v) => v.len(),
            Input::I64(v) => v.len(),
        }
    }
}

/// Settings of the sessions.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SessionOptions {
    /// ONNX Runtime intra-op threads per session. One: the registrations
    /// already run on the pipeline's threads, one per core, and a second
    /// intra-op thread per graph only spins against them.
    pub intra_threads: usize,
}

impl Default for SessionOptions {
    fn default() -> Self {
        Self { intra_threads: 1 }
    }
}

/// The network's sessions (one per graph, each behind a mutex: ort runs
/// take `&mut Session`).
pub struct PacGraphs {
    pub manifest: Manifest,
    pub precision: Precision,
    sessions: BTreeMap<&'static str, Mutex<Session>>,
}

impl std::fmt::Debug for PacGraphs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PacGraphs")
            .field("manifest", &self.manifest.path)
            .field("precision", &self.precision)
            .finish_non_exhaustive()
    }
}

impl PacGraphs {
    /// Loads ONNX Runtime (see [`init_runtime`]) and opens every graph of
    /// `manifest_path` at `precision`, each checked against its SHA-256.
    pub fn open(
        manifest_path: &Path,
        precision: Precision,
        ort_lib: Option<&Path>,
        options: &SessionOptions,
    ) -> Result<Self, GraphError> {
        init_runtime(ort_lib)?;
        let manifest = Manifest::load(manifest_path)?;
        let mut sessions = BTreeMap::new();
        for g in GRAPHS {
            let bytes = manifest.read_verified(g, precision)?;
            let s = open_session(&bytes, manifest.resolve(g, precision)?.0, options.intra_threads)?;
            sessions.insert(g, Mutex::new(s));
        }
        Ok(Self { manifest, precision, sessions })
    }

    /// The precision each graph actually runs at (fp32 where no quantized
    /// file is shipped).
    pub fn precisions(&self) -> Vec<(&'static str, Precision)> {
        GRAPHS.iter().map(|&g| (g, self.manifest.resolve(g, self.precision).map_or(Precision::Fp32, |r| r.1))).collect()
    }

    /// Runs `graph` on `inputs` (by name; shapes from the manifest, the first
    /// axis any row count up to it when the graphs take dynamic rows) and
    /// returns every output as f32, row-major.
    pub fn run(&self, graph: &str, inputs: Vec<(&str, Input)>) -> Result<BTreeMap<String, Vec<f32>>, GraphError> {
        let spec = self.manifest.graphs.get(graph).ok_or_else(|| ManifestError::Missing {
            path: self.manifest.path.clone(),
            what: format!("graph {graph}"),
        })?;
        let run_err = |reason: String| GraphError::Run { graph: graph.to_string(), reason };
        let mut values: Vec<(String, SessionInputValue<'_>)> = Vec::with_capacity(inputs.len());
        for (name, data) in inputs {
            let shape = spec
                .inputs
                .get(name)
                .ok_or_else(|| ManifestError::Missing {
                    path: self.manifest.path.clone(),
                    what: format!("input {name} of {graph}"),
                })?
                .shape
                .clone();
            // With dynamic rows the first axis is any row count up to the
            // manifest's (IO.md, "Row padding").
            let mut shape = shape;
            if self.manifest.dynamic_rows
                && let Some((&max_rows, rest)) = shape.split_first()
                && let width = rest.iter().product::<usize>()
                && width > 0
                && data.len() % width == 0
                && (1..=max_rows).contains(&(data.len() / width))
            {
                shape[0] = data.len() / width;
            }
            let expected: usize = shape.iter().product();
            if data.len() != expected {
                return Err(GraphError::InputShape {
                    graph: graph.into(),
                    input: name.into(),
                    shape,
                    expected,
                    found: data.len(),
                });
            }
            let dims: Vec<i64> = shape.iter().map(|&d| d as i64).collect();
            let v: SessionInputValue<'_> = match data {
                Input::F32(v) => Tensor::from_array((dims, v)).map_err(|e| run_err(e.to_string()))?.into(),
                Input::I64(v) => Tensor::from_array((dims, v)).map_err(|e| run_err(e.to_string()))?.into(),
            };
            values.push((name.to_string(), v));
        }
        let session = self.sessions.get(graph).ok_or_else(|| run_err("no session".into()))?;
        let mut session = session.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let outputs = session.run(values).map_err(|e| run_err(e.to_string()))?;
        let mut out = BTreeMap::new();
        for name in spec.outputs.keys() {
            let value = outputs.get(name).ok_or_else(|| GraphError::Output {
                graph: graph.into(),
                output: name.clone(),
                reason: "absent".into(),
            })?;
            let (_, data) = value.try_extract_tensor::<f32>().map_err(|e| GraphError::Output {
                graph: graph.into(),
                output: name.clone(),
                reason: e.to_string(),
            })?;
            out.insert(name.clone(), data.to_vec());
        }
        Ok(out)
    }
}
