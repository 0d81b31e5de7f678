//! `clustrace bench`: classic, wavefront, clustered (per-ray traversal) and clustered
//! (stream traversal) on the same scenes, settings and seed (hence the same rays, by
//! invariant 1) and the same BVH, in one run. Per scene and configuration it records
//! per-depth rays, node tests, node fetches and triangle tests per ray, the cluster-size
//! histogram, trace-phase rays/s (tracing only) and the time of the clustering stage, and
//! end-to-end rays/s (clustering and shading counted); each configuration renders
//! `--repeat` times and the median is kept. It checks that all images are bit-identical.
//! Results go to `<out>/bench.json` and `<out>/bench.md`.
//!
//! Also, per scene, the same depth-1 rays through three BVH layouts, and unsorted against
//! sorted against streamed, single-threaded ([`layouts`]).
//!
//! Scenes: the Cornell box and the Cornell box filled with spheres at about 10 k, 1 M and
//! 5 M triangles (`--huge`: and 20 M; `--quick`: 10 k and 100 k, smaller images, 100 k rays), generated here,
//! and the largest real model of `--shared` (MetalRoughSpheresNoTextures, 1 M triangles)
//! when it is there.

pub mod cache_misses;
pub mod convergence;
pub mod farm;
mod layouts;

use layouts::HOT_GROUP;
pub use layouts::TraceOnce;

/// The largest real model of ../shared/scenes (1 M triangles, 98 instanced spheres).
const REAL_MODEL: &str = "MetalRoughSpheresNoTextures/glTF-Binary/MetalRoughSpheresNoTextures.glb";

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use serde::Serialize;

use clustrace_common::bvh::{INTERLEAVE, SOLO_BELOW, STREAM_INTERLEAVE};
use clustrace_common::procedural;
use clustrace_common::scene::Scene;

use crate::backend::LocalBackend;
use crate::render::{self, Mode, Prepared, RenderSettings};
use crate::stats::RenderStats;
use clustrace_common::trace::Traversal;

use crate::cluster::ClusterPolicy;

/// The other benchmarks of `clustrace bench`.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum BenchWhat {
    /// Run time against error: renders at 1, 2, 4, … spp in each mode against a reference
    /// (convergence.json, .csv, .md and a log-log plot convergence.svg).
    Convergence(convergence::ConvergenceArgs),
    /// Cache misses and instructions per ray of each traversal order, counted by
    /// cachegrind's cache simulator (cache-misses.json and .md; needs valgrind).
    CacheMisses(cache_misses::CacheMissArgs),
}

/// Options of `clustrace bench`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// Another benchmark instead of the tracing one.
    #[command(subcommand)]
    pub what: Option<BenchWhat>,
    /// The scenes and the single-thread comparisons' rays.
    #[command(flatten)]
    pub source: RaySource,
    /// Add the 20 M-triangle scene (about 9 GB resident; a few minutes more).
    #[arg(long)]
    pub huge: bool,
    /// Directory for bench.json and bench.md.
    #[arg(long, default_value = "bench-results")]
    pub out: PathBuf,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Image width and height in pixels (default 512: one pass of 1 M paths at 4 spp;
    /// quick 96).
    #[arg(long)]
    pub size: Option<u32>,
    /// Samples per pixel (default 4, quick 2).
    #[arg(long)]
    pub spp: Option<u32>,
    /// Renders per mode; the one with the median time is reported (default 3, quick 1).
    #[arg(long)]
    pub repeat: Option<usize>,
    /// Most paths traced together, i.e. the rays of one depth of one pass (default 1 Mi:
    /// 512² pixels at 4 spp in one pass).
    #[arg(long)]
    pub paths_in_flight: Option<usize>,
    /// Only these configurations (the unsorted wavefront always runs, as the yardstick):
    /// classic, clustered, clustered-stream, clustered-auto, clustered-auto-stream,
    /// wavefront-again (the wavefront once more: the noise of the paired ratios).
    #[arg(long, value_delimiter = ',')]
    pub modes: Vec<String>,
    /// How rays are clustered.
    #[command(flatten)]
    pub cluster: crate::cli::ClusterArgs,
    /// Only the scenes whose name contains this.
    #[arg(long)]
    pub only: Option<String>,
    /// Write each scene's triangles, depth-1 rays and our hits into this directory, for
    /// `coordinator/scripts/embree_compare.py`.
    #[arg(long)]
    pub dump_rays: Option<PathBuf>,
    /// Skip the renders: only the single-thread comparisons on depth-1 rays.
    #[arg(long)]
    pub rays_only: bool,
    /// Also trace the depth-1 rays' clusters as streams that hand subtrees reached by fewer
    /// than each of these many rays to per-ray traversal (0: never), in three rounds, each
    /// against unsorted per-ray traversal of the same round.
    #[arg(long, value_delimiter = ',')]
    pub solo_sweep: Vec<usize>,
    /// With --solo-sweep (or alone, at the default hand-off): also sweep how many
    /// handed-over rays descend at once (1: one after another).
    #[arg(long, value_delimiter = ',')]
    pub interleave_sweep: Vec<usize>,
    /// Also trace the depth-1 rays by treelets of each of these sizes (KiB): deferred
    /// traversal, in three rounds, each against per-ray traversal and the clusters' streams
    /// of the same round.
    #[arg(long, value_delimiter = ',')]
    pub treelet_sweep: Vec<usize>,
    /// Rounds of the rays-only bounds (their table gives the median, lowest and highest
    /// ratio); more rounds for a steadier comparison of the stream filters, which each round
    /// traces in turn.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..))]
    pub bounds_rounds: u32,
    /// Instead: in process against a local farm of 1 and 2 worker processes (farm.json,
    /// farm.md); needs clustrace-worker built beside clustrace.
    #[arg(long)]
    pub farm: bool,
    /// Instead: per scene, prepare the rays-only benchmark's rays (at --ray-depth), trace
    /// them once as named, on one thread, and print the traversal's counts as a line of JSON
    /// (what `clustrace bench cache-misses` runs under the cache simulator).
    #[arg(long, value_enum)]
    pub trace_once: Option<TraceOnce>,
}

