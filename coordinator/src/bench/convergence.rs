//! `clustrace bench convergence SCENE`: run time against error. Renders the scene at 1, 2,
//! 4, … N samples per pixel in each mode (classic, wavefront, clustered and, with
//! `--workers`, the farm), times each render and measures its error against a reference:
//! RMSE, relative RMSE (RMSE over the reference's mean), relative MSE and mean bias. The
//! reference is the one given, or rendered at high spp by this command with a seed of its
//! own (so that its noise is independent of the measured renders) and cached in the output
//! directory under the scene's hash and the settings. Writes `convergence.json`,
//! `convergence.csv`, `convergence.md` and a log-log plot `convergence.svg`.
//!
//! An unbiased renderer's RMSE falls as spp^(-1/2): the fitted log-log slope of each curve
//! is reported, and a test holds the bundled scene's to -0.5 ± 0.1.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use serde::Serialize;

use clustrace_common::film;

use super::farm::render_once;
use crate::render::{Mode, Prepared, RenderSettings};

/// Options of `clustrace bench convergence`.
#[derive(Debug, Clone, clap::Args)]
pub struct ConvergenceArgs {
    /// The scene: a .gltf or .glb file.
    pub scene: PathBuf,
    /// Reference image (EXR, same scene, size and camera); default: rendered at
    /// --reference-spp and cached in --out.
    #[arg(long)]
    pub reference: Option<PathBuf>,
    /// Directory for the results and the cached reference.
    #[arg(long, default_value = "bench-results")]
    pub out: PathBuf,
    /// Image width and height in pixels.
    #[arg(long, default_value_t = 128)]
    pub size: u32,
    /// The largest spp measured (rounded down to a power of two).
    #[arg(long, default_value_t = 256)]
    pub max_spp: u32,
    /// Samples per pixel of a rendered reference.
    #[arg(long, default_value_t = 8192)]
    pub reference_spp: u32,
    /// Bounce limit.
    #[arg(long, default_value_t = 5)]
    pub max_depth: u32,
    /// Also measure the farm with this many local workers (a comma-separated list, e.g. 1,2;
    /// needs clustrace-worker built beside clustrace).
    #[arg(long, value_delimiter = ',')]
    pub workers: Vec<usize>,
    /// Threads of the in-process renders and of the farm's workers together (default: all
    /// cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// The in-process modes to measure.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Mode::Classic, Mode::Wavefront, Mode::Clustered])]
    pub modes: Vec<Mode>,
    /// Uniform background radiance (grey), for scenes lit by a sky rather than emitters.
    #[arg(long, default_value_t = 0.0)]
    pub background: f32,
    /// Also measure adaptive sampling (clustered mode) at target errors of 0.4, 0.2, 0.1,
    /// 0.05 and 0.025, capped at --max-spp.
    #[arg(long)]
    pub adaptive: bool,
}

/// Error of an image against a reference, over the RGB channels of every pixel.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct ImageError {
    /// Root mean square error.
    pub rmse: f64,
    /// RMSE over the reference's mean value.
    pub rel_rmse: f64,
    /// Mean of (x − r)² / (r² + 0.01): relative MSE, damped where the reference is dark.
    pub rel_mse: f64,
    /// Mean of x − r: zero in expectation for an unbiased renderer.
    pub bias: f64,
}

/// The error of `image` against `reference` (same size; RGB, alpha ignored).
pub fn image_error(image: &[[f32; 4]], reference: &[[f32; 4]]) -> ImageError {
    assert_eq!(image.len(), reference.len(), "images of different sizes");
    let (mut se, mut rel, mut diff, mut sum) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for (x, r) in image.iter().zip(reference) {
        for c in 0..3 {
            let (x, r) = (f64::from(x[c]), f64::from(r[c]));
            let d = x - r;
            se += d * d;
            rel += d * d / (r * r + 0.01);
            diff += d;
            sum += r;
        }
    }
    let n = (3 * image.len().max(1)) as f64;
    let rmse = (se / n).sqrt();
    let mean = sum / n;
    ImageError {
        rmse,
        rel_rmse: if mean > 0.0 {
            rmse / mean
        } else {
            f64::INFINITY
        },
        rel_mse: rel / n,
        bias: diff / n,
    }
}

