//! `clustrace-worker`: connects to a coordinator, pulls tasks, traces them, returns hits.
//! SIGTERM or Ctrl-C drains the tasks held and leaves cleanly. Exit codes: 0 stopped or job
//! done, 1 error, 2 refused by the coordinator (wrong token or version).

use std::io::Read;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;
use tokio::signal::unix::{SignalKind, signal};

use clustrace_worker::client::{self, Fault, WorkerConfig, WorkerError};

/// Trace clusters of rays for a clustrace coordinator.
#[derive(Debug, Parser)]
#[command(name = "clustrace-worker", version, about)]
struct Args {
    /// The coordinator's URL, e.g. http://127.0.0.1:7878 (https:// with --tls-ca).
    #[arg(long, env = "CLUSTRACE_COORDINATOR")]
    coordinator: String,
    /// Shared token the coordinator expects.
    #[arg(long, env = "CLUSTRACE_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Tracing threads (default: all cores).
    #[arg(long, env = "CLUSTRACE_THREADS")]
    threads: Option<usize>,
    /// Tasks in flight, so transfer and tracing overlap (default: twice the threads).
    #[arg(long)]
    credits: Option<u32>,
    /// Name in the coordinator's logs and statistics (default: the host name).
    #[arg(long)]
    name: Option<String>,
    /// Keep fetched scenes here, verified by hash, for later jobs and restarts.
    #[arg(long, env = "CLUSTRACE_CACHE_DIR")]
    cache_dir: Option<PathBuf>,
    /// Serve one job, then exit.
    #[arg(long)]
    once: bool,
    /// Give up after this many seconds without reaching a coordinator (default: never).
    #[arg(long)]
    connect_timeout: Option<f64>,
    /// CA certificate (PEM) to trust for an https:// coordinator.
    #[arg(long)]
    tls_ca: Option<PathBuf>,
    /// Server name to check in the coordinator's certificate (default: the URL's host).
    #[arg(long)]
    tls_domain: Option<String>,
    /// Largest gRPC message sent or accepted, in bytes.
    #[arg(long, default_value_t = clustrace_proto::DEFAULT_MAX_MESSAGE_BYTES)]
    max_message_bytes: usize,
    /// Largest scene accepted, in bytes.
    #[arg(long, default_value_t = 8 << 30)]
    max_scene_bytes: u64,
    /// Only check that the coordinator answers (exit 0) or not (exit 1), then exit: the
    /// container health probe.
    #[arg(long)]
    check: bool,
    /// Exit when stdin closes (set by `clustrace render --workers N` for its children).
    #[arg(long, hide = true)]
    watch_stdin: bool,
    /// Experiments: hold each result this many milliseconds before sending it (emulated
    /// network latency, for kernels without netem).
    #[arg(long, default_value_t = 0.0)]
    added_latency_ms: f64,
    /// Misbehave on purpose (fault tests).
    #[arg(long, hide = true, value_enum)]
    fault: Option<Fault>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .try_init();
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e @ WorkerError::Refused(_)) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: Args) -> Result<(), WorkerError> {
    if args.check {
        return check(&args.coordinator);
    }
    let threads = match args.threads {
        Some(0) => return Err(WorkerError::Config("--threads must be at least 1".into())),
        Some(n) => n,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let tls = match &args.tls_ca {
        Some(path) => Some((
            std::fs::read(path)
                .map_err(|e| WorkerError::Config(format!("--tls-ca {}: {e}", path.display())))?,
            args.tls_domain.clone(),
        )),
        None => None,
    };
    let cfg = WorkerConfig {
        coordinator: args.coordinator.clone(),
        token: args.token.clone(),
        threads,
        credits: args.credits.unwrap_or(2 * threads as u32).max(1),
        name: args.name.clone().unwrap_or_else(host_name),
        cache_dir: args.cache_dir.clone(),
        once: args.once,
        connect_timeout: args.connect_timeout.map(Duration::from_secs_f64),
        tls,
        max_message_bytes: args.max_message_bytes,
        max_scene_bytes: args.max_scene_bytes,
        fault: args.fault,
        added_latency: Duration::from_secs_f64(args.added_latency_ms.max(0.0) / 1000.0),
    };
    if args.watch_stdin {
        // The parent holds the other end: EOF means it is gone, so this worker goes too.
        std::thread::spawn(|| {
            let mut sink = Vec::new();
            let _ = std::io::stdin().read_to_end(&mut sink);
            std::process::exit(0);
        });
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(|e| WorkerError::Config(format!("cannot start the runtime: {e}")))?;
    rt.block_on(async move {
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let mut term = signal(SignalKind::terminate())
            .map_err(|e| WorkerError::Config(format!("cannot watch SIGTERM: {e}")))?;
        tokio::spawn(async move {
            tokio::select! {
                _ = term.recv() => {}
                _ = tokio::signal::ctrl_c() => {}
            }
            let _ = stop_tx.send(true);
        });
        let result = client::run(cfg, stop_rx).await;
        if result.is_ok() {
            tracing::info!("left cleanly");
        }
        result
    })
}

fn check(url: &str) -> Result<(), WorkerError> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| WorkerError::Config(format!("cannot start the runtime: {e}")))?;
    rt.block_on(clustrace_proto::probe(url, Duration::from_secs(3)))
        .map_err(WorkerError::Config)?;
    println!("{url}: coordinator answers");
    Ok(())
}

fn host_name() -> String {
    std::fs::read_to_string("/etc/hostname")
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| format!("worker-{}", std::process::id()))
}
