//! `clustrace-worker`: the farm's worker process. The tracing core is in this crate's
//! library; the gRPC client that connects to a coordinator is not built yet (farm issue),
//! so the binary refuses to start instead of pretending to serve.

use clap::Parser;

/// Trace clusters of rays for a clustrace coordinator.
#[derive(Debug, Parser)]
#[command(name = "clustrace-worker", version, about)]
struct Args {
    /// The coordinator's URL, e.g. http://127.0.0.1:7878.
    #[arg(long, env = "CLUSTRACE_COORDINATOR")]
    coordinator: String,
    /// Tracing threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    eprintln!(
        "error: cannot connect to {}: the farm protocol is not implemented in this version (threads {:?})",
        args.coordinator, args.threads
    );
    std::process::ExitCode::FAILURE
}