/// The least-squares slope of log(y) against log(x).
pub fn log_log_slope(points: &[(f64, f64)]) -> f64 {
    let logs: Vec<(f64, f64)> = points
        .iter()
        .filter(|(x, y)| *x > 0.0 && *y > 0.0)
        .map(|(x, y)| (x.ln(), y.ln()))
        .collect();
    let n = logs.len() as f64;
    let (mx, my) = (
        logs.iter().map(|p| p.0).sum::<f64>() / n,
        logs.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxy: f64 = logs.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = logs.iter().map(|p| (p.0 - mx) * (p.0 - mx)).sum();
    sxy / sxx
}

/// Seconds until the relative RMSE reaches `target`: interpolated log-log between the two
/// measured points around it, or, when even the last point is above it, extrapolated from
/// the last point by the 1/√t law (then `extrapolated` is true).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct TimeTo {
    /// The relative RMSE aimed at.
    pub target: f64,
    /// Seconds to reach it.
    pub seconds: f64,
    /// Whether the figure lies beyond the measured points.
    pub extrapolated: bool,
}

/// See [`TimeTo`]; `points` are (seconds, relative RMSE) in order of rising spp.
pub fn time_to(points: &[(f64, f64)], target: f64) -> Option<TimeTo> {
    let first = points.first()?;
    if first.1 <= target {
        return Some(TimeTo {
            target,
            seconds: first.0,
            extrapolated: false,
        });
    }
    for w in points.windows(2) {
        let ((t0, e0), (t1, e1)) = (w[0], w[1]);
        if e1 <= target && e0 > target {
            let f = (target.ln() - e0.ln()) / (e1.ln() - e0.ln());
            let seconds = (t0.ln() + f * (t1.ln() - t0.ln())).exp();
            return Some(TimeTo {
                target,
                seconds,
                extrapolated: false,
            });
        }
    }
    let (t, e) = *points.last()?;
    Some(TimeTo {
        target,
        seconds: t * (e / target).powi(2),
        extrapolated: true,
    })
}

/// One render of a curve.
#[derive(Clone, Debug, Serialize)]
pub struct Point {
    /// Samples per pixel.
    pub spp: u32,
    /// Render seconds (the render only: no scene load, BVH build or output).
    pub seconds: f64,
    /// Its error against the reference.
    pub error: ImageError,
    /// Its relative RMSE against the true image, estimated by taking the reference's own
    /// mean square error out (MSE against the reference = MSE against the truth + the
    /// reference's, the two being independent); equal to `error.rel_rmse` when the
    /// reference's noise is unknown (a given reference file).
    pub rel_rmse_vs_truth: f64,
}

/// One mode's error against time.
#[derive(Clone, Debug, Serialize)]
pub struct Curve {
    /// classic, wavefront, clustered, farm-1, farm-2, …
    pub label: String,
    /// Renders at 1, 2, 4, … spp.
    pub points: Vec<Point>,
    /// Fitted log-log slope of RMSE against spp (−0.5 for an unbiased renderer).
    pub rmse_slope: f64,
    /// Time to 5 % relative RMSE.
    pub time_to_5pct: Option<TimeTo>,
    /// Time to 1 % relative RMSE.
    pub time_to_1pct: Option<TimeTo>,
}

