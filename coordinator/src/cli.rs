//! The command line of `clustrace`: `render`, `scene` and `bench`. One config struct per
//! subcommand, clap-derived; every field's doc comment is its `--help` text.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use glam::Vec3;

use clustrace_common::film::{self, Aov};
use clustrace_common::gltf_guard::LoadLimits;
use clustrace_common::gltf_load;
use clustrace_common::trace::Traversal;

use crate::backend::LocalBackend;
use crate::cluster::{ClusterParams, ClusterPolicy, KeyOrder};
use crate::farm::job::{FarmJob, render_on_farm};
use crate::farm::service::TlsFiles;
use crate::farm::{FarmConfig, Schedule};
use crate::render::{self, LightSampling, Mode, Prepared, RenderSettings};

/// Distributed path tracer with deferred, clustered tracing of secondary rays.
#[derive(Debug, Parser)]
#[command(name = "clustrace", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Render a glTF scene to an EXR image (and optionally a PNG preview).
    Render(Box<RenderArgs>),
    /// Write one of the built-in scenes as a glTF file.
    Scene(SceneArgs),
    /// Run the benchmark: classic vs wavefront vs clustered on the same rays and BVH.
    Bench(Box<crate::bench::BenchArgs>),
    /// Check that a coordinator answers on URL (exit 0) or not (exit 1): the container
    /// health probe.
    Probe {
        /// The coordinator, e.g. http://127.0.0.1:7878.
        url: String,
    },
}

