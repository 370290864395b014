//! The subcommands a person runs: model store, calibration, datasets,
//! estimation, evaluation, benchmarks, the demo and the bring-up PLC. Each
//! parses its arguments, reads and writes the files, and hands plain data to
//! the library crates.

pub mod backend;
pub mod bench;
pub mod bench_learned;
pub mod cad;
pub mod calibrate;
pub mod closed_loop;
pub mod demo;
pub mod estimate;
pub mod eval;
pub mod flips;
pub mod pick_eval;
pub mod plc;
pub mod replay_cycle;
pub mod segment;
pub mod synth;