/// How a curve's renders are made.
#[derive(Clone, Copy, Debug)]
pub enum Runner {
    /// In process, in this render mode.
    InProcess(Mode),
    /// On a farm of this many local workers (clustered mode).
    Farm(usize),
    /// In process, clustered, adaptive sampling at these target errors (spp = the cap).
    Adaptive(&'static [f32]),
}

/// The target errors of the adaptive curve.
pub const ADAPTIVE_TARGETS: &[f32] = &[0.4, 0.2, 0.1, 0.05, 0.025];

impl Runner {
    fn label(&self) -> String {
        match self {
            Runner::InProcess(m) => m.name().into(),
            Runner::Farm(n) => format!("farm-{n}"),
            Runner::Adaptive(_) => "adaptive".into(),
        }
    }
}

/// Powers of two from 1 to `max` (at least 1).
pub fn spp_ladder(max: u32) -> Vec<u32> {
    std::iter::successors(Some(1u32), |&s| s.checked_mul(2))
        .take_while(|&s| s <= max.max(1))
        .collect()
}

/// Renders `prepared` at each spp of `spps` with `runner` and measures each against
/// `reference`. Each spp has its own seed, so the points' errors are independent.
pub fn measure(
    prepared: &Arc<Prepared>,
    base: &RenderSettings,
    runner: Runner,
    spps: &[u32],
    reference: &[[f32; 4]],
    cores: usize,
) -> Result<Curve> {
    let mut points = Vec::new();
    // (spp or cap, adaptive target)
    let steps: Vec<(u32, Option<f32>)> = match runner {
        Runner::Adaptive(targets) => {
            let cap = spps.last().copied().unwrap_or(1);
            targets.iter().map(|&t| (cap, Some(t))).collect()
        }
        _ => spps.iter().map(|&s| (s, None)).collect(),
    };
    for (spp, target) in steps {
        let settings = RenderSettings {
            spp,
            seed: u64::from(spp) + target.map_or(0, |t| u64::from(t.to_bits())),
            mode: match runner {
                Runner::InProcess(m) => m,
                Runner::Farm(_) | Runner::Adaptive(_) => Mode::Clustered,
            },
            adaptive: target.map(|target_error| crate::render::adaptive::Adaptive {
                target_error,
                min_spp: 16.min(spp),
            }),
            ..base.clone()
        };
        let workers = match runner {
            Runner::Farm(n) => Some((n, (cores / n).max(1))),
            _ => None,
        };
        let sample = render_once(prepared, &settings, workers, cores)?;
        let error = image_error(&sample.out.film.pixels(), reference);
        let taken = sample
            .out
            .stats
            .totals
            .adaptive
            .map_or(u64::from(spp), |a| {
                a.samples / u64::from(base.width * base.height).max(1)
            });
        eprintln!(
            "convergence: {} at {taken} spp{}: {:.3} s, relative RMSE {:.4}",
            runner.label(),
            target.map_or(String::new(), |t| format!(" (target {t})")),
            sample.out.stats.totals.render_s,
            error.rel_rmse
        );
        points.push(Point {
            spp: taken as u32,
            seconds: sample.out.stats.totals.render_s,
            rel_rmse_vs_truth: error.rel_rmse,
            error,
        });
    }
    let slope = log_log_slope(
        &points
            .iter()
            .map(|p| (f64::from(p.spp), p.error.rmse))
            .collect::<Vec<_>>(),
    );
    let mut curve = Curve {
        label: runner.label(),
        rmse_slope: slope,
        time_to_5pct: None,
        time_to_1pct: None,
        points,
    };
    curve.time_targets();
    Ok(curve)
}

impl Curve {
    /// Sets the times to 5 % and 1 % from the points' relative RMSE against the truth.
    fn time_targets(&mut self) {
        let timed: Vec<(f64, f64)> = self
            .points
            .iter()
            .map(|p| (p.seconds, p.rel_rmse_vs_truth))
            .collect();
        self.time_to_5pct = time_to(&timed, 0.05);
        self.time_to_1pct = time_to(&timed, 0.01);
    }