/// Options of `clustrace render`.
#[derive(Debug, Clone, clap::Args, serde::Deserialize)]
#[serde(deny_unknown_fields)]
#[command(args_override_self = true)]
pub struct RenderArgs {
    /// The scene: a .gltf or .glb file.
    pub scene: PathBuf,
    /// Output image, linear float OpenEXR (RGBA).
    #[arg(short, long, env = "CLUSTRACE_OUTPUT")]
    pub output: PathBuf,
    /// Also write an 8-bit sRGB PNG preview here.
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Samples per pixel.
    #[arg(long, default_value_t = 16)]
    pub spp: u32,
    /// Image width in pixels.
    #[arg(long, default_value_t = 512)]
    pub width: u32,
    /// Image height in pixels.
    #[arg(long, default_value_t = 512)]
    pub height: u32,
    /// Bounce limit: 1 is direct lighting only (emission seen by the camera always counts).
    #[arg(long, default_value_t = 7)]
    pub max_depth: u32,
    /// Seed of the random numbers: same seed, scene and settings give the same image.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Render loop: classic (path by path), wavefront (depth by depth) or clustered.
    #[arg(long, value_enum, default_value_t = Mode::Clustered)]
    pub mode: Mode,
    /// Worker threads (default: all cores).
    #[arg(long, env = "CLUSTRACE_THREADS")]
    pub threads: Option<usize>,
    /// Write render statistics as JSON here (schema in the README).
    #[arg(long)]
    pub stats_json: Option<PathBuf>,
    /// Index of the scene camera to render through (default: the first, else a camera
    /// framing the scene).
    #[arg(long)]
    pub camera: Option<usize>,
    /// Uniform background radiance as R,G,B.
    #[arg(long, value_parser = parse_rgb, default_value = "0,0,0")]
    #[serde(skip)]
    pub background: Rgb,
    /// How rays are clustered.
    #[command(flatten)]
    #[serde(skip)]
    pub cluster: ClusterArgs,
    /// Clustered mode: traverse each cluster ray by ray (per-ray) or as one ray stream that
    /// fetches each BVH node once per cluster (stream). Never changes the image.
    #[arg(long, value_parser = parse_traversal, default_value = "stream")]
    #[serde(skip)]
    pub traversal: TraversalArg,
    /// Clustered mode: sort every depth's rays (always), or only where it is expected to pay
    /// (auto: many rays over a BVH larger than the caches). Never changes the image.
    #[arg(long, value_enum, default_value_t = ClusterPolicy::Auto)]
    #[serde(skip)]
    pub cluster_policy: ClusterPolicy,
    /// Most paths in flight, over all passes in flight (bounds memory; never changes the
    /// image).
    #[arg(long, default_value_t = 1 << 20)]
    pub paths_in_flight: usize,
    /// Passes rendered at once, sharing the paths in flight: while one waits at a depth's
    /// barrier for the farm's last results, the others' rays keep the workers busy. Default
    /// 2 on a farm, 1 in process. Never changes the image.
    #[arg(long)]
    pub passes_in_flight: Option<usize>,
    /// How direct light is estimated: mis (light and BSDF sampling, power heuristic), nee
    /// (light sampling only) or bsdf (BSDF sampling only). All are unbiased: the images
    /// agree within noise.
    #[arg(long, value_enum, default_value_t = LightSampling::Mis)]
    #[serde(default)]
    pub light_sampling: LightSampling,
    /// Do the work the skips avoid: trace a dark scene, trace shadow rays toward light samples
    /// that face away. The image is the same; only the counters and the time change.
    #[arg(long)]
    #[serde(default)]
    pub no_skip: bool,
    /// Adaptive sampling: a pixel stops once the estimated relative error of its mean is
    /// below --target-error (--spp is then the most a pixel gets).
    #[arg(long)]
    #[serde(default)]
    pub adaptive: bool,
    /// Adaptive sampling: the relative error at which a pixel stops.
    #[arg(long, default_value_t = 0.05)]
    #[serde(default)]
    pub target_error: f32,
    /// Adaptive sampling: samples every pixel gets before it may stop (four times as many
    /// for a pixel whose samples are all equal so far).
    #[arg(long, default_value_t = 16)]
    #[serde(default)]
    pub min_spp: u32,
    /// Extra EXR channels, comma-separated: albedo (albedo.R/G/B), normal (N.X/Y/Z, world
    /// space, facing the camera) and depth (Z, distance from the camera; infinite where
    /// nothing was hit), each the mean over the pixel's samples of what the camera ray hit.
    #[arg(long, value_delimiter = ',', value_parser = parse_aov, value_name = "AOVS")]
    #[serde(skip)]
    pub aov: Vec<Aov>,
    /// Write the image so far (the EXR and the PNG) after every N passes, while rendering.
    #[arg(long, value_name = "N")]
    #[serde(default)]
    pub preview_every: Option<u64>,
    /// Save the film and the render's position to DIR after every pass (atomically), so that
    /// --resume DIR can continue after a crash.
    #[arg(long, value_name = "DIR")]
    #[serde(default)]
    pub checkpoint: Option<PathBuf>,
    /// Continue the render checkpointed in DIR (and keep checkpointing there): the image is
    /// the one an uninterrupted render gives. The options that shape the image must be the
    /// ones it was saved with; the mode, threads and farm may differ.
    #[arg(long, value_name = "DIR", conflicts_with = "checkpoint")]
    #[serde(default)]
    pub resume: Option<PathBuf>,
    /// Serve a web page of the render on ADDR (e.g. 127.0.0.1:8080; port 0 picks one,
    /// printed on stderr): the image so far, progress, the workers and the cluster sizes per
    /// depth, with Prometheus metrics at /metrics.
    #[arg(long, value_name = "ADDR")]
    #[serde(default)]
    pub http: Option<String>,
    /// Refuse scenes of more triangles than this (all instances counted), before reading
    /// their vertices.
    #[arg(long, default_value_t = LoadLimits::default().max_triangles)]
    #[serde(default)]
    pub max_triangles: u64,
    /// Refuse textures wider or taller than this, from their headers, before decoding them.
    #[arg(long, default_value_t = LoadLimits::default().max_texture_side)]
    #[serde(default)]
    pub max_texture_size: u32,
    /// Refuse scene files and buffers larger than this many bytes (declared or on disk).
    #[arg(long, default_value_t = LoadLimits::default().max_buffer_bytes)]
    #[serde(default)]
    pub max_buffer_bytes: u64,
    /// Log the scene's contents and the render's progress.
    #[arg(short, long)]
    pub verbose: bool,
    /// Print nothing but errors: no progress bar, no warnings.
    #[arg(short, long, conflicts_with = "verbose")]
    #[serde(default)]
    pub quiet: bool,
    /// Read options from this TOML file: keys are the long flags in snake_case
    /// (`spp = 64`, `mode = "clustered"`, `no_skip = true`, `workers = 2`); flags given on
    /// the command line override it. The scene itself is given on the command line.
    #[arg(long)]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Farm: serve this job to workers, or start local ones.
    #[command(flatten)]
    #[serde(skip)]
    pub farm: FarmArgs,
}

