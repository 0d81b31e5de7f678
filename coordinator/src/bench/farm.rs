//! `clustrace bench --farm`: the same render in process and on a local farm of 1 and 2
//! worker processes, on the same cores, in one run (round-robin repeats, median render time
//! kept). Per configuration: rays/s, the time split per depth (generate, cluster, traverse,
//! shade) and of the farm's traverse stage (pack, worker trace, check, wait), wire bytes per
//! ray, and the coordinator's own CPU time per ray (from /proc/self/stat, so the workers'
//! CPU is not in it). All images must be bit-identical to the in-process one. Results go to
//! `<out>/farm.json` and `<out>/farm.md`.

use std::sync::Arc;
use std::time::Duration;

use anyhow::{Result, bail};
use serde::Serialize;

use clustrace_common::procedural;
use clustrace_common::scene::Scene;

use super::{BenchArgs, machine, utc_date};
use crate::backend::LocalBackend;
use crate::farm::job::{FarmJob, render_on_farm};
use crate::farm::{FarmConfig, FarmStats};
use crate::render::{self, Prepared, RenderOutput, RenderSettings};

/// One configuration's median run.
#[derive(Debug, Serialize)]
pub struct FarmRun {
    /// "in-process", "farm-1x2" (workers x threads)...
    pub config: String,
    /// Render seconds (worker start-up and scene transfer excluded; see `setup_s`).
    pub render_s: f64,
    /// (closest + shadow rays) / render seconds.
    pub rays_per_s: f64,
    /// rays_per_s over the in-process figure.
    pub vs_in_process: f64,
    /// Coordinator CPU seconds (user + system) per million rays.
    pub coordinator_cpu_s_per_mray: f64,
    /// gRPC message bytes per ray, both directions (tasks out, results in).
    pub wire_bytes_per_ray: f64,
    /// Seconds from the job's start until the last worker was ready (spawn, scene, BVH).
    pub setup_s: f64,
    /// Seconds per depth: generate, cluster, traverse (wall), and of the traverse stage on
    /// the farm: send (pack), trace (worker thread-seconds / workers), receive (check); then
    /// shade.
    pub depth_split_s: Vec<[f64; 7]>,
    /// Farm stage split: pack rays, sum of worker trace time / workers, check results,
    /// render-thread wait.
    pub farm_split_s: Option<[f64; 4]>,
    /// Bit-identical to the in-process image.
    pub identical: bool,
    /// The farm's counters.
    pub farm: Option<FarmStats>,
}

/// One scene.
#[derive(Debug, Serialize)]
pub struct FarmScene {
    /// Name.
    pub scene: String,
    /// Triangles.
    pub triangles: usize,
    /// Per configuration.
    pub runs: Vec<FarmRun>,
}

/// The report.
#[derive(Debug, Serialize)]
pub struct FarmReport {
    /// The machine.
    pub machine: String,
    /// The command.
    pub command: String,
    /// UTC date.
    pub date: String,
    /// Settings.
    pub settings: String,
    /// Per scene.
    pub scenes: Vec<FarmScene>,
}

/// User + system CPU seconds of this process so far (Linux; 0 elsewhere).
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // Fields after the command name, which is in parentheses and may hold spaces.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let fields: Vec<&str> = rest.split_whitespace().collect();
    // utime and stime are fields 14 and 15 of the line, 12 and 13 after the name; the
    // kernel reports them in USER_HZ = 100 ticks per second on Linux.
    let tick = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (tick(11) + tick(12)) / 100.0
}

/// One render and what it cost.
pub(super) struct Sample {
    pub out: RenderOutput,
    pub farm: Option<FarmStats>,
    pub cpu_s: f64,
}

/// Renders once in process (`workers` = None) or on a farm of (workers, threads each).
pub(super) fn render_once(
    prepared: &Arc<Prepared>,
    settings: &RenderSettings,
    workers: Option<(usize, usize)>,
    cores: usize,
) -> Result<Sample> {
    let cpu = cpu_seconds();
    let pool = Arc::new(crate::cli::thread_pool(Some(cores))?);
    let (out, farm) = match workers {
        None => {
            let backend = LocalBackend::new(prepared.bvh.clone());
            let out =
                pool.install(|| render::render(prepared, settings, &backend, &render::Silent))?;
            (out, None)
        }
        Some((n, threads)) => {
            let job = FarmJob {
                listen: None,
                local_workers: Some(n),
                local_threads: threads,
                worker_bin: None,
                min_workers: n,
                config: FarmConfig {
                    worker_timeout: Duration::from_secs(120),
                    ..FarmConfig::default()
                },
                tls: None,
                farm_slot: None,
            };
            let (out, farm) = render_on_farm(
                prepared.clone(),
                settings.clone(),
                job,
                pool,
                Arc::new(render::Silent),
                None,
            )?;
            (out, Some(farm))
        }
    };
    Ok(Sample {
        out,
        farm,
        cpu_s: cpu_seconds() - cpu,
    })
}