/// Which scenes `clustrace bench` prepares, and which of their rays its single-thread
/// comparisons trace: the options it shares with `clustrace bench cache-misses`, which
/// passes them on to the runs it simulates ([`RaySource::to_args`]).
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
pub struct RaySource {
    /// Small scenes, images and ray counts, for CI (`bench --quick` takes a minute or so).
    #[arg(long)]
    pub quick: bool,
    /// Where the shared sample models are (the real model of the benchmark is read there).
    #[arg(long, default_value = "../shared/scenes")]
    pub shared: PathBuf,
    /// Paths whose rays the single-thread comparisons trace (default 1 M, quick 100 k).
    #[arg(long)]
    pub rays: Option<u32>,
    /// The bounce at which the single-thread comparisons take those paths' rays (1: the
    /// camera rays' first bounce; paths that leave the scene before it are dropped).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    pub ray_depth: u32,
}

impl RaySource {
    /// The paths whose rays the single-thread comparisons trace: `--rays`, or 1 M (100 k
    /// with `--quick`).
    pub fn paths(&self) -> u32 {
        let default = if self.quick { 100_000 } else { 1_000_000 };
        self.rays.unwrap_or(default)
    }

    /// These options as the arguments of another `clustrace bench`, which parses them back
    /// to the same values.
    pub fn to_args(&self) -> Vec<std::ffi::OsString> {
        let mut args: Vec<std::ffi::OsString> = vec!["--shared".into(), self.shared.clone().into()];
        if self.quick {
            args.push("--quick".into());
        }
        if let Some(rays) = self.rays {
            args.extend(["--rays".into(), rays.to_string().into()]);
        }
        args.extend(["--ray-depth".into(), self.ray_depth.to_string().into()]);
        args
    }
}

/// One mode on one scene.
#[derive(Debug, Serialize)]
pub struct ModeResult {
    /// classic, wavefront or clustered.
    pub mode: String,
    /// End-to-end rays/s (closest + shadow rays over the render time).
    pub end_to_end_rays_per_s: f64,
    /// Trace-phase rays/s (rays over traversal time only; not separable in classic mode).
    pub trace_rays_per_s: Option<f64>,
    /// Seconds clustering (keys, sort, cut) over all depths.
    pub cluster_s: f64,
    /// Against the unsorted wavefront of the same round, one ratio per round (the two ran
    /// one after the other, so a burst of load on the machine hits both alike).
    pub paired: Option<PairedRatios>,
    /// Against both unsorted wavefronts of the round (`wavefront` and `wavefront-again`, the
    /// geometric mean of their rays/s), when both ran: the yardstick's own noise then adds
    /// half the variance to each ratio that one wavefront adds.
    pub paired_both: Option<PairedRatios>,
    /// The full statistics of the render.
    pub stats: RenderStats,
}

/// Per-round ratios of one configuration's rays/s to the unsorted wavefront's.
#[derive(Debug, Default, Serialize)]
pub struct PairedRatios {
    /// End to end.
    pub end_to_end: Vec<f64>,
    /// Trace phase, all depths.
    pub trace: Vec<f64>,
    /// Trace phase of the closest-hit rays, per depth (`[depth][round]`).
    pub depth_trace: Vec<Vec<f64>>,
}

/// A table of paired ratios under `caption`: one row per scene and mode of the ratios `of`
/// gives, where it gives any.
fn paired_table(
    md: &mut String,
    report: &BenchReport,
    caption: &str,
    of: impl Fn(&ModeResult) -> Option<&PairedRatios>,
) {
    md.push_str(&format!("\n{caption}:\n\n| scene | mode | end to end | trace phase | trace, depth 1 | trace, depth 2 |\n|---|---|---|---|---|---|\n"));
    let cell = |v: Option<&Vec<f64>>| v.map_or("n/a".into(), |v| ratio_cell(v));
    for s in &report.scenes {
        for m in &s.modes {
            let Some(p) = of(m) else {
                continue;
            };
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} |\n",
                s.scene,
                m.mode,
                cell(Some(&p.end_to_end)),
                cell(Some(&p.trace)),
                cell(p.depth_trace.get(1)),
                cell(p.depth_trace.get(2)),
            ));
        }
    }
}

/// `median [lowest, highest]` of ratios, or "n/a" for none.
fn ratio_cell(v: &[f64]) -> String {
    ratio_cell_to(v, 2)
}

/// [`ratio_cell`] to `decimals` decimals.
fn ratio_cell_to(v: &[f64], decimals: usize) -> String {
    if v.is_empty() {
        return "n/a".into();
    }
    let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    format!(
        "{:.decimals$}x [{lo:.decimals$}, {hi:.decimals$}]",
        median(v)
    )
}

/// [`ratio_cell`] and how many of the ratios exceed 1: for two configurations traced in turn
/// in each round, how often the first was the faster.
fn wins_cell(v: &[f64]) -> String {
    wins_cell_to(v, 2)
}

/// [`wins_cell`] to `decimals` decimals (three for ratios that differ from 1 by a per cent
/// or two).
fn wins_cell_to(v: &[f64], decimals: usize) -> String {
    if v.is_empty() {
        return "n/a".into();
    }
    let wins = v.iter().filter(|&&r| r > 1.0).count();
    format!(
        "{}, above 1 in {wins} of {}",
        ratio_cell_to(v, decimals),
        v.len()
    )
}

/// Median of `v` (NaN if empty).
fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => (v[n / 2 - 1] + v[n / 2]) / 2.0,
    }
}