/// The farm options of `render`: without `--listen` or `--workers` the render stays in
/// process.
#[derive(Debug, Clone, clap::Args, Default)]
pub struct FarmArgs {
    /// Farm: serve this job on ADDR (e.g. 0.0.0.0:7878; port 0 picks one, printed on
    /// stderr) to workers that dial in; exits when the image is written.
    #[arg(long, value_name = "ADDR")]
    pub listen: Option<String>,
    /// Farm: start N local worker processes on loopback and trace on them.
    #[arg(long, value_name = "N")]
    pub workers: Option<usize>,
    /// Farm: tracing threads of each local worker (default: cores / N, at least 1).
    #[arg(long)]
    pub worker_threads: Option<usize>,
    /// Farm: the worker binary for --workers (default: clustrace-worker beside clustrace).
    #[arg(long, env = "CLUSTRACE_WORKER_BIN")]
    pub worker_bin: Option<PathBuf>,
    /// Farm: workers that must be ready before the render starts.
    #[arg(long, default_value_t = 1)]
    pub min_workers: usize,
    /// Farm: shared token every worker must present (required with --listen on an address
    /// other than loopback).
    #[arg(long, env = "CLUSTRACE_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Farm: TLS certificate chain (PEM) of the coordinator; with --tls-key.
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// Farm: TLS private key (PEM) of the coordinator; with --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Farm: seconds before an unanswered task is given to another worker.
    #[arg(long, default_value_t = 30.0)]
    pub lease_timeout: f64,
    /// Farm: seconds to wait with work queued and no worker able to take it, then fail.
    #[arg(long, default_value_t = 120.0)]
    pub worker_timeout: f64,
    /// Farm: largest gRPC message in bytes; tasks are cut to fit.
    #[arg(long, default_value_t = clustrace_proto::DEFAULT_MAX_MESSAGE_BYTES)]
    pub max_message_bytes: usize,
    /// Farm: most rays in one task.
    #[arg(long, default_value_t = 1 << 16)]
    pub max_task_rays: usize,
    /// Farm: most workers connected at once; more are refused.
    #[arg(long, default_value_t = FarmConfig::default().max_workers)]
    pub max_workers: usize,
    /// Farm: pull (workers with free credits take the next task: balances unequal workers)
    /// or static (equal shares of each batch per worker: the baseline of the experiments).
    #[arg(long, value_enum, default_value_t = Schedule::Pull)]
    pub schedule: Schedule,
    /// Farm, pull schedule: give a second lease on a task its worker is expected to finish
    /// late (straggler backups; the first valid result wins).
    #[arg(long, value_enum, default_value_t = Switch::On)]
    pub backups: Switch,
}

impl FarmArgs {
    /// Whether the render goes to the farm.
    pub fn enabled(&self) -> bool {
        self.listen.is_some() || self.workers.is_some()
    }

    /// The farm job these options describe; reads the TLS files.
    pub fn job(&self) -> Result<FarmJob> {
        let secs = |v: f64, flag: &str| -> Result<Duration> {
            if v.is_finite() && v > 0.0 {
                Ok(Duration::from_secs_f64(v))
            } else {
                bail!("{flag} must be a positive number of seconds, got {v}")
            }
        };
        if self.workers == Some(0) {
            bail!("--workers must be at least 1");
        }
        if self.listen.is_some() && self.workers.is_some() {
            bail!("--listen serves remote workers and --workers starts local ones: choose one");
        }
        if let Some(t) = &self.token
            && (t.is_empty() || !t.bytes().all(|b| b.is_ascii_graphic()))
        {
            bail!("--token must be non-empty printable ASCII without spaces");
        }
        if let Some(addr) = &self.listen
            && self.token.is_none()
            && !is_loopback(addr)
        {
            bail!(
                "--listen {addr} serves the network: set --token (or CLUSTRACE_TOKEN) so that every call is authenticated"
            );
        }
        if self.max_message_bytes < 64 << 10 {
            bail!("--max-message-bytes must be at least 65536");
        }
        let read =
            |p: &PathBuf| std::fs::read(p).with_context(|| format!("cannot read {}", p.display()));
        let tls = match (&self.tls_cert, &self.tls_key) {
            (Some(c), Some(k)) => Some(TlsFiles {
                cert: read(c)?,
                key: read(k)?,
            }),
            _ => None,
        };
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let n = self.workers.unwrap_or(1);
        Ok(FarmJob {
            listen: self.listen.clone(),
            local_workers: self.workers,
            local_threads: self.worker_threads.unwrap_or((cores / n).max(1)),
            worker_bin: self.worker_bin.clone(),
            min_workers: self.min_workers,
            config: FarmConfig {
                token: self.token.clone(),
                lease_timeout: secs(self.lease_timeout, "--lease-timeout")?,
                worker_timeout: secs(self.worker_timeout, "--worker-timeout")?,
                max_message_bytes: self.max_message_bytes,
                max_task_rays: self.max_task_rays.max(1),
                schedule: self.schedule,
                backups: self.backups == Switch::On,
                max_workers: self.max_workers.max(1),
                ..FarmConfig::default()
            },
            tls,
            farm_slot: None,
        })
    }
}

