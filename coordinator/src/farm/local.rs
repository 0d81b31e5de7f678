//! `render --workers N`: a local render farm of N worker processes on loopback. The children
//! are killed when this guard drops (exit, error, Ctrl-C), and each watches its stdin, a pipe
//! from this process, so they also exit if the coordinator is killed outright: no orphans.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use anyhow::{Context, Result};
use tokio::process::{Child, Command};

/// The worker processes of a local farm.
pub struct LocalWorkers {
    children: Vec<Child>,
}

/// The worker binary: `explicit`, else `clustrace-worker` beside the running executable.
pub fn worker_binary(explicit: Option<&Path>) -> Result<PathBuf> {
    if let Some(p) = explicit {
        return Ok(p.to_path_buf());
    }
    let exe = std::env::current_exe().context("cannot find the running executable")?;
    Ok(exe.with_file_name(format!("clustrace-worker{}", std::env::consts::EXE_SUFFIX)))
}

impl LocalWorkers {
    /// Starts `n` workers of `threads` threads each, dialling `url` with `token`.
    pub fn spawn(
        bin: &Path,
        n: usize,
        url: &str,
        token: &str,
        threads: usize,
    ) -> Result<LocalWorkers> {
        let mut children = Vec::with_capacity(n);
        for i in 0..n {
            let mut cmd = Command::new(bin);
            if !tracing::enabled!(tracing::Level::INFO) {
                // Quiet children unless the coordinator logs at info (`-v`).
                cmd.env("RUST_LOG", "warn");
            }
            let child = cmd
                .arg("--coordinator")
                .arg(url)
                .arg("--threads")
                .arg(threads.to_string())
                .arg("--name")
                .arg(format!("local-{i}"))
                .arg("--once")
                .arg("--watch-stdin")
                .env("CLUSTRACE_TOKEN", token)
                .stdin(Stdio::piped())
                .kill_on_drop(true)
                .spawn()
                .with_context(|| {
                    format!(
                        "cannot start worker {} (build it with `cargo build --release -p clustrace-worker`, or pass --worker-bin)",
                        bin.display()
                    )
                })?;
            children.push(child);
        }
        Ok(LocalWorkers { children })
    }

    /// Waits up to `grace` for each worker to leave after the job's goodbye, then kills it.
    pub async fn stop(mut self, grace: Duration) {
        // `Child::wait` closes stdin first, which a `--watch-stdin` worker takes as the
        // coordinator's death: hold the pipes open until every worker has left.
        let _pipes: Vec<_> = self.children.iter_mut().map(|c| c.stdin.take()).collect();
        for child in &mut self.children {
            if tokio::time::timeout(grace, child.wait()).await.is_err() {
                let _ = child.kill().await;
            }
        }
    }
}