fn bits(out: &RenderOutput) -> Vec<u32> {
    out.film
        .pixels()
        .iter()
        .flat_map(|p| p.iter().map(|v| v.to_bits()))
        .collect()
}

fn summarize(config: &str, s: &Sample, reference: &[u32], base_rays_per_s: f64) -> FarmRun {
    let t = &s.out.stats.totals;
    let rays = (t.rays + t.shadow_rays) as f64;
    let farm = s.farm.as_ref();
    FarmRun {
        config: config.into(),
        render_s: t.render_s,
        rays_per_s: t.rays_per_s,
        vs_in_process: if base_rays_per_s > 0.0 {
            t.rays_per_s / base_rays_per_s
        } else {
            1.0
        },
        coordinator_cpu_s_per_mray: s.cpu_s / rays * 1e6,
        wire_bytes_per_ray: farm.map_or(0.0, |f| {
            (f.totals.bytes_out + f.totals.bytes_in) as f64 / f.totals.rays.max(1) as f64
        }),
        setup_s: farm.map_or(0.0, |f| {
            f.workers.iter().map(|w| w.ready_at_s).fold(0.0, f64::max)
        }),
        depth_split_s: s
            .out
            .stats
            .depths
            .iter()
            .map(|d| {
                let mut r = d.closest.remote.unwrap_or_default();
                r.add(&d.shadow.remote.unwrap_or_default());
                let workers = farm.map_or(1, |f| f.workers.len().max(1)) as f64;
                [
                    d.generate_s,
                    d.closest.cluster_s + d.shadow.cluster_s,
                    d.closest.traverse_s + d.shadow.traverse_s,
                    r.send_s,
                    r.worker_trace_s / workers,
                    r.receive_s,
                    d.shade_s,
                ]
            })
            .collect(),
        farm_split_s: farm.map(|f| {
            let busy: f64 = f.workers.iter().map(|w| w.busy_s).sum();
            [
                f.totals.encode_s,
                busy / f.workers.len().max(1) as f64,
                f.totals.check_s,
                f.totals.wait_s,
            ]
        }),
        identical: bits(&s.out) == reference,
        farm: s.farm.clone(),
    }
}