/// Whether `addr` (HOST:PORT) listens on loopback only.
fn is_loopback(addr: &str) -> bool {
    let host = addr.rsplit_once(':').map_or(addr, |(h, _)| h);
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host == "localhost"
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// The clustering options, shared by `render` and `bench`.
#[derive(Debug, Clone, clap::Args, Default)]
pub struct ClusterArgs {
    /// Clustering: solid angle ε of a direction bin, in steradians (default: chosen per depth
    /// from its ray count, about 1024 rays per key; 0.8 when only --cluster-cell is given).
    #[arg(long, value_parser = parse_solid_angle)]
    pub cluster_eps: Option<f32>,
    /// Clustering: origin cells per axis as a power of two (Morton level; default: chosen per
    /// depth with ε, 2 when only --cluster-eps is given).
    #[arg(long)]
    pub cluster_cell: Option<u32>,
    /// Clustering: clusters below this size merge with their sorted neighbours.
    #[arg(long, default_value_t = 256)]
    pub cluster_min: u32,
    /// Clustering: clusters above this size are split.
    #[arg(long, default_value_t = 4096)]
    pub cluster_max: u32,
    /// Clustering: sort by origin cell first (clusters born in one region follow each
    /// other) or by direction bin first. Never changes the image.
    #[arg(long, value_enum, default_value_t = KeyOrder::Origin)]
    pub cluster_order: KeyOrder,
}

impl ClusterArgs {
    /// The clustering parameters these options describe.
    pub fn params(&self) -> ClusterParams {
        let default = ClusterParams::default();
        ClusterParams {
            dir_bins: self
                .cluster_eps
                .map_or(default.dir_bins, ClusterParams::dir_bins_for_solid_angle),
            origin_level: self.cluster_cell.unwrap_or(default.origin_level),
            min_size: self.cluster_min,
            max_size: self.cluster_max,
            auto_size: self.cluster_eps.is_none() && self.cluster_cell.is_none(),
            order: self.cluster_order,
        }
    }
}

/// A traversal kind from the command line.
#[derive(Debug, Clone, Copy)]
pub struct TraversalArg(pub Traversal);

impl Default for TraversalArg {
    fn default() -> Self {
        TraversalArg(Traversal::PerRay)
    }
}

fn parse_aov(s: &str) -> std::result::Result<Aov, String> {
    Aov::parse(s).ok_or_else(|| format!("expected albedo, normal or depth, got '{s}'"))
}

fn parse_solid_angle(s: &str) -> std::result::Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!(
            "expected a solid angle in steradians, finite and above 0 (4π covers the sphere), got '{s}'"
        )),
    }
}

fn parse_traversal(s: &str) -> std::result::Result<TraversalArg, String> {
    match s {
        "per-ray" => Ok(TraversalArg(Traversal::PerRay)),
        "stream" => Ok(TraversalArg(Traversal::Stream)),
        _ => Err(format!("expected per-ray or stream, got '{s}'")),
    }
}

/// An RGB triple from the command line.
#[derive(Debug, Clone, Copy, Default)]
pub struct Rgb(pub Vec3);

fn parse_rgb(s: &str) -> std::result::Result<Rgb, String> {
    let parts: Vec<&str> = s.split(',').collect();
    let values: Vec<f32> = parts.iter().filter_map(|p| p.trim().parse().ok()).collect();
    match values[..] {
        [r, g, b] if parts.len() == 3 && values.iter().all(|v| v.is_finite() && *v >= 0.0) => {
            Ok(Rgb(Vec3::new(r, g, b)))
        }
        _ => Err(format!(
            "expected R,G,B with three finite non-negative numbers, got '{s}'"
        )),
    }
}

