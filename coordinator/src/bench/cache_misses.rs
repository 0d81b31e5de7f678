//! `clustrace bench cache-misses`: cache misses and instructions per ray of each traversal
//! order, counted by a cache simulator, where the CPU's own counters cannot be read (`perf
//! stat` reports them "not supported" in the virtual machines we run on).
//!
//! For each scene and simulated last-level cache size it runs this program under
//! `valgrind --tool=cachegrind --cache-sim=yes` once per [`TraceOnce`]: the same preparation
//! (the depth-1 rays of the rays-only benchmark, their clustering, their copies in pixel and
//! cluster order) and then one trace of them, or none. A run's counts less those of the run
//! that traces nothing are the trace's own. Cachegrind simulates a first-level data cache
//! and a last-level cache, nothing between, and one thread; it counts the same for the same
//! binary and input whatever else the machine is doing, so these figures carry none of the
//! timing noise of the shared machine (a run's instruction count is repeatable; its cache
//! misses may move by a little with the heap's addresses). Writes `cache-misses.json` and
//! `cache-misses.md`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use serde::Serialize;

use super::RaySource;
use super::layouts::{TraceOnce, TraceOnceCounts};

/// Options of `clustrace bench cache-misses`.
#[derive(Debug, Clone, clap::Args)]
pub struct CacheMissArgs {
    /// Directory for cache-misses.json and cache-misses.md.
    #[arg(long, default_value = "bench-results")]
    pub out: PathBuf,
    /// The scenes, by their names in `clustrace bench` (default: spheres-10k, spheres-1000k
    /// and spheres-5000k; with --quick spheres-10k and spheres-100k).
    #[arg(long, value_delimiter = ',')]
    pub scenes: Vec<String>,
    /// Simulated last-level cache sizes, KiB (16-way, 64-byte lines; powers of two, at
    /// least 1024 bytes a way): 16384 as on the Zen 2 EPYC; 512 models its second level.
    #[arg(long, value_delimiter = ',', default_values_t = [16384])]
    pub ll_kib: Vec<u32>,
    /// The scenes' sizes and the rays traced, as in `clustrace bench` (`--quick`: the
    /// small scenes and 100 k rays).
    #[command(flatten)]
    pub source: RaySource,
    /// Simulations at once (default: all cores; each is one thread).
    #[arg(long)]
    pub jobs: Option<usize>,
}

/// The simulated first-level data (and instruction) cache: 32 KiB, 8-way, 64-byte lines, as
/// on the Zen and recent Xeon cores we run on.
const L1: &str = "32768,8,64";

/// One simulation: a scene, a last-level cache size and what was traced.
#[derive(Debug, Serialize)]
pub struct SimRun {
    /// The scene's name in `clustrace bench`.
    pub scene: String,
    /// The simulated last-level cache's size.
    pub ll_bytes: u64,
    /// What the run traced after the preparation.
    pub trace: TraceOnce,
    /// The traversal's own counts (all zero but rays and clusters for `none`).
    pub counts: TraceOnceCounts,
    /// Cachegrind's totals for the whole run: Ir (instructions), Dr and Dw (data reads and
    /// writes), D1mr and D1mw (their first-level misses), DLmr and DLmw (their last-level
    /// misses), I1mr and ILmr (instruction fetch misses).
    pub events: BTreeMap<String, u64>,
    /// Wall time of the simulation.
    pub seconds: f64,
}

/// Everything `clustrace bench cache-misses` measured.
#[derive(Debug, Serialize)]
pub struct CacheMissReport {
    /// The CPU and its cores.
    pub machine: String,
    /// The command line.
    pub command: String,
    /// The UTC date, YYYY-MM-DD.
    pub date: String,
    /// `valgrind --version`.
    pub valgrind: String,
    /// The bounce whose rays were traced (`--ray-depth`).
    pub ray_depth: u32,
    /// Every simulation, scene by scene, cache size by cache size.
    pub runs: Vec<SimRun>,
}

/// The events of `run` less those of `base`, per ray of `run`.
fn per_ray(run: &SimRun, base: &SimRun, events: &[&str]) -> f64 {
    let sum = |r: &SimRun| -> i128 {
        events
            .iter()
            .map(|e| i128::from(r.events.get(*e).copied().unwrap_or(0)))
            .sum()
    };
    (sum(run) - sum(base)) as f64 / run.counts.rays.max(1) as f64
}

/// Reads cachegrind's `events:` and `summary:` lines from its output file.
fn parse_cachegrind(text: &str) -> Result<BTreeMap<String, u64>> {
    let field = |key: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix(key))
            .with_context(|| format!("no {key:?} line in cachegrind's output"))
    };
    let names: Vec<&str> = field("events:")?.split_whitespace().collect();
    let values = field("summary:")?
        .split_whitespace()
        .map(|v| {
            v.parse::<u64>()
                .with_context(|| format!("bad count {v:?} in cachegrind's summary"))
        })
        .collect::<Result<Vec<_>>>()?;
    if names.len() != values.len() {
        bail!(
            "cachegrind's summary has {} counts for {} events",
            values.len(),
            names.len()
        );
    }
    Ok(names.into_iter().map(String::from).zip(values).collect())
}

