//! Helpers of the workspace integration tests: where the binaries and the shared scenes are,
//! and small renders through the library.

use std::path::{Path, PathBuf};

use clustrace_common::film::Film;
use clustrace_coordinator::backend::LocalBackend;
use clustrace_coordinator::render::{self, Prepared, RenderSettings};

/// The path of a binary of the workspace, built by `cargo test --workspace` into the same
/// target directory as this test.
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("current exe");
    let dir = exe.parent().and_then(Path::parent).expect("target dir");
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} is missing: run the tests with `cargo test --workspace`",
        path.display()
    );
    path
}

/// The repository root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("repo root")
        .to_path_buf()
}

/// `../shared/scenes` beside the repository, or `None` (with a message) when absent.
pub fn shared_scenes() -> Option<PathBuf> {
    let dir = repo_root().join("../shared/scenes");
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("skipped: {} is absent", dir.display());
        None
    }
}

/// An empty directory `clustrace-NAME-PID` in the system's temporary directory.
pub fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("clustrace-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

/// Renders `prepared` with `settings` on a pool of `threads` threads.
pub fn render_film(
    prepared: &Prepared,
    settings: &RenderSettings,
    threads: usize,
) -> (Film, clustrace_coordinator::stats::RenderStats) {
    let pool = rayon_pool(threads);
    let backend = LocalBackend::new(prepared.bvh.clone());
    let out = pool
        .install(|| render::render(prepared, settings, &backend, &render::Silent))
        .expect("render");
    (out.film, out.stats)
}

fn rayon_pool(threads: usize) -> rayon::ThreadPool {
    clustrace_coordinator::cli::thread_pool(Some(threads)).expect("thread pool")
}