/// Options of `clustrace scene`.
#[derive(Debug, clap::Args)]
pub struct SceneArgs {
    /// Which scene: cornell (the bundled Cornell box) or furnace.
    #[arg(value_parser = ["cornell", "furnace"])]
    pub name: String,
    /// Where to write it (.gltf, buffer embedded).
    #[arg(short, long)]
    pub output: PathBuf,
}

impl RenderArgs {
    /// The render settings these options describe.
    pub fn settings(&self) -> RenderSettings {
        RenderSettings {
            width: self.width,
            height: self.height,
            spp: self.spp,
            max_depth: self.max_depth,
            seed: self.seed,
            mode: self.mode,
            camera: self.camera,
            background: self.background.0,
            cluster: self.cluster.params(),
            max_paths_in_flight: self.paths_in_flight,
            passes_in_flight: self.passes_in_flight.unwrap_or(if self.farm.enabled() {
                2
            } else {
                1
            }),
            traversal: self.traversal.0,
            cluster_policy: self.cluster_policy,
            light_sampling: self.light_sampling,
            no_skip: self.no_skip,
            adaptive: self.adaptive.then_some(crate::render::adaptive::Adaptive {
                target_error: self.target_error,
                min_spp: self.min_spp,
            }),
            aovs: !self.aov.is_empty(),
            ..RenderSettings::default()
        }
    }
}

/// Runs `clustrace` with the process's arguments; errors are printed with their causes.
pub fn main() -> ExitCode {
    let args = match with_config(std::env::args_os().collect()) {
        Ok(args) => args,
        Err(e) => {
            eprintln!("error: {e:#}");
            return ExitCode::FAILURE;
        }
    };
    let cli = Cli::parse_from(args);
    let level = match &cli.command {
        Command::Render(a) if a.verbose => "info",
        Command::Render(a) if a.quiet => "error",
        _ => "warn",
    };
    init_logging(level);
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", error_text(&e));
            ExitCode::FAILURE
        }
    }
}

/// `e` with its causes, each once: a cause whose text its effect already ends with (an I/O
/// error that names its OS error) is not repeated.
pub fn error_text(e: &anyhow::Error) -> String {
    let mut text = e.to_string();
    for cause in e.chain().skip(1) {
        let cause = cause.to_string();
        if !text.ends_with(&cause) {
            text = format!("{text}: {cause}");
        }
    }
    text
}

/// `args` with the options of `render --config FILE` inserted after `render`, before the
/// command line's own, so that the command line's flags (which override earlier ones) win.
pub fn with_config(args: Vec<std::ffi::OsString>) -> Result<Vec<std::ffi::OsString>> {
    if args.get(1).and_then(|a| a.to_str()) != Some("render") {
        return Ok(args);
    }
    let mut path = None;
    for (i, a) in args.iter().enumerate().skip(2) {
        match a.to_str() {
            Some("--config") => path = args.get(i + 1).cloned(),
            Some(s) if s.starts_with("--config=") => path = Some(s["--config=".len()..].into()),
            _ => {}
        }
    }
    let Some(path) = path else {
        return Ok(args);
    };
    let path = PathBuf::from(path);
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read the config file {}", path.display()))?;
    let table: toml::Table = text
        .parse()
        .with_context(|| format!("{}: not valid TOML", path.display()))?;
    let command = <RenderArgs as clap::Args>::augment_args(clap::Command::new("render"));
    let mut flags = Vec::new();
    for (key, value) in &table {
        let long = key.replace('_', "-");
        let Some(arg) = command
            .get_arguments()
            .find(|a| a.get_long() == Some(long.as_str()))
        else {
            bail!(
                "{}: unknown option '{key}' (the scene goes on the command line)",
                path.display()
            );
        };
        if long == "config" {
            bail!("{}: a config file cannot name another", path.display());
        }
        let is_flag = matches!(arg.get_action(), clap::ArgAction::SetTrue);
        let text = match value {
            toml::Value::Boolean(b) if is_flag => {
                if *b {
                    flags.push(format!("--{long}").into());
                }
                continue;
            }
            toml::Value::String(s) => s.clone(),
            toml::Value::Integer(i) => i.to_string(),
            toml::Value::Float(f) => f.to_string(),
            toml::Value::Array(items) => items
                .iter()
                .map(|v| match v {
                    toml::Value::String(s) => s.clone(),
                    other => other.to_string(),
                })
                .collect::<Vec<_>>()
                .join(","),
            other => bail!(
                "{}: '{key}' = {other}: not a value this option takes",
                path.display()
            ),
        };
        if is_flag {
            bail!("{}: '{key}' is a switch: true or false", path.display());
        }
        flags.push(format!("--{long}={text}").into());
    }
    let mut out = args[..2].to_vec();
    out.extend(flags);
    out.extend(args[2..].iter().cloned());
    Ok(out)
}