/// Runs the farm benchmark.
pub fn run(args: &BenchArgs) -> Result<()> {
    let cores = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let size = args
        .size
        .unwrap_or(if args.source.quick { 64 } else { 256 });
    let spp = args.spp.unwrap_or(if args.source.quick { 2 } else { 4 });
    let repeat = args.repeat.unwrap_or(if args.source.quick { 1 } else { 3 });
    let settings = RenderSettings {
        width: size,
        height: size,
        spp,
        max_depth: 5,
        cluster: args.cluster.params(),
        ..RenderSettings::default()
    };
    let spheres = if args.source.quick {
        100_000
    } else {
        1_000_000
    };
    let scenes: Vec<(String, Box<dyn Fn() -> Scene>)> = vec![
        (
            "cornell-box".into(),
            Box::new(|| procedural::cornell_box().to_scene()),
        ),
        (
            format!("spheres-{}k", spheres / 1000),
            Box::new(move || procedural::cornell_spheres(spheres).to_scene()),
        ),
    ];
    // (name, (workers, threads each) or in process, passes in flight)
    type Config = (String, Option<(usize, usize)>, usize);
    let half = (cores / 2).max(1);
    let configs: Vec<Config> = vec![
        ("in-process".into(), None, 1),
        (format!("farm-1x{cores}"), Some((1, cores)), 1),
        (format!("farm-2x{half}"), Some((2, half)), 1),
        (
            format!("farm-2x{half}, 2 passes in flight"),
            Some((2, half)),
            2,
        ),
    ];
    let mut results = Vec::new();
    for (name, make) in &scenes {
        if args
            .only
            .as_ref()
            .is_some_and(|o| !name.contains(o.as_str()))
        {
            continue;
        }
        let scene = make();
        let triangles = scene.triangle_count();
        let prepared = Arc::new(Prepared::new(scene));
        let mut samples: Vec<Vec<Sample>> = configs.iter().map(|_| Vec::new()).collect();
        for _ in 0..repeat {
            for (k, (_, workers, passes)) in configs.iter().enumerate() {
                let s = RenderSettings {
                    passes_in_flight: *passes,
                    ..settings.clone()
                };
                samples[k].push(render_once(&prepared, &s, *workers, cores)?);
            }
        }
        let medians: Vec<Sample> = samples
            .into_iter()
            .map(|mut v| {
                v.sort_by(|a, b| {
                    a.out
                        .stats
                        .totals
                        .render_s
                        .total_cmp(&b.out.stats.totals.render_s)
                });
                let mid = v.len() / 2;
                v.swap_remove(mid)
            })
            .collect();
        let reference = bits(&medians[0].out);
        let base = medians[0].out.stats.totals.rays_per_s;
        let runs: Vec<FarmRun> = configs
            .iter()
            .zip(&medians)
            .map(|((c, ..), s)| summarize(c, s, &reference, base))
            .collect();
        if let Some(bad) = runs.iter().find(|r| !r.identical) {
            bail!(
                "{name}: {} gave a different image than in process",
                bad.config
            );
        }
        eprintln!("bench --farm: {name} done");
        results.push(FarmScene {
            scene: name.clone(),
            triangles,
            runs,
        });
    }
    let report = FarmReport {
        machine: machine(),
        command: std::env::args().collect::<Vec<_>>().join(" "),
        date: utc_date(),
        settings: format!(
            "{size}x{size}, {spp} spp, max depth {}, clustered (auto), {cores} cores shared by coordinator and workers, median of {repeat}",
            settings.max_depth
        ),
        scenes: results,
    };
    std::fs::create_dir_all(&args.out)?;
    crate::cli::write_json(&args.out.join("farm.json"), &report)?;
    let md = markdown(&report);
    crate::cli::write_text(&args.out.join("farm.md"), &md)?;
    println!("{md}");
    Ok(())
}

fn markdown(r: &FarmReport) -> String {
    let mut s = format!(
        "Machine: {}  \nCommand: `{}`  \nDate: {}  \nSettings: {}\n\n",
        r.machine, r.command, r.date, r.settings
    );
    for sc in &r.scenes {
        s += &format!(
            "### {} ({} triangles)\n\n| config | render s | M rays/s | vs in-process | coordinator CPU s / M rays | wire B / ray | setup s | pack / trace / check / wait s | identical |\n|---|---|---|---|---|---|---|---|---|\n",
            sc.scene, sc.triangles
        );
        for run in &sc.runs {
            let split = run.farm_split_s.map_or("-".to_string(), |f| {
                format!("{:.3} / {:.3} / {:.3} / {:.3}", f[0], f[1], f[2], f[3])
            });
            s += &format!(
                "| {} | {:.3} | {:.2} | {:.2}x | {:.3} | {:.1} | {:.2} | {} | {} |\n",
                run.config,
                run.render_s,
                run.rays_per_s / 1e6,
                run.vs_in_process,
                run.coordinator_cpu_s_per_mray,
                run.wire_bytes_per_ray,
                run.setup_s,
                split,
                if run.identical { "yes" } else { "NO" }
            );
        }
        s += "\nPer depth, seconds: generate / cluster / traverse / shade; on the farm, traverse = wait for the batch, of which send (pack) / trace (per worker) / receive (check):\n\n| config |";
        let depths = sc.runs.first().map_or(0, |r| r.depth_split_s.len());
        for d in 0..depths {
            s += &format!(" depth {d} |");
        }
        s += "\n|---|";
        s += &"---|".repeat(depths);
        s += "\n";
        for run in &sc.runs {
            s += &format!("| {} |", run.config);
            for d in &run.depth_split_s {
                s += &format!(" {:.3} / {:.3} / {:.3} / {:.3}", d[0], d[1], d[2], d[6]);
                if run.farm.is_some() {
                    s += &format!(" ({:.3} / {:.3} / {:.3})", d[3], d[4], d[5]);
                }
                s += " |";
            }
            s += "\n";
        }
        s += "\n";
    }
    s
}