/// Runs one simulation of this program's `bench --trace-once`.
fn simulate(args: &CacheMissArgs, scene: &str, ll_bytes: u64, trace: TraceOnce) -> Result<SimRun> {
    let exe = std::env::current_exe().context("cannot find this program's path")?;
    // Linux names the file of a running program that was replaced (rebuilt) so.
    if exe.to_string_lossy().ends_with(" (deleted)") {
        bail!(
            "{} was replaced while the simulations ran (rebuilt?): run them from a copy of \
             the program",
            exe.display()
        );
    }
    let out_file = std::env::temp_dir().join(format!(
        "clustrace-cachegrind-{}-{scene}-{ll_bytes}-{trace:?}.out",
        std::process::id()
    ));
    let trace_name = serde_json::to_value(trace)?
        .as_str()
        .unwrap_or_default()
        .to_string();
    let mut cmd = Command::new("valgrind");
    cmd.arg("--tool=cachegrind")
        .arg("--cache-sim=yes")
        .arg(format!("--I1={L1}"))
        .arg(format!("--D1={L1}"))
        .arg(format!("--LL={ll_bytes},16,64"))
        .arg(format!("--cachegrind-out-file={}", out_file.display()))
        .arg(&exe)
        .args(["bench", "--threads", "1", "--only", scene, "--trace-once"])
        .arg(&trace_name)
        .args(args.source.to_args());
    let start = Instant::now();
    let output = cmd
        .output()
        .context("cannot run valgrind (Debian's package `valgrind`)")?;
    let seconds = start.elapsed().as_secs_f64();
    let text = std::fs::read_to_string(&out_file);
    // Whatever happened, the simulator's file is not kept.
    let _ = std::fs::remove_file(&out_file);
    if !output.status.success() {
        let stderr = String::from_utf8_lossy(&output.stderr);
        let tail: Vec<&str> = stderr.lines().rev().take(15).collect();
        bail!(
            "the simulation of {scene}, {trace_name} failed ({}):\n{}",
            output.status,
            tail.into_iter().rev().collect::<Vec<_>>().join("\n")
        );
    }
    let text = text.with_context(|| format!("cannot read {}", out_file.display()))?;
    let stdout = String::from_utf8_lossy(&output.stdout);
    // One line of counts per scene whose name contains `scene`: the simulator's totals are
    // one scene's only if exactly one did.
    let lines: Vec<&str> = stdout.lines().filter(|l| l.starts_with('{')).collect();
    let [line] = lines[..] else {
        bail!(
            "{scene} names {} scenes, not one (the names of `clustrace bench`: cornell-box, \
             spheres-10k, spheres-1000k, …)",
            lines.len()
        );
    };
    Ok(SimRun {
        scene: scene.into(),
        ll_bytes,
        trace,
        counts: serde_json::from_str(line).context("cannot read the trace's counts")?,
        events: parse_cachegrind(&text)?,
        seconds,
    })
}

/// Runs the simulations and writes the report.
pub fn run(args: &CacheMissArgs) -> Result<()> {
    let scenes: Vec<String> = if !args.scenes.is_empty() {
        args.scenes.clone()
    } else if args.source.quick {
        vec!["spheres-10k".into(), "spheres-100k".into()]
    } else {
        ["spheres-10k", "spheres-1000k", "spheres-5000k"]
            .map(String::from)
            .into()
    };
    if let Some(bad) = args
        .ll_kib
        .iter()
        .find(|k| !k.is_power_of_two() || **k < 16)
    {
        bail!("--ll-kib {bad}: the simulated cache size must be a power of two of at least 16 KiB");
    }
    let version = Command::new("valgrind")
        .arg("--version")
        .output()
        .context("cannot run valgrind (Debian's package `valgrind`)")?;
    let valgrind = String::from_utf8_lossy(&version.stdout).trim().to_string();
    let traces = [
        TraceOnce::None,
        TraceOnce::Unsorted,
        TraceOnce::Pixel,
        TraceOnce::Streams,
    ];
    let mut jobs: Vec<(String, u64, TraceOnce)> = Vec::new();
    for scene in &scenes {
        for &kib in &args.ll_kib {
            jobs.extend(traces.map(|t| (scene.clone(), u64::from(kib) << 10, t)));
        }
    }
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<(usize, Result<SimRun>)>> = Mutex::new(Vec::new());
    let threads = args
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .clamp(1, jobs.len().max(1));
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some((scene, ll, trace)) = jobs.get(i) else {
                        break;
                    };
                    eprintln!(
                        "bench: cache-misses: {scene}, LL {} KiB, {trace:?}",
                        ll >> 10
                    );
                    let r = simulate(args, scene, *ll, *trace);
                    if let Ok(run) = &r {
                        eprintln!(
                            "bench: cache-misses: {scene}, {trace:?} in {:.0} s",
                            run.seconds
                        );
                    }
                    results.lock().expect("no panics hold it").push((i, r));
                }
            });
        }
    });
    let mut results = results.into_inner().expect("no panics hold it");
    results.sort_by_key(|(i, _)| *i);
    let runs = results
        .into_iter()
        .map(|(_, r)| r)
        .collect::<Result<Vec<_>>>()?;
    let report = CacheMissReport {
        machine: super::machine(),
        command: std::env::args().collect::<Vec<_>>().join(" "),
        date: super::utc_date(),
        valgrind,
        ray_depth: args.source.ray_depth,
        runs,
    };
    write(&args.out, &report)
}

