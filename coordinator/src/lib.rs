//! The clustrace coordinator: the render loops (classic, wavefront, clustered), clustering,
//! the trace backends, statistics, the benchmark and the command line of the `clustrace`
//! binary.

pub mod backend;
pub mod bench;
pub mod cli;
pub mod cluster;
pub mod farm;
pub mod render;
pub mod stats;