/// Rays/s of a render: end to end, trace phase, and per depth of its closest-hit rays.
type Speeds = (f64, f64, Vec<f64>);

/// The [`Speeds`] of a render.
fn speeds(stats: &RenderStats) -> Speeds {
    let (rays, traverse_s) = stats.depths.iter().fold((0u64, 0f64), |(r, t), d| {
        (
            r + d.closest.rays + d.shadow.rays,
            t + d.closest.traverse_s + d.shadow.traverse_s,
        )
    });
    let per_depth = stats
        .depths
        .iter()
        .map(|d| d.closest.rays as f64 / d.closest.traverse_s.max(1e-9))
        .collect();
    (
        stats.totals.rays_per_s,
        rays as f64 / traverse_s.max(1e-9),
        per_depth,
    )
}

/// The paired ratios of `runs` (one per round) against `bases` (runs of the yardstick, the
/// same rounds): per round against the geometric mean of the bases' speeds in that round.
fn paired(runs: &[Speeds], bases: &[&[Speeds]]) -> PairedRatios {
    let mut p = PairedRatios::default();
    for (round, (re, rt, rd)) in runs.iter().enumerate() {
        let of_round = || bases.iter().map(move |b| &b[round]);
        p.end_to_end
            .push(re / geometric_mean(of_round().map(|b| b.0)));
        p.trace.push(rt / geometric_mean(of_round().map(|b| b.1)));
        for (d, x) in rd.iter().enumerate() {
            let Some(y) = of_round()
                .map(|b| b.2.get(d).copied())
                .collect::<Option<Vec<_>>>()
            else {
                break;
            };
            if p.depth_trace.len() <= d {
                p.depth_trace.push(Vec::new());
            }
            p.depth_trace[d].push(x / geometric_mean(y));
        }
    }
    p
}

/// The geometric mean of `v` (NaN if empty).
fn geometric_mean(v: impl IntoIterator<Item = f64>) -> f64 {
    let (sum, n) = v
        .into_iter()
        .fold((0.0, 0), |(s, n), x| (s + x.ln(), n + 1));
    (sum / f64::from(n)).exp()
}

/// One scene.
#[derive(Debug, Serialize)]
pub struct SceneResult {
    /// Scene name.
    pub scene: String,
    /// Triangles.
    pub triangles: usize,
    /// Seconds to build the BVH.
    pub bvh_build_s: f64,
    /// Whether the three modes gave bit-identical images.
    pub identical_images: bool,
    /// Per mode.
    pub modes: Vec<ModeResult>,
    /// BVH layouts compared on the same rays.
    pub layouts: layouts::LayoutResult,
}

/// The whole run.
#[derive(Debug, Serialize)]
pub struct BenchReport {
    /// The machine (CPU model and core count).
    pub machine: String,
    /// The command line.
    pub command: String,
    /// UTC date.
    pub date: String,
    /// Image size, spp, depth.
    pub settings: String,
    /// The bounce whose rays the single-thread comparisons trace (`--ray-depth`).
    pub ray_depth: u32,
    /// Per scene.
    pub scenes: Vec<SceneResult>,
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{cpu}, {cores} cores")
}

/// Today's UTC date as YYYY-MM-DD (civil-from-days, Howard Hinnant's algorithm).
pub fn utc_date() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs()) as i64;
    let z = secs.div_euclid(86_400) + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}")
}

