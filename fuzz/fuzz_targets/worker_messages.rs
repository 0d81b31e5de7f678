//! libFuzzer target: [`targets::worker_messages`].
#![no_main]

// Each target uses one of the shared bodies.
#[allow(dead_code)]
#[path = "../src/targets.rs"]
mod targets;

libfuzzer_sys::fuzz_target!(|data: &[u8]| targets::worker_messages(data));