fn write(out: &Path, report: &CacheMissReport) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    crate::cli::write_json(&out.join("cache-misses.json"), report)?;
    let md = markdown(report);
    crate::cli::write_text(&out.join("cache-misses.md"), &md)?;
    println!("{md}");
    Ok(())
}

/// The report's table: per scene and cache size, each traversal's counts per ray, the
/// preparation's subtracted.
fn markdown(report: &CacheMissReport) -> String {
    let mut md = format!(
        "# Cache misses per ray (cachegrind)\n\nMachine: {}. Date: {}. {}.\n\nCommand: `{}`\n\n\
         Rays of depth {} of the rays-only benchmark, one thread. Per ray, each run less the run \
         that prepares the same rays and traces none: instructions, data reads and writes \
         missing the simulated first-level cache (32 KiB, 8-way) and missing the last-level \
         cache (16-way), and the traversal's own node fetches and tests. Last column: \
         last-level misses of per-ray traversal in pixel order over this order's.\n\n\
         | scene | LL KiB | traced | rays | instructions/ray | L1 misses/ray | LL misses/ray | node fetches/ray | node tests/ray | LL misses, pixel order / this |\n\
         |---|---:|---|---:|---:|---:|---:|---:|---:|---:|\n",
        report.machine, report.date, report.valgrind, report.command, report.ray_depth
    );
    let find = |scene: &str, ll: u64, trace: TraceOnce| {
        report
            .runs
            .iter()
            .find(|r| r.scene == scene && r.ll_bytes == ll && r.trace == trace)
    };
    for run in report.runs.iter().filter(|r| r.trace != TraceOnce::None) {
        let Some(base) = find(&run.scene, run.ll_bytes, TraceOnce::None) else {
            continue;
        };
        let ll = |r: &SimRun| per_ray(r, base, &["DLmr", "DLmw"]);
        let against_pixel =
            find(&run.scene, run.ll_bytes, TraceOnce::Pixel).map_or(f64::NAN, |p| ll(p) / ll(run));
        let n = run.counts.rays.max(1) as f64;
        md.push_str(&format!(
            "| {} | {} | {:?} | {} | {:.0} | {:.1} | {:.2} | {:.2} | {:.1} | {:.2}× |\n",
            run.scene,
            run.ll_bytes >> 10,
            run.trace,
            run.counts.rays,
            per_ray(run, base, &["Ir"]),
            per_ray(run, base, &["D1mr", "D1mw"]),
            ll(run),
            run.counts.node_fetches as f64 / n,
            run.counts.node_tests as f64 / n,
            against_pixel,
        ));
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    const OUTPUT: &str = "desc: I1 cache:         32768 B, 64 B, 8-way associative\n\
        cmd: clustrace bench\n\
        events: Ir I1mr ILmr Dr D1mr DLmr Dw D1mw DLmw\n\
        fl=x.rs\n\
        fn=main\n\
        3 1 0 0 1 0 0 0 0 0\n\
        summary: 1000 5 4 400 30 20 100 10 2\n";

    #[test]
    fn cachegrind_totals_are_read_by_event_name_and_a_bad_summary_is_refused() {
        let events = parse_cachegrind(OUTPUT).expect("a well-formed file");
        assert_eq!(events["Ir"], 1000);
        assert_eq!(events["DLmr"], 20);
        assert_eq!(events["DLmw"], 2);
        let short = OUTPUT.replace("100 10 2", "100 10");
        let err = parse_cachegrind(&short).expect_err("one count missing");
        assert!(err.to_string().contains("8 counts for 9 events"), "{err}");
        let err = parse_cachegrind("events: Ir\n").expect_err("no summary");
        assert!(err.to_string().contains("summary:"), "{err}");
    }

    #[test]
    fn a_trace_counts_per_ray_beyond_the_run_that_traced_nothing() {
        let run = |trace, ir, dlmr, rays| SimRun {
            scene: "s".into(),
            ll_bytes: 1 << 24,
            trace,
            counts: TraceOnceCounts {
                rays,
                ..Default::default()
            },
            events: [("Ir".to_string(), ir), ("DLmr".to_string(), dlmr)].into(),
            seconds: 0.0,
        };
        let base = run(TraceOnce::None, 1000, 50, 10);
        let streams = run(TraceOnce::Streams, 1500, 80, 10);
        assert_eq!(per_ray(&streams, &base, &["Ir"]), 50.0);
        // An event absent from a run counts as zero.
        assert_eq!(per_ray(&streams, &base, &["DLmr", "DLmw"]), 3.0);
    }
}