/// A benchmark configuration: label, mode, traversal, sorting policy.
type Config = (&'static str, Mode, Traversal, ClusterPolicy);

/// Every configuration, in the order of the first round (each later round starts one
/// further on). The last is the unsorted wavefront again: its paired ratio to the
/// wavefront of the same round is the noise of two identical renders a few seconds apart,
/// against which the other ratios are read.
const CONFIGS: [Config; 7] = [
    (
        "classic",
        Mode::Classic,
        Traversal::PerRay,
        ClusterPolicy::Always,
    ),
    (
        "wavefront",
        Mode::Wavefront,
        Traversal::PerRay,
        ClusterPolicy::Always,
    ),
    (
        "clustered",
        Mode::Clustered,
        Traversal::PerRay,
        ClusterPolicy::Always,
    ),
    (
        "clustered-stream",
        Mode::Clustered,
        Traversal::Stream,
        ClusterPolicy::Always,
    ),
    (
        "clustered-auto",
        Mode::Clustered,
        Traversal::PerRay,
        ClusterPolicy::Auto,
    ),
    (
        "clustered-auto-stream",
        Mode::Clustered,
        Traversal::Stream,
        ClusterPolicy::Auto,
    ),
    (
        "wavefront-again",
        Mode::Wavefront,
        Traversal::PerRay,
        ClusterPolicy::Always,
    ),
];

/// The configurations to run: none for `--rays-only`, all without `--modes`, else the
/// unsorted wavefront (every ratio's yardstick) and the ones named.
fn configs(only_modes: &[String], rays_only: bool) -> Result<Vec<Config>> {
    if let Some(unknown) = only_modes
        .iter()
        .find(|m| !CONFIGS.iter().any(|c| c.0 == m.as_str()))
    {
        anyhow::bail!(
            "--modes: no configuration {unknown:?} (there are {})",
            CONFIGS.map(|c| c.0).join(", ")
        );
    }
    Ok(CONFIGS
        .into_iter()
        .filter(|c| {
            !rays_only
                && (only_modes.is_empty()
                    || c.0 == "wavefront"
                    || only_modes.iter().any(|m| m == c.0))
        })
        .collect())
}

fn bench_scene(
    name: &str,
    scene: Scene,
    settings: &RenderSettings,
    repeat: usize,
    rays_only: bool,
    only_modes: &[String],
    layouts: &layouts::Options,
) -> Result<SceneResult> {
    let triangles = scene.triangle_count();
    eprintln!("bench: {name}: {triangles} triangles, building the BVH");
    let prepared = Prepared::new(scene);
    let backend = LocalBackend::new(prepared.bvh.clone());
    let mut modes = Vec::new();
    let mut images = Vec::new();
    let configs = configs(only_modes, rays_only)?;
    // Repeat round-robin over the configurations, so that a burst of load on the shared
    // machine hits them all alike; keep each configuration's run of median render time.
    let mut runs: Vec<Vec<render::RenderOutput>> = configs.iter().map(|_| Vec::new()).collect();
    // Each round starts one configuration later than the one before. When the wavefront
    // always went first, the same wavefront later in the round was faster in seven of nine
    // scene runs (`wavefront-again` medians 0.88–1.07× end to end, 2026-12-16), a bias in
    // favour of every other configuration; now no configuration always takes that place.
    for round in 0..repeat.max(1) {
        for k in (0..configs.len()).map(|i| (i + round) % configs.len()) {
            let (label, mode, traversal, cluster_policy) = configs[k];
            let s = RenderSettings {
                mode,
                traversal,
                cluster_policy,
                ..settings.clone()
            };
            let t = Instant::now();
            let out = render::render(&prepared, &s, &backend, &render::Silent)?;
            eprintln!(
                "bench: {name}: {label} in {:.2} s",
                t.elapsed().as_secs_f64()
            );
            images.push(out.film.pixels());
            runs[k].push(out);
        }
    }
    let speeds_of: Vec<Vec<Speeds>> = runs
        .iter()
        .map(|r| r.iter().map(|o| speeds(&o.stats)).collect())
        .collect();
    let at = |name: &str| configs.iter().position(|c| c.0 == name);
    let (wavefront, again) = (at("wavefront"), at("wavefront-again"));
    let ratios: Vec<(Option<PairedRatios>, Option<PairedRatios>)> = configs
        .iter()
        .zip(&speeds_of)
        .map(|(&(label, mode, ..), r)| {
            // Classic mode's trace phase is not separable from its shading.
            let Some(w) = wavefront.filter(|_| label != "wavefront" && mode != Mode::Classic)
            else {
                return (None, None);
            };
            let both = again
                .filter(|_| label != "wavefront-again")
                .map(|a| paired(r, &[&speeds_of[w], &speeds_of[a]]));
            (Some(paired(r, &[&speeds_of[w]])), both)
        })
        .collect();
    for ((&(label, mode, _, _), mut runs), (paired, paired_both)) in
        configs.iter().zip(runs).zip(ratios)
    {
        runs.sort_by(|a, b| a.stats.totals.render_s.total_cmp(&b.stats.totals.render_s));
        let out = runs.swap_remove(runs.len() / 2);
        let stats = out.stats;
        let cluster_s = stats
            .depths
            .iter()
            .map(|d| d.closest.cluster_s + d.shadow.cluster_s)
            .sum();
        let (end_to_end, trace, _) = speeds(&stats);
        modes.push(ModeResult {
            mode: label.into(),
            end_to_end_rays_per_s: end_to_end,
            trace_rays_per_s: (mode != Mode::Classic).then_some(trace),
            cluster_s,
            paired,
            paired_both,
            stats,
        });
        images.push(out.film.pixels());
    }
    let identical_images = images.windows(2).all(|w| {
        w[0].iter()
            .zip(&w[1])
            .all(|(a, b)| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()))
    });
    Ok(SceneResult {
        scene: name.into(),
        triangles,
        bvh_build_s: prepared.bvh_build_s,
        identical_images,
        modes,
        layouts: layouts::compare(&prepared, &settings.cluster, name, layouts)?,
    })
}

