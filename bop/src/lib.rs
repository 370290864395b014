//! # zerobp-bop: the measuring stick's datasets
//!
//! The key decision: **zerobp reads and writes BOP's formats exactly**
//! (scene files, models, result CSV) instead of a format of its own, so a
//! synthetic bin written by `zerobp-sim` can be scored by bop_toolkit, a
//! published BOP dataset can be scored by `zerobp eval`, and a recall printed
//! by either means the same thing. Millimetres live in those files and
//! nowhere else; the conversions to metres are the few helpers named in each
//! module, all through `zerobp_core::geometry::transform::{from_bop, to_bop}`. ROBI,
//! which has its own layout, is read into the same [`dataset::FrameRef`]
//! view, so the evaluator never knows which one it is scoring.
//!
//! | module | what |
//! |---|---|
//! | [`dataset`] | BOP scene writer (depth, gray, masks, scene JSON), models writer, dataset reader |
//! | [`results`] | BOP result CSV `scene_id,im_id,obj_id,score,R,t,time` |
//! | [`robi`] | the ROBI layout (per-view camera poses, world-frame ground truth) |
//! | [`frames`] | depth frames for the pipeline (BOP frame, or depth PNG + `camera.json`), the recorded bin (`scene_bin.json`) |
//! | [`eval`] | from files to the pure evaluator in `zerobp_core::metrics` |
//!
//! Everything that can fail returns a [`BopError`] naming the file.

pub mod dataset;
pub mod error;
pub mod eval;
pub mod frames;
pub mod results;
pub mod robi;

mod io;

pub use error::BopError;
