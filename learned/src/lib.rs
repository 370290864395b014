//! The learned PAC backend: the network of `models/` as ONNX graphs run by
//! ONNX Runtime, and the host code around them.
//!
//! The key decision is **where the graph ends**. The exported graphs
//! (`models/IO.md`) are dense, their shapes fixed but for the row axes —
//! the KPConv backbone, each position-aware cross-attention layer, the fine
//! embedding — and everything whose shape depends on the data stays here in
//! Rust: the voxel pyramid (`zerobp_core::registration::pyramid`, the very
//! code Python mirrors bit for bit), padding to a bucket of
//! [`register::ROW_BUCKET`] rows (or, for a manifest of fixed-size graphs,
//! to its sizes) with the pad index rewritten to the fed size, normals,
//! top-K pairs, weighted SVD, the alternate refinement that recomputes every
//! layer's directions from the previous layer's pose, patches,
//! hypothesis-and-verify and ICP. So the graphs need no top-k, SVD or
//! loops, the same graph runs under fp32 or int8 by swapping files, and the
//! geometry is shared with the handcrafted FPFH backend of
//! `zerobp_core::registration::pac` — [`register()`] has the same shape as
//! `zerobp_core::registration::pac::register` and returns its `PacResult`,
//! so the daemon picks a backend with one enum.
//!
//! The second decision is that ONNX Runtime is a *run-time* dependency,
//! dlopen'ed (ort's `load-dynamic`): the binary builds and runs without it,
//! and a missing or wrong library is a [`RuntimeError`] naming the paths
//! tried and the fix ([`runtime`]), never a panic — the caller falls back to
//! FPFH. Every graph file is checked against the SHA-256 in
//! `models/manifest.json` before it is loaded.
//!
//! The CAD side (backbone of the model cloud) runs once per model and is
//! kept in memory in [`LearnedModel`]; [`LearnedModel::descriptor_blocks`]
//! turns it into the prepared-model store's `DescriptorBlock`s keyed by the
//! network's SHA-256 ([`Manifest::network_key`]), and
//! [`LearnedModel::with_cache`] takes them back (skipping the backbone) when
//! the key and shapes match. `zerobp cad install --learned-manifest` writes
//! them into the part's store artifact (`ModelStore::add_descriptors`), so
//! the daemon loads an installed part without running the backbone.

pub mod boundary;
pub mod graphs;
pub mod manifest;
pub mod padding;
pub mod register;
pub mod runtime;

pub use boundary::{
    BoundaryError, BoundaryNet, DEFAULT_BOUNDARY_MANIFEST, INSTALLED_BOUNDARY_MANIFEST, default_boundary_manifest,
};
pub use graphs::{GraphError, Input, PacGraphs, SessionOptions};
pub use manifest::{DEFAULT_MANIFEST, Manifest, ManifestError, Precision};
pub use register::{LearnedError, LearnedModel, LearnedParams, LearnedRegistrar, PooledRegistrar, register};
pub use runtime::{INSTALL_LIBRARY, RuntimeError, VENV_LIBRARY, init_runtime, locate_library};