fn markdown(report: &BenchReport) -> String {
    let mut md = format!(
        "Machine: {}\nCommand: `{}`\nDate: {}\nSettings: {}\n\n",
        report.machine, report.command, report.date, report.settings
    );
    md.push_str("| scene | triangles | mode | end-to-end Mrays/s | trace Mrays/s | cluster s | identical |\n|---|---:|---|---:|---:|---:|---|\n");
    for s in &report.scenes {
        for m in &s.modes {
            md.push_str(&format!(
                "| {} | {} | {} | {:.2} | {} | {:.3} | {} |\n",
                s.scene,
                s.triangles,
                m.mode,
                m.end_to_end_rays_per_s / 1e6,
                m.trace_rays_per_s
                    .map_or("n/a".into(), |r| format!("{:.2}", r / 1e6)),
                m.cluster_s,
                s.identical_images
            ));
        }
    }
    md.push_str("\nBVH layouts, same depth-1 rays, one thread, our watertight triangle test in each:\n\n| scene | rays | ours BVH4 Mrays/s | obvhs BVH2 Mrays/s | obvhs CWBVH Mrays/s | CWBVH build s | t differs (ours vs CWBVH) |\n|---|---:|---:|---:|---:|---:|---:|\n");
    for s in &report.scenes {
        let l = &s.layouts;
        md.push_str(&format!(
            "| {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {} |\n",
            s.scene,
            l.rays,
            l.ours_mrays_per_s,
            l.obvhs_bvh2_mrays_per_s,
            l.obvhs_cwbvh_mrays_per_s,
            l.cwbvh_build_s,
            l.cwbvh_disagreements
        ));
    }
    md.push_str(&format!("\nSorting and streaming, the same depth-1 rays, one thread, our BVH4:\n\n| scene | rays | clusters | cluster s | unsorted per-ray Mrays/s | unsorted per-ray, {INTERLEAVE} at once, Mrays/s | sorted per-ray Mrays/s | stream Mrays/s | node tests/ray per-ray | node tests/ray stream | of which filtering shared nodes | of which where no rays part | node fetches/ray stream | live rays per leaf list the stream reached | of the stream's triangle tests, made there |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"));
    for s in &report.scenes {
        let l = &s.layouts;
        md.push_str(&format!(
            "| {} | {} | {} | {:.3} | {:.2} | {:.2} | {:.2} | {:.2} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} | {:.0} % |\n",
            s.scene,
            l.rays,
            l.clusters,
            l.cluster_s,
            l.ours_mrays_per_s,
            l.interleaved_per_ray_mrays_per_s,
            l.sorted_per_ray_mrays_per_s,
            l.sorted_stream_mrays_per_s,
            l.per_ray_node_tests_per_ray,
            l.stream_node_tests_per_ray,
            l.stream_filter_node_tests_per_ray,
            l.stream_unsplit_node_tests_per_ray,
            l.stream_node_fetches_per_ray,
            l.stream_leaf_rays_per_list,
            100.0 * l.stream_leaf_tri_share
        ));
    }
    let bounds_rounds = report
        .scenes
        .first()
        .map_or(0, |s| s.layouts.bounds.rounds.len());
    md.push_str(&format!("\nBounds on the same depth-1 rays, one thread, our BVH4 (`layouts::Bounds`), ratios of rates measured back to back, median of {bounds_rounds} rounds [lowest, highest]: traversal with hot caches (each ray or cluster traced twice in a row, the second trace timed) against cold, the rays ordered by their own closest hit point against unsorted (per ray, {INTERLEAVE} at once) and against the clusters (streams), and the clusters' streams against unsorted per-ray traversal {INTERLEAVE} at once and against it with the rays in the order of their pixels (as a render's wavefront follows its tiles), the clusters' streams filtering two rays per instruction (AVX2, where the CPU has it) against the portable filter's one, and testing a ray in each lane (sixteen with AVX-512, eight with AVX2, where the CPU has them; n/a elsewhere) against two rays per instruction and against one, and the streams leaving a subtree handed over to a ray whose descent is running to that descent (the default) against giving it a descent of its own, and the streams reading their rays in sequence, copied into cluster order first (as every stream of this table but this one does) against gathering each cluster's rays by id from the rays in the order they were made (as a render's streams gather them from its paths), and the streams testing the rays of a list that reaches a leaf a ray per lane, a triangle at a time, against a ray at a time, four triangles at a time (these six traced in turn, each round starting one later; their cells also count the rounds where the first was faster); last, per-ray traversal {INTERLEAVE} at once in pixel order by groups of {HOT_GROUP} rays, each group traced three times in a row, the second time in the same order and the third in the reverse order, against the first: the second finds the caches warm and every branch going the way it went a moment ago, the third the same caches but the branches in another sequence, so the third shows what misses cost and the second adds what mispredicted branches cost:\n\n| scene | per-ray, hot / cold | streams, hot / cold | endpoint order / unsorted, per ray {INTERLEAVE} at once | endpoint order / clusters, streams | cluster streams / unsorted {INTERLEAVE} at once | cluster streams / pixel order {INTERLEAVE} at once | streams, two rays per filter instruction / one | streams, a ray per lane / two rays per instruction | a ray per lane / one ray per instruction | subtrees left to running descents / given their own | rays read in sequence / gathered by id | leaf lists, a ray per lane / a ray at a time | node fetches/ray, endpoint streams | per ray {INTERLEAVE} at once by groups: again in the same order / first | again in the reverse order / first |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---:|---|---|\n"));
    for s in &report.scenes {
        let r = &s.layouts.bounds.rounds;
        let ratio = |f: &dyn Fn(&layouts::BoundsRound) -> f64| {
            ratio_cell(&r.iter().map(f).collect::<Vec<_>>())
        };
        let wins = |f: &dyn Fn(&layouts::BoundsRound) -> f64| {
            wins_cell(&r.iter().map(f).collect::<Vec<_>>())
        };
        let lanes = |f: &dyn Fn(&layouts::BoundsRound) -> f64| {
            if r.iter().all(|b| b.ray_lanes > 0) {
                wins(f)
            } else {
                "n/a".to_string()
            }
        };
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.2} | {} | {} |\n",
            s.scene,
            ratio(&|b| b.hot_per_ray / b.cold_per_ray),
            ratio(&|b| b.hot_stream / b.cold_stream),
            ratio(&|b| b.endpoint_interleaved / b.unsorted_interleaved),
            ratio(&|b| b.endpoint_stream / b.cold_stream),
            ratio(&|b| b.cold_stream / b.unsorted_interleaved),
            ratio(&|b| b.cold_stream / b.pixel_interleaved),
            wins(&|b| b.pair_stream / b.portable_stream),
            lanes(&|b| b.default_stream / b.pair_stream),
            lanes(&|b| b.default_stream / b.portable_stream),
            wins(&|b| b.default_stream / b.undeferred_stream),
            wins(&|b| b.default_stream / b.gathered_stream),
            lanes(&|b| b.default_stream / b.ray_leaf_stream),
            r.last()
                .map_or(0.0, |b| b.endpoint_stream_node_fetches_per_ray),
            ratio(&|b| b.pixel_grouped_again / b.pixel_grouped_first),
            ratio(&|b| b.pixel_grouped_reversed / b.pixel_grouped_first),
        ));
    }
    let settings = layouts::paired_settings();
    md.push_str(&format!(
        "\nThe clusters' streams with the default settings (hand-off below {SOLO_BELOW}, \
         {STREAM_INTERLEAVE} descents at once) against each of these, the same rays, one \
         thread, traced in passes over the clusters so that each cluster is traced once with \
         each setting from cold caches, the settings taking turns from cluster to cluster; \
         per round the time with the setting over the time with the default (above 1: the \
         default is the faster), median of {bounds_rounds} rounds [lowest, highest]:\n\n\
         | scene | {} |\n|---|{}\n",
        settings
            .iter()
            .map(|(name, _)| name.as_str())
            .collect::<Vec<_>>()
            .join(" | "),
        "---|".repeat(settings.len()),
    ));
    for s in &report.scenes {
        let cells: Vec<String> = (0..settings.len())
            .map(|j| {
                let v: Vec<f64> = s
                    .layouts
                    .bounds
                    .rounds
                    .iter()
                    .filter_map(|b| b.paired.get(j).copied())
                    .collect();
                wins_cell_to(&v, 3)
            })
            .collect();
        md.push_str(&format!("| {} | {} |\n", s.scene, cells.join(" | ")));
    }
    if report
        .scenes
        .iter()
        .any(|s| !s.layouts.solo_sweep.is_empty())
    {
        md.push_str("\nStreams handing small subtrees to per-ray traversal, the same depth-1 rays and clusters, one thread, against unsorted per-ray traversal (four-wide) of the same round, and beside unsorted per-ray traversal as many rays at once as the stream's descents (the wavefront's traversal at that setting, four-wide, traced just before); where the CPU has AVX2 each setting also over the eight-wide tree (an experiment):\n\n| scene | round | node width | hand-off below | descents at once | stream Mrays/s | against unsorted | per ray as many at once, Mrays/s | node tests/ray | node fetches/ray |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
        for s in &report.scenes {
            for r in &s.layouts.solo_sweep {
                md.push_str(&format!(
                    "| {} | {} | {} | {} | {} | {:.3} | {:.2}× | {:.3} | {:.1} | {:.2} |\n",
                    s.scene,
                    r.round,
                    r.width,
                    r.solo_below,
                    r.interleave,
                    r.mrays_per_s,
                    r.against_unsorted,
                    r.per_ray_at_once_mrays_per_s,
                    r.node_tests_per_ray,
                    r.node_fetches_per_ray
                ));
            }
        }
    }
    if report
        .scenes
        .iter()
        .any(|s| !s.layouts.treelet_sweep.is_empty())
    {
        md.push_str(&format!("\nDeferred traversal by treelets, the same depth-1 rays, one thread, against unsorted per-ray traversal {INTERLEAVE} at once of the same round (the clusters' streams of the round likewise); entries are (ray, treelet) pairs:\n\n| scene | round | treelet limit KiB | treelets | Mrays/s | against per-ray | streams against per-ray | first-pass entries/ray | second-pass entries/ray | culled/ray | node tests/ray | hits differing |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"));
        for s in &report.scenes {
            for r in &s.layouts.treelet_sweep {
                md.push_str(&format!(
                    "| {} | {} | {} | {} | {:.3} | {:.2}× | {:.2}× | {:.2} | {:.2} | {:.2} | {:.1} | {} |\n",
                    s.scene,
                    r.round,
                    r.limit_bytes >> 10,
                    r.treelets,
                    r.mrays_per_s,
                    r.against_interleaved,
                    r.streams_against_interleaved,
                    r.first_pass_per_ray,
                    r.second_pass_per_ray,
                    r.culled_per_ray,
                    r.node_tests_per_ray,
                    r.disagreements
                ));
            }
        }
    }
    if report
        .scenes
        .iter()
        .any(|s| !s.layouts.eight_wide.is_empty())
    {
        md.push_str(&format!("\nEight-wide nodes (an experiment: no render uses them), the same depth-1 rays, one thread, back to back with the four-wide tree in each round; the same leaves, boxes tested in the eight lanes of AVX2 with the four-wide test's operations:\n\n| scene | round | nodes, four / eight | one at a time, four Mrays/s | eight | eight / four | {INTERLEAVE} at once, four Mrays/s | eight | eight / four | node visits/ray, four / eight | node tests/ray, four / eight | hits differing |\n|---|---:|---|---:|---:|---:|---:|---:|---:|---|---|---:|\n"));
        for s in &report.scenes {
            for (k, r) in s.layouts.eight_wide.iter().enumerate() {
                md.push_str(&format!(
                    "| {} | {k} | {} / {} | {:.3} | {:.3} | {:.2}× | {:.3} | {:.3} | {:.2}× | {:.1} / {:.1} | {:.1} / {:.1} | {} |\n",
                    s.scene,
                    r.four_nodes,
                    r.eight_nodes,
                    r.four_one,
                    r.eight_one,
                    r.eight_one / r.four_one,
                    r.four_interleaved,
                    r.eight_interleaved,
                    r.eight_interleaved / r.four_interleaved,
                    r.four_node_visits_per_ray,
                    r.eight_node_visits_per_ray,
                    r.four_node_tests_per_ray,
                    r.eight_node_tests_per_ray,
                    r.disagreements
                ));
            }
        }
        md.push_str(&format!("\nThe same trees under the streams, the same rounds: the clusters' streams against per-ray traversal {INTERLEAVE} at once in pixel order (the order a render's wavefront meets the rays), each tree against itself and against the other, the rays copied into each order first:\n\n| scene | round | streams, four Mrays/s | eight | eight / four | pixel order {INTERLEAVE} at once, four Mrays/s | eight | eight / four | streams / pixel order, four | eight | stream node fetches/ray, four / eight | stream hits differing |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|\n"));
        for s in &report.scenes {
            for (k, r) in s.layouts.eight_wide.iter().enumerate() {
                md.push_str(&format!(
                    "| {} | {k} | {:.3} | {:.3} | {:.2}× | {:.3} | {:.3} | {:.2}× | {:.2}× | {:.2}× | {:.1} / {:.1} | {} |\n",
                    s.scene,
                    r.four_stream,
                    r.eight_stream,
                    r.eight_stream / r.four_stream,
                    r.four_pixel_interleaved,
                    r.eight_pixel_interleaved,
                    r.eight_pixel_interleaved / r.four_pixel_interleaved,
                    r.four_stream / r.four_pixel_interleaved,
                    r.eight_stream / r.eight_pixel_interleaved,
                    r.four_stream_fetches_per_ray,
                    r.eight_stream_fetches_per_ray,
                    r.stream_disagreements
                ));
            }
        }
    }
    if report.scenes.iter().all(|s| s.modes.is_empty()) {
        return md;
    }
    paired_table(
        &mut md,
        report,
        "Paired against the unsorted wavefront: per round the ratio of rays/s to the wavefront's of the same round, median over the rounds [lowest, highest]; `wavefront-again` is the same wavefront rendered again in the round, so its spread is the noise of the others",
        |m| m.paired.as_ref(),
    );
    if report
        .scenes
        .iter()
        .any(|s| s.modes.iter().any(|m| m.paired_both.is_some()))
    {
        paired_table(
            &mut md,
            report,
            "Paired against both unsorted wavefronts of the round: per round the ratio of rays/s to the geometric mean of `wavefront`'s and `wavefront-again`'s, median over the rounds [lowest, highest]. The yardstick's own noise adds half the variance to these ratios that it adds to those above",
            |m| m.paired_both.as_ref(),
        );
    }
    md.push_str("\nPer depth, closest-hit rays, with the shadow rays their hits sent (hits and occlusions are the same in every mode): unsorted wavefront (per ray) against clustered-stream:\n\n| scene | depth | rays | of which hit | shadow rays | of which occluded | node tests/ray wavefront | node tests/ray stream | node fetches/ray stream | tris/ray stream | trace Mrays/s wavefront | trace Mrays/s stream | clusters | mean cluster size | histogram (2^i..2^(i+1)) |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|\n");
    let share = |part: u64, all: u64| format!("{:.1} %", 100.0 * part as f64 / all.max(1) as f64);
    for s in &report.scenes {
        let wf = s.modes.iter().find(|m| m.mode == "wavefront");
        let cl = s.modes.iter().find(|m| m.mode == "clustered-stream");
        if let (Some(wf), Some(cl)) = (wf, cl) {
            for (w, c) in wf.stats.depths.iter().zip(&cl.stats.depths) {
                let mean = c.closest.rays as f64 / c.closest.clusters.max(1) as f64;
                md.push_str(&format!(
                    "| {} | {} | {} | {} | {} | {} | {:.1} | {:.1} | {:.2} | {:.1} | {:.2} | {:.2} | {} | {:.1} | {:?} |\n",
                    s.scene,
                    c.depth,
                    c.closest.rays,
                    share(c.closest.found, c.closest.rays),
                    c.shadow.rays,
                    share(c.shadow.found, c.shadow.rays),
                    w.node_tests_per_ray,
                    c.node_tests_per_ray,
                    c.node_fetches_per_ray,
                    c.tri_tests_per_ray,
                    w.closest.rays as f64 / w.closest.traverse_s.max(1e-9) / 1e6,
                    c.closest.rays as f64 / c.closest.traverse_s.max(1e-9) / 1e6,
                    c.closest.clusters,
                    mean,
                    c.closest.cluster_sizes.counts
                ));
            }
        }
    }
    // The single-thread tables name their rays by the bounce they were made at.
    md.replace("depth-1 rays", &format!("depth-{} rays", report.ray_depth))
}