fn init_logging(default: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .try_init();
}

/// Runs one parsed command.
pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Render(args) => render_command(&args),
        Command::Scene(args) => scene_command(&args),
        Command::Bench(args) => crate::bench::run(&args),
        Command::Probe { url } => {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .context("cannot start the runtime")?;
            rt.block_on(clustrace_proto::probe(&url, Duration::from_secs(3)))
                .map_err(anyhow::Error::msg)?;
            println!("{url}: coordinator answers");
            Ok(())
        }
    }
}

fn scene_command(args: &SceneArgs) -> Result<()> {
    let builder = match args.name.as_str() {
        "cornell" => clustrace_common::procedural::cornell_box(),
        _ => clustrace_common::procedural::furnace(0.5, 1.0),
    };
    let text = builder.to_gltf();
    film::write_atomically(&args.output, |tmp| {
        std::fs::write(tmp, &text).map_err(|source| clustrace_common::Error::Io {
            path: args.output.clone(),
            source,
        })
    })?;
    Ok(())
}

/// A thread pool of `threads` threads (all cores when `None`).
pub fn thread_pool(threads: Option<usize>) -> Result<rayon::ThreadPool> {
    if threads == Some(0) {
        bail!("--threads must be at least 1");
    }
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads.unwrap_or(0))
        .build()
        .context("cannot start the thread pool")
}

