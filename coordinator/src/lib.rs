//! The clustrace coordinator: the render loops (classic, wavefront, clustered), clustering,
//! the trace backends, statistics, the render's outputs (images, progress, checkpoints, the web page), the
//! benchmark and the command line of the `clustrace` binary.

pub mod backend;
pub mod bench;
pub mod checkpoint;
pub mod cli;
pub mod cluster;
pub mod farm;
pub mod http;
pub mod output;
pub mod progress;
pub mod render;
pub mod stats;
