//! Workspace integration tests, one binary: modules by subject.

mod bad_input;
mod bundled_scene;
mod cache_misses;
mod convergence;
mod deploy;
mod farm;
mod farm_abuse;
mod farm_protocol;
mod furnace;
mod fuzz_regressions;
mod hostile_coordinator;
mod hostile_scenes;
mod identity;
mod lights;
mod outputs;
mod resume;
mod shared_scenes;
mod skips;
mod stability;
mod web_page;