    /// Takes a reference's own relative MSE `ref_rel_mse` out of every point's error.
    fn remove_reference_noise(&mut self, ref_rel_mse: f64) {
        for p in &mut self.points {
            let mse = p.error.rel_rmse * p.error.rel_rmse - ref_rel_mse;
            p.rel_rmse_vs_truth = mse.max(0.0).sqrt();
        }
        self.time_targets();
    }
}

/// Renders the reference of `prepared` at `spp` with a seed no measured render uses.
pub fn render_reference(
    prepared: &Arc<Prepared>,
    base: &RenderSettings,
    spp: u32,
    cores: usize,
) -> Result<Vec<[f32; 4]>> {
    let settings = RenderSettings {
        spp,
        seed: 0x5eed_f2ef,
        mode: Mode::Clustered,
        ..base.clone()
    };
    Ok(render_once(prepared, &settings, None, cores)?
        .out
        .film
        .pixels())
}

/// The full report.
#[derive(Debug, Serialize)]
pub struct ConvergenceReport {
    /// Machine, command and date, as in the other benchmarks.
    pub machine: String,
    /// The command line.
    pub command: String,
    /// UTC date.
    pub date: String,
    /// The scene file.
    pub scene: String,
    /// Size, depth and the reference used.
    pub settings: String,
    /// One curve per mode and farm size.
    pub curves: Vec<Curve>,
    /// The reference's own relative RMSE, estimated from the 1-spp error when this command
    /// rendered the reference (error at 1 spp / √reference spp): errors far below it cannot
    /// be measured against this reference, and times to reach them are extrapolated.
    pub reference_rel_rmse: Option<f64>,
}

/// Runs the convergence benchmark.
pub fn run(args: &ConvergenceArgs) -> Result<()> {
    let loaded = clustrace_common::gltf_load::load(&args.scene)?;
    let prepared = Arc::new(Prepared::new(loaded.scene));
    let cores = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let base = RenderSettings {
        width: args.size,
        height: args.size,
        max_depth: args.max_depth,
        background: glam::Vec3::splat(args.background),
        ..RenderSettings::default()
    };
    base.validate(&prepared.scene)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let (reference, reference_note, reference_spp) = match &args.reference {
        Some(path) => {
            let (w, h, pixels) = film::read_exr(path)?;
            if (w, h) != (args.size, args.size) {
                bail!(
                    "reference {} is {w}x{h}, the renders are {}x{}",
                    path.display(),
                    args.size,
                    args.size
                );
            }
            (pixels, format!("reference {}", path.display()), None)
        }
        None => {
            let bytes = std::fs::read(&args.scene)
                .with_context(|| format!("cannot read {}", args.scene.display()))?;
            let hash = clustrace_common::wire::hex(&blake3::hash(&bytes).as_bytes()[..8]);
            let cached = args.out.join(format!(
                "reference-{hash}-{}px-{}spp-d{}{}.exr",
                args.size,
                args.reference_spp,
                args.max_depth,
                if args.background > 0.0 {
                    format!("-bg{}", args.background)
                } else {
                    String::new()
                }
            ));
            if !cached.is_file() {
                eprintln!(
                    "convergence: rendering the reference at {} spp into {}",
                    args.reference_spp,
                    cached.display()
                );
                let pixels = render_reference(&prepared, &base, args.reference_spp, cores)?;
                film::write_exr(&cached, args.size, args.size, &pixels)?;
            }
            let (_, _, pixels) = film::read_exr(&cached)?;
            let name = cached.file_name().map(|n| n.to_string_lossy().into_owned());
            (
                pixels,
                format!(
                    "reference at {} spp (cached as {})",
                    args.reference_spp,
                    name.unwrap_or_default()
                ),
                Some(args.reference_spp),
            )
        }
    };
    let spps = spp_ladder(args.max_spp);
    let mut runners: Vec<Runner> = args.modes.iter().map(|&m| Runner::InProcess(m)).collect();
    runners.extend(args.workers.iter().map(|&n| Runner::Farm(n)));
    if args.adaptive {
        runners.push(Runner::Adaptive(ADAPTIVE_TARGETS));
    }
    let mut curves = Vec::new();
    for runner in runners {
        curves.push(measure(&prepared, &base, runner, &spps, &reference, cores)?);
    }
    // At 1 spp, MSE = σ² (1 + 1/N) against a reference of N spp: the reference's own MSE
    // is σ²/N.
    let reference_rel_rmse = reference_spp.and_then(|n| {
        let first = curves.first()?.points.first()?;
        (first.spp == 1).then(|| first.error.rel_rmse / f64::from(n + 1).sqrt())
    });
    if let Some(r) = reference_rel_rmse {
        curves
            .iter_mut()
            .for_each(|c| c.remove_reference_noise(r * r));
    }
    let report = ConvergenceReport {
        machine: super::machine(),
        command: std::env::args().collect::<Vec<_>>().join(" "),
        date: super::utc_date(),
        scene: args.scene.display().to_string(),
        settings: format!(
            "{0}x{0}, max depth {1}, {cores} threads, {reference_note}",
            args.size, args.max_depth
        ),
        curves,
        reference_rel_rmse,
    };
    crate::cli::write_json(&args.out.join("convergence.json"), &report)?;
    crate::cli::write_text(&args.out.join("convergence.csv"), &csv(&report))?;
    crate::cli::write_text(&args.out.join("convergence.svg"), &svg(&report.curves))?;
    let md = markdown(&report);
    crate::cli::write_text(&args.out.join("convergence.md"), &md)?;
    println!("{md}");
    Ok(())
}

fn csv(report: &ConvergenceReport) -> String {
    let mut s = String::from("curve,spp,seconds,rmse,rel_rmse,rel_rmse_vs_truth,rel_mse,bias\n");
    for c in &report.curves {
        for p in &c.points {
            let e = &p.error;
            s.push_str(&format!(
                "{},{},{:.6},{:.6e},{:.6e},{:.6e},{:.6e},{:.6e}\n",
                c.label,
                p.spp,
                p.seconds,
                e.rmse,
                e.rel_rmse,
                p.rel_rmse_vs_truth,
                e.rel_mse,
                e.bias
            ));
        }
    }
    s
}

fn markdown(report: &ConvergenceReport) -> String {
    let mut md = format!(
        "Machine: {}  \nCommand: `{}`  \nDate: {}  \nScene: {}; {}\n\n",
        report.machine, report.command, report.date, report.scene, report.settings
    );
    let show = |t: &Option<TimeTo>| match t {
        Some(t) if t.extrapolated => format!("{:.2} (extrapolated)", t.seconds),
        Some(t) => format!("{:.2}", t.seconds),
        None => "n/a".into(),
    };
    if let Some(r) = report.reference_rel_rmse {
        md.push_str(&format!(
            "The reference's own relative RMSE is about {r:.4} (the 1-spp error over √(N+1)); its mean square is taken out of each point's before the times to 5 % and 1 % are found (column rel. RMSE vs truth), and a time beyond the last point is extrapolated by the 1/√t law.\n\n"
        ));
    }
    md.push_str("| curve | RMSE slope vs spp | s to 5 % rel. RMSE | s to 1 % rel. RMSE |\n|---|---:|---:|---:|\n");
    for c in &report.curves {
        md.push_str(&format!(
            "| {} | {:.3} | {} | {} |\n",
            c.label,
            c.rmse_slope,
            show(&c.time_to_5pct),
            show(&c.time_to_1pct)
        ));
    }
    md.push_str("\n| curve | spp | s | RMSE | rel. RMSE | rel. RMSE vs truth | rel. MSE | mean bias |\n|---|---:|---:|---:|---:|---:|---:|---:|\n");
    for c in &report.curves {
        for p in &c.points {
            let e = &p.error;
            md.push_str(&format!(
                "| {} | {} | {:.3} | {:.4e} | {:.4} | {:.4} | {:.3e} | {:+.2e} |\n",
                c.label,
                p.spp,
                p.seconds,
                e.rmse,
                e.rel_rmse,
                p.rel_rmse_vs_truth,
                e.rel_mse,
                e.bias
            ));
        }
    }
    md
}

/// A log-log plot of relative RMSE against seconds, one polyline per curve.
pub fn svg(curves: &[Curve]) -> String {
    const W: f64 = 640.0;
    const H: f64 = 420.0;
    const M: f64 = 60.0;
    const COLOURS: [&str; 6] = [
        "#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b",
    ];
    let pts = || curves.iter().flat_map(|c| c.points.iter());
    let finite = |v: f64| v.is_finite() && v > 0.0;
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for p in pts().filter(|p| finite(p.seconds) && finite(p.error.rel_rmse)) {
        x0 = x0.min(p.seconds.log10());
        x1 = x1.max(p.seconds.log10());
        y0 = y0.min(p.error.rel_rmse.log10());
        y1 = y1.max(p.error.rel_rmse.log10());
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    let (x0, x1, y0, y1) = (
        x0.floor(),
        x1.ceil().max(x0.floor() + 1.0),
        y0.floor(),
        y1.ceil().max(y0.floor() + 1.0),
    );
    let px = |v: f64| M + (v.log10() - x0) / (x1 - x0) * (W - 2.0 * M);
    let py = |v: f64| H - M - (v.log10() - y0) / (y1 - y0) * (H - 2.0 * M);
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{W}\" height=\"{H}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n"
    );
    for d in x0 as i32..=x1 as i32 {
        let x = px(10f64.powi(d));
        s.push_str(&format!(
            "<line x1=\"{x:.1}\" y1=\"{M}\" x2=\"{x:.1}\" y2=\"{:.1}\" stroke=\"#ddd\"/><text x=\"{x:.1}\" y=\"{:.1}\" text-anchor=\"middle\">1e{d} s</text>\n",
            H - M,
            H - M + 16.0
        ));
    }
    for d in y0 as i32..=y1 as i32 {
        let y = py(10f64.powi(d));
        s.push_str(&format!(
            "<line x1=\"{M}\" y1=\"{y:.1}\" x2=\"{:.1}\" y2=\"{y:.1}\" stroke=\"#ddd\"/><text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">1e{d}</text>\n",
            W - M,
            M - 6.0,
            y + 4.0
        ));
    }
    s.push_str(&format!(
        "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">render seconds</text><text x=\"14\" y=\"{:.1}\" transform=\"rotate(-90 14 {:.1})\" text-anchor=\"middle\">relative RMSE</text>\n",
        W / 2.0,
        H - 14.0,
        H / 2.0,
        H / 2.0
    ));
    for (i, c) in curves.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        let line: Vec<String> = c
            .points
            .iter()
            .filter(|p| finite(p.seconds) && finite(p.error.rel_rmse))
            .map(|p| format!("{:.1},{:.1}", px(p.seconds), py(p.error.rel_rmse)))
            .collect();
        s.push_str(&format!(
            "<polyline fill=\"none\" stroke=\"{colour}\" stroke-width=\"2\" points=\"{}\"/>\n<text x=\"{:.1}\" y=\"{:.1}\" fill=\"{colour}\">{} (slope {:.2} vs spp)</text>\n",
            line.join(" "),
            W - M - 200.0,
            M + 16.0 * (i as f64 + 1.0),
            c.label,
            c.rmse_slope
        ));
    }
    s.push_str("</svg>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_measures_of_a_known_difference() {
        let reference = vec![[1.0f32, 1.0, 1.0, 1.0]; 4];
        let mut image = reference.clone();
        image[0] = [3.0, 1.0, 1.0, 1.0];
        let e = image_error(&image, &reference);
        // One channel of twelve is off by 2.
        assert!((e.rmse - (4.0f64 / 12.0).sqrt()).abs() < 1e-12);
        assert!((e.bias - 2.0 / 12.0).abs() < 1e-12);
        assert!(
            (e.rel_rmse - e.rmse).abs() < 1e-12,
            "the reference's mean is 1"
        );
        assert!((e.rel_mse - 4.0 / 1.01 / 12.0).abs() < 1e-12);
        assert_eq!(image_error(&reference, &reference), ImageError::default());
    }