fn render_command(args: &RenderArgs) -> Result<()> {
    let settings = args.settings();
    // Refuse unwritable outputs before any work, so nothing is lost at the end.
    for path in [
        Some(&args.output),
        args.png.as_ref(),
        args.stats_json.as_ref(),
    ]
    .into_iter()
    .flatten()
    {
        film::check_writable(path)
            .with_context(|| format!("cannot write output {}", path.display()))?;
    }
    let mut farm_job = args.farm.enabled().then(|| args.farm.job()).transpose()?;
    // Each pass in flight holds a pool thread while it waits for the farm: by default the
    // pool has a thread for each.
    let threads = args.threads.or_else(|| {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        (settings.passes_in_flight > cores).then_some(settings.passes_in_flight)
    });
    if threads.is_some_and(|t| t < settings.passes_in_flight) {
        tracing::warn!(
            "{} passes in flight on {} threads: some will run one after another",
            settings.passes_in_flight,
            threads.unwrap_or(1)
        );
    }
    let pool = thread_pool(threads)?;
    let start = Instant::now();
    let limits = LoadLimits {
        max_file_bytes: args.max_buffer_bytes,
        max_buffer_bytes: args.max_buffer_bytes,
        max_triangles: args.max_triangles,
        max_texture_side: args.max_texture_size,
        ..LoadLimits::default()
    };
    let loaded = gltf_load::load_with(&args.scene, &limits)?;
    let load_s = start.elapsed().as_secs_f64();
    let prepared = Prepared::new(loaded.scene);
    tracing::info!(
        "{}: {} triangles, {} materials, {} textures, {} lights ({} punctual), {} cameras; BVH {} nodes in {:.2} s",
        args.scene.display(),
        prepared.scene.triangle_count(),
        prepared.scene.materials.len(),
        prepared.scene.textures.len(),
        prepared.lights.len(),
        prepared.scene.punctual_lights.len(),
        prepared.scene.cameras.len(),
        prepared.bvh.node_count(),
        prepared.bvh_build_s
    );
    let features = clustrace_common::features::SceneFeatures::of(&prepared.scene);
    tracing::info!("{}: {}", args.scene.display(), features.summary());
    if args.preview_every == Some(0) {
        bail!("--preview-every must be at least 1");
    }
    // Checkpoints: the resumed state is read and checked before any work.
    let ckpt_dir = args.checkpoint.as_ref().or(args.resume.as_ref());
    let fingerprint = ckpt_dir.map(|_| {
        crate::checkpoint::fingerprint(&crate::checkpoint::scene_digest(&prepared.scene), &settings)
    });
    let resume = match (&args.resume, &fingerprint) {
        (Some(dir), Some(fp)) => {
            let r = crate::checkpoint::load(dir, fp)?;
            eprintln!(
                "clustrace: resuming {}: {} of {} paths already rendered",
                dir.display(),
                r.position.done,
                settings.paths()
            );
            Some(r)
        }
        _ => None,
    };
    let outputs = crate::output::Outputs {
        exr: args.output.clone(),
        png: args.png.clone(),
        aovs: args.aov.clone(),
    };
    let style = if args.quiet {
        crate::progress::Style::Quiet
    } else if std::io::stderr().is_terminal() {
        crate::progress::Style::Bars
    } else {
        crate::progress::Style::Lines
    };
    let mut observers: Vec<Arc<dyn render::Observer>> =
        vec![Arc::new(crate::progress::Progress::new(
            style,
            settings.paths(),
            settings.max_paths_in_flight as u64,
            settings.max_depth,
        ))];
    if let Some(every) = args.preview_every {
        observers.push(Arc::new(crate::output::Preview {
            outputs: outputs.clone(),
            every,
            written: Default::default(),
        }));
    }
    if let (Some(dir), Some(fp)) = (ckpt_dir, &fingerprint) {
        observers.push(Arc::new(crate::checkpoint::Checkpointer::new(
            dir,
            fp.clone(),
        )?));
    }
    if let Some(addr) = &args.http {
        let slot = Arc::new(std::sync::OnceLock::new());
        let live = crate::http::Live::new(
            crate::http::JobInfo {
                scene: args.scene.display().to_string(),
                width: settings.width,
                height: settings.height,
                spp: settings.spp,
                mode: settings.mode.name().into(),
                total: settings.paths(),
            },
            slot.clone(),
        );
        let local = crate::http::serve(addr, live.clone())?;
        eprintln!("clustrace: web page on http://{local}/");
        if let Some(job) = &mut farm_job {
            job.farm_slot = Some(slot);
        }
        observers.push(live);
    }
    let observer = Arc::new(render::observer::Fanout(observers));
    let prepared = Arc::new(prepared);
    let (output, farm_stats) = match farm_job {
        Some(job) => {
            let (out, farm) = render_on_farm(
                prepared.clone(),
                settings.clone(),
                job,
                Arc::new(pool),
                observer,
                resume,
            )?;
            (out, Some(farm))
        }
        None => {
            let backend = LocalBackend::new(prepared.bvh.clone());
            let out = pool.install(|| {
                render::render_from(&prepared, &settings, &backend, &*observer, resume)
            })?;
            (out, None)
        }
    };
    let mut stats = output.stats;
    stats.farm = farm_stats;
    stats.scene = crate::stats::SceneStats {
        path: args.scene.display().to_string(),
        triangles: prepared.scene.triangle_count() as u64,
        lights: prepared.lights.len() as u64,
        punctual_lights: prepared.scene.punctual_lights.len() as u64,
        bvh_nodes: prepared.bvh.node_count() as u64,
        bvh_bytes: prepared.bvh.memory_bytes() as u64,
        load_s,
        bvh_build_s: prepared.bvh_build_s,
        features,
    };
    outputs.write(&output.film)?;
    if let Some(path) = &args.stats_json {
        write_json(path, &stats)?;
    }
    tracing::info!(
        "rendered {} rays + {} shadow rays in {:.2} s ({:.2} M rays/s)",
        stats.totals.rays,
        stats.totals.shadow_rays,
        stats.totals.render_s,
        stats.totals.rays_per_s / 1e6
    );
    Ok(())
}

/// Writes `value` as pretty JSON to `path`, atomically.
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value).context("cannot serialize statistics")?;
    write_text(path, &text)
}

/// Writes `text` to `path`, atomically.
pub fn write_text(path: &Path, text: &str) -> Result<()> {
    film::write_atomically(path, |tmp| {
        std::fs::write(tmp, text).map_err(|source| clustrace_common::Error::Io {
            path: path.to_path_buf(),
            source,
        })
    })?;
    Ok(())
}

/// A feature switch on the command line.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Switch {
    /// On.
    #[default]
    On,
    /// Off.
    Off,
}