/// Runs the benchmark.
pub fn run(args: &BenchArgs) -> Result<()> {
    match &args.what {
        Some(BenchWhat::Convergence(c)) => return convergence::run(c),
        Some(BenchWhat::CacheMisses(c)) => return cache_misses::run(c),
        None => {}
    }
    if args.farm {
        return farm::run(args);
    }
    let pool = crate::cli::thread_pool(args.threads)?;
    let size = args
        .size
        .unwrap_or(if args.source.quick { 96 } else { 512 });
    let spp = args.spp.unwrap_or(if args.source.quick { 2 } else { 4 });
    let repeat = args.repeat.unwrap_or(if args.source.quick { 1 } else { 3 });
    let layout_rays = args.source.paths();
    let settings = RenderSettings {
        width: size,
        height: size,
        spp,
        max_depth: 5,
        cluster: args.cluster.params(),
        max_paths_in_flight: args
            .paths_in_flight
            .unwrap_or(RenderSettings::default().max_paths_in_flight),
        ..RenderSettings::default()
    };
    type MakeScene = Box<dyn Fn() -> Result<Scene> + Sync>;
    let mut scenes: Vec<(String, MakeScene)> = vec![(
        "cornell-box".into(),
        Box::new(|| Ok(procedural::cornell_box().to_scene())),
    )];
    let sizes: &[usize] = match (args.source.quick, args.huge) {
        (true, _) => &[10_000, 100_000],
        (false, false) => &[10_000, 1_000_000, 5_000_000],
        (false, true) => &[10_000, 1_000_000, 5_000_000, 20_000_000],
    };
    for &n in sizes {
        scenes.push((
            format!("spheres-{}k", n / 1000),
            Box::new(move || Ok(procedural::cornell_spheres(n).to_scene())),
        ));
    }
    // The largest real model of the shared scenes, when they are there.
    let real = args.source.shared.join(REAL_MODEL);
    if !args.source.quick && real.is_file() {
        scenes.push((
            "metal-rough-spheres".into(),
            Box::new(move || Ok(clustrace_common::gltf_load::load(&real)?.scene)),
        ));
    } else if !args.source.quick {
        eprintln!(
            "bench: skipped the real model: {} is absent",
            real.display()
        );
    }
    if let Some(d) = &args.dump_rays {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    let mut results = Vec::new();
    for (name, make) in &scenes {
        if args
            .only
            .as_ref()
            .is_some_and(|o| !name.contains(o.as_str()))
        {
            continue;
        }
        let scene = make()?;
        if let Some(what) = args.trace_once {
            let prepared = Prepared::new(scene);
            let counts = pool.install(|| {
                layouts::trace_once(
                    &prepared,
                    &settings.cluster,
                    layout_rays,
                    args.source.ray_depth,
                    what,
                )
            });
            println!("{}", serde_json::to_string(&counts)?);
            continue;
        }
        // A model without emitters is lit by a white sky (else it would render black, and
        // the dark-scene skip would trace nothing).
        let lit = RenderSettings {
            background: if scene.materials.iter().any(|m| m.is_emissive())
                || !scene.punctual_lights.is_empty()
            {
                settings.background
            } else {
                glam::Vec3::ONE
            },
            ..settings.clone()
        };
        let r = pool.install(|| {
            bench_scene(
                name,
                scene,
                &lit,
                repeat,
                args.rays_only,
                &args.modes,
                &layouts::Options {
                    rays: layout_rays,
                    depth: args.source.ray_depth,
                    dump: args.dump_rays.clone(),
                    solo_sweep: args.solo_sweep.clone(),
                    interleave_sweep: args.interleave_sweep.clone(),
                    treelet_sweep: args.treelet_sweep.clone(),
                    bounds_rounds: args.bounds_rounds as usize,
                },
            )
        })?;
        results.push(r);
    }
    if args.trace_once.is_some() {
        return Ok(());
    }
    let report = BenchReport {
        machine: machine(),
        command: std::env::args().collect::<Vec<_>>().join(" "),
        date: utc_date(),
        settings: format!(
            "{size}x{size}, {spp} spp, max depth {}, {} paths in flight, {} threads, median of {repeat} renders per mode",
            settings.max_depth,
            settings.max_paths_in_flight,
            pool.current_num_threads()
        ),
        ray_depth: args.source.ray_depth,
        scenes: results,
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    crate::cli::write_json(&args.out.join("bench.json"), &report)?;
    let md = markdown(&report);
    crate::cli::write_text(&args.out.join("bench.md"), &md)?;
    println!("{md}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(c: &[Config]) -> Vec<&'static str> {
        c.iter().map(|c| c.0).collect()
    }

    #[test]
    fn ray_sources_arguments_parse_back_to_the_same_options() {
        #[derive(clap::Parser)]
        struct Command {
            #[command(flatten)]
            source: RaySource,
        }
        let parse = |argv: Vec<std::ffi::OsString>| {
            use clap::Parser;
            Command::try_parse_from(std::iter::once("bench".into()).chain(argv))
                .expect("valid options")
                .source
        };
        for argv in [
            vec![],
            vec!["--quick"],
            vec![
                "--rays",
                "5000",
                "--ray-depth",
                "3",
                "--shared",
                "models/here",
            ],
            vec!["--quick", "--rays", "7"],
        ] {
            let source = parse(argv.iter().map(Into::into).collect());
            assert_eq!(parse(source.to_args()), source, "{argv:?}");
        }
        let deep = parse(vec!["--ray-depth".into(), "2".into()]);
        assert_ne!(deep, parse(vec![]), "the depth is read");
    }

    #[test]
    fn modes_select_configurations_beside_the_wavefront_and_unknown_ones_are_refused() {
        assert_eq!(configs(&[], false).expect("all").len(), CONFIGS.len());
        assert!(configs(&[], true).expect("none").is_empty());
        let only = [
            "wavefront-again".to_string(),
            "clustered-stream".to_string(),
        ];
        assert_eq!(
            names(&configs(&only, false).expect("known names")),
            ["wavefront", "clustered-stream", "wavefront-again"]
        );
        let err = configs(&["streamed".to_string()], false).expect_err("an unknown name");
        assert!(
            err.to_string().contains("no configuration \"streamed\""),
            "{err}"
        );
    }

    #[test]
    fn a_wins_cell_counts_the_rounds_where_the_first_was_faster() {
        assert_eq!(
            wins_cell(&[1.05, 0.94, 1.17, 1.0, 0.98]),
            "1.00x [0.94, 1.17], above 1 in 2 of 5"
        );
        assert_eq!(wins_cell(&[]), "n/a");
    }

    #[test]
    fn paired_ratios_divide_by_the_geometric_mean_of_the_rounds_yardsticks() {
        let close = |a: &[f64], b: &[f64]| {
            a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12)
        };
        // Two rounds; the second wavefront run (again) is faster in round 0, slower in 1.
        let runs: Vec<Speeds> = vec![(6.0, 12.0, vec![3.0, 6.0]), (6.0, 12.0, vec![3.0, 6.0])];
        let wavefront: Vec<Speeds> = vec![(2.0, 4.0, vec![1.0, 2.0]), (3.0, 3.0, vec![1.0, 4.0])];
        let again: Vec<Speeds> = vec![(8.0, 16.0, vec![4.0, 8.0]), (3.0, 12.0, vec![1.0, 1.0])];
        let one = paired(&runs, &[&wavefront]);
        assert!(close(&one.end_to_end, &[3.0, 2.0]), "{one:?}");
        assert!(close(&one.trace, &[3.0, 4.0]), "{one:?}");
        assert!(close(&one.depth_trace[1], &[3.0, 1.5]), "{one:?}");
        let both = paired(&runs, &[&wavefront, &again]);
        // sqrt(2 * 8) = 4, sqrt(3 * 3) = 3; sqrt(4 * 16) = 8, sqrt(3 * 12) = 6.
        assert!(close(&both.end_to_end, &[1.5, 2.0]), "{both:?}");
        assert!(close(&both.trace, &[1.5, 2.0]), "{both:?}");
        assert!(close(&both.depth_trace[0], &[1.5, 3.0]), "{both:?}");
        assert!(close(&both.depth_trace[1], &[1.5, 3.0]), "{both:?}");
        // A depth the yardstick did not reach has no ratio.
        let shallow: Vec<Speeds> = vec![(1.0, 1.0, vec![1.0]), (1.0, 1.0, vec![1.0])];
        let cut = paired(&runs, &[&wavefront, &shallow]);
        assert_eq!(cut.depth_trace.len(), 1, "{cut:?}");
    }
}