    #[test]
    fn slope_of_a_power_law_and_time_to_a_target() {
        let pts: Vec<(f64, f64)> = [1.0, 2.0, 4.0, 8.0]
            .iter()
            .map(|&x: &f64| (x, 3.0 * x.powf(-0.5)))
            .collect();
        assert!((log_log_slope(&pts) + 0.5).abs() < 1e-12);
        // Error 3/√t: 1.5 at t = 4 is reached between the measured points.
        let t = time_to(&pts, 1.5).expect("points");
        assert!((t.seconds - 4.0).abs() < 1e-9 && !t.extrapolated);
        let t = time_to(&pts, 0.3).expect("points");
        assert!((t.seconds - 100.0).abs() < 1e-6 && t.extrapolated, "{t:?}");
        assert_eq!(time_to(&pts, 5.0).map(|t| t.seconds), Some(1.0));
        assert_eq!(spp_ladder(100), vec![1, 2, 4, 8, 16, 32, 64]);
    }

    #[test]
    fn the_reference_noise_is_taken_out_of_the_error() {
        let point = |spp: u32, seconds: f64, rel_rmse: f64| Point {
            spp,
            seconds,
            error: ImageError {
                rel_rmse,
                ..ImageError::default()
            },
            rel_rmse_vs_truth: rel_rmse,
        };
        // True errors 0.2 and 0.1 seen through a reference of relative RMSE 0.05.
        let seen = |e: f64| (e * e + 0.0025f64).sqrt();
        let mut c = Curve {
            label: "x".into(),
            points: vec![point(1, 1.0, seen(0.2)), point(4, 4.0, seen(0.1))],
            rmse_slope: 0.0,
            time_to_5pct: None,
            time_to_1pct: None,
        };
        c.remove_reference_noise(0.0025);
        assert!((c.points[1].rel_rmse_vs_truth - 0.1).abs() < 1e-12);
        // 0.1 at 4 s falls to 0.05 at 16 s by the 1/√t law.
        let t = c.time_to_5pct.expect("time");
        assert!((t.seconds - 16.0).abs() < 1e-9 && t.extrapolated, "{t:?}");
    }
}
