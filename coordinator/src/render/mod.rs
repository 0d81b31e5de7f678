//! Rendering a frame: the settings, the passes, and the three loops that must agree to the
//! bit: `classic` (each path to its end, per thread), `wavefront` (per depth: generate all
//! rays, trace them, shade them) and `clustered` (wavefront with each depth's rays, and
//! shadow rays, grouped into clusters by direction and origin before tracing).
//!
//! Paths are numbered `p = sample · pixels + k`, `k` the pixel's rank in tile order
//! ([`tile_order`]), and processed in passes of at most `max_paths_in_flight` consecutive
//! paths; the film receives each pass's samples in path order, so every pixel sums its
//! samples in increasing sample order whatever the mode, the thread count or the pass size.

pub mod adaptive;
pub mod classic;
pub mod observer;
pub mod path;
pub mod wavefront;

use std::sync::Arc;
use std::time::Instant;

use glam::Vec3;

use clustrace_common::bvh::Bvh;
use clustrace_common::camera::{Camera, CameraDesc};
use clustrace_common::film::{Film, FirstHit};
use clustrace_common::light::LightSet;
use clustrace_common::scene::Scene;
use clustrace_common::trace::{TraceBackend, TraceError, Traversal};

use crate::cluster::{ClusterParams, ClusterPolicy};
use crate::stats::RenderStats;
pub use observer::{DepthDone, Observer, PassDone, Silent};
pub use path::LightSampling;
use path::ShadingContext;
use wavefront::PassBuffers;

/// Which loop renders.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Each path traced to its end before the next (the paper's baseline).
    Classic,
    /// Per depth: all rays generated as data, traced, then shaded; no clustering.
    Wavefront,
    /// Wavefront, with each depth's rays traced cluster by cluster.
    Clustered,
}

impl Mode {
    /// The lowercase name.
    pub fn name(self) -> &'static str {
        match self {
            Mode::Classic => "classic",
            Mode::Wavefront => "wavefront",
            Mode::Clustered => "clustered",
        }
    }
}

/// Everything that determines the image, besides the scene.
#[derive(Clone, Debug)]
pub struct RenderSettings {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Samples per pixel.
    pub spp: u32,
    /// Bounce limit (1 = direct lighting only).
    pub max_depth: u32,
    /// Seed of the random numbers.
    pub seed: u64,
    /// The loop.
    pub mode: Mode,
    /// Index of the scene camera to use; `None` = the first, or a framing camera.
    pub camera: Option<usize>,
    /// Radiance of paths that leave the scene.
    pub background: Vec3,
    /// Depth from which Russian roulette may end paths.
    pub rr_depth: u32,
    /// How rays are clustered (clustered mode).
    pub cluster: ClusterParams,
    /// How a cluster's rays are traversed (clustered mode; wavefront is always per ray).
    pub traversal: Traversal,
    /// When clustered mode sorts a depth's rays.
    pub cluster_policy: ClusterPolicy,
    /// Work-unit size of unclustered wavefront tracing.
    pub chunk_size: u32,
    /// Most paths in flight, over all passes in flight.
    pub max_paths_in_flight: usize,
    /// Passes rendered at once, each with its share of the paths in flight, on threads of
    /// the current pool: while one waits at a depth's barrier, the others' rays keep a farm
    /// busy. Passes are added to the film in order, so the image never changes.
    pub passes_in_flight: usize,
    /// How direct light is estimated.
    pub light_sampling: LightSampling,
    /// Do the work the skips avoid (`--no-skip`): a dark scene is traced, shadow rays toward
    /// culled light samples are traced. For tests: the image must not change.
    pub no_skip: bool,
    /// Adaptive sampling: pixels stop at their target error (`spp` is then the cap).
    pub adaptive: Option<adaptive::Adaptive>,
    /// Keep each sample's first hit in the film (the AOVs: albedo, normal, depth).
    pub aovs: bool,
}

impl Default for RenderSettings {
    fn default() -> Self {
        RenderSettings {
            width: 512,
            height: 512,
            spp: 16,
            max_depth: 7,
            seed: 0,
            mode: Mode::Clustered,
            camera: None,
            background: Vec3::ZERO,
            rr_depth: 3,
            cluster: ClusterParams::default(),
            traversal: Traversal::Stream,
            cluster_policy: ClusterPolicy::Auto,
            chunk_size: 256,
            max_paths_in_flight: 1 << 20,
            passes_in_flight: 1,
            light_sampling: LightSampling::Mis,
            no_skip: false,
            adaptive: None,
            aovs: false,
        }
    }
}

/// A scene ready to render: its BVH and lights.
pub struct Prepared {
    /// The scene.
    pub scene: Scene,
    /// Its BVH.
    pub bvh: Arc<Bvh>,
    /// Its lights.
    pub lights: LightSet,
    /// Seconds the BVH took to build.
    pub bvh_build_s: f64,
    /// The scene's bounds (min, max), computed once.
    pub bounds: (Vec3, Vec3),
}

impl Prepared {
    /// Builds the BVH and the light set of `scene`.
    pub fn new(scene: Scene) -> Prepared {
        let start = Instant::now();
        let bvh = Arc::new(Bvh::build(&scene.positions));
        let bvh_build_s = start.elapsed().as_secs_f64();
        let lights = LightSet::new(&scene);
        let bounds = scene.bounds();
        Prepared {
            scene,
            bvh,
            lights,
            bvh_build_s,
            bounds,
        }
    }
}

/// The result of a render.
pub struct RenderOutput {
    /// The film.
    pub film: Film,
    /// What was measured.
    pub stats: RenderStats,
}

/// Errors of the settings.
#[derive(Debug, thiserror::Error)]
pub enum SettingsError {
    /// A value is out of range.
    #[error("{0}")]
    Invalid(String),
}

/// Why a render failed.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// The settings were refused before any work started.
    #[error(transparent)]
    Settings(#[from] SettingsError),
    /// The trace backend failed (no farm worker left, say); nothing was written.
    #[error("tracing failed: {0}")]
    Trace(#[from] TraceError),
}

/// The coarsest float32 spacing, relative to the scene's size, at which a scene still renders
/// the image it renders at the origin. Measured on the Cornell box (2 units wide, 32×32,
/// 256 spp, same seed), as relative RMSE from the image at home against 0.40 between two
/// seeds at home: moved 1e4 units (spacing 1/2048 of its size) 0.09, 3e4 (1/1024) 0.16,
/// 1e5 (1/256) 0.61 with a mean bias of −0.066, so 1e5 is refused
/// (`tests/integration/stability.rs`).
pub const MIN_RELATIVE_RESOLUTION: f32 = 1.0 / 1024.0;

impl RenderSettings {
    /// Paths of the whole render: pixels × spp.
    pub fn paths(&self) -> u64 {
        u64::from(self.width) * u64::from(self.height) * u64::from(self.spp)
    }

    /// Checks ranges before any work starts.
    pub fn validate(&self, scene: &Scene) -> Result<(), SettingsError> {
        let bad = |m: String| Err(SettingsError::Invalid(m));
        if self.width == 0
            || self.height == 0
            || u64::from(self.width) * u64::from(self.height) > 1 << 28
        {
            return bad(format!(
                "resolution {}x{} must be at least 1x1 and at most 2^28 pixels",
                self.width, self.height
            ));
        }
        if self.spp == 0 {
            return bad("--spp must be at least 1".into());
        }
        if self.rr_depth == 0 {
            return bad("russian roulette depth must be at least 1".into());
        }
        if !self.background.is_finite() || self.background.min_element() < 0.0 {
            return bad(format!(
                "--background {} must be finite and non-negative",
                self.background
            ));
        }
        if let Some(c) = self.camera
            && c >= scene.cameras.len()
        {
            return bad(format!(
                "--camera {c}: the scene has {} camera(s)",
                scene.cameras.len()
            ));
        }
        // With at most 10 origin levels and 4096² direction bins a key fits in 54 bits.
        let c = &self.cluster;
        if c.origin_level > 10 {
            return bad(format!(
                "--cluster-cell {} must be at most 10 (2^10 origin cells per axis)",
                c.origin_level
            ));
        }
        if c.max_size == 0 || c.min_size > c.max_size {
            return bad(format!(
                "--cluster-max {} must be at least 1 and at least --cluster-min {}",
                c.max_size, c.min_size
            ));
        }
        if c.dir_bins == 0 || c.dir_bins > 1 << 12 {
            return bad(format!(
                "the direction grid of {} bins a side must have 1 to 4096",
                c.dir_bins
            ));
        }
        if let Some(r) = scene.relative_resolution()
            && r > MIN_RELATIVE_RESOLUTION
        {
            let (lo, hi) = scene.bounds();
            return bad(format!(
                "the scene lies {:.3e} units from the origin but spans only {:.3e}: float32 \
                 resolves 1/{:.0} of its size there, and at least 1/{:.0} is needed for a \
                 faithful image; move the scene nearer the origin (or scale it up)",
                lo.abs().max(hi.abs()).max_element(),
                (hi - lo).max_element(),
                1.0 / r,
                1.0 / MIN_RELATIVE_RESOLUTION
            ));
        }
        if let Some(a) = self.adaptive
            && (!a.target_error.is_finite() || a.target_error < 0.0 || a.min_spp == 0)
        {
            return bad(format!(
                "--target-error {} must be finite and non-negative, --min-spp {} at least 1",
                a.target_error, a.min_spp
            ));
        }
        if self.max_paths_in_flight == 0 {
            return bad("paths in flight must be at least 1".into());
        }
        if self.passes_in_flight == 0 || self.passes_in_flight > 64 {
            return bad(format!(
                "passes in flight must be 1 to 64, not {}",
                self.passes_in_flight
            ));
        }
        Ok(())
    }

    fn camera(&self, prepared: &Prepared) -> Camera {
        let cameras = &prepared.scene.cameras;
        let desc = match self.camera {
            Some(i) => cameras[i],
            None => cameras
                .first()
                .copied()
                .unwrap_or_else(|| CameraDesc::framing(prepared.bounds.0, prepared.bounds.1)),
        };
        Camera::new(&desc, self.width, self.height)
    }
}

/// Where a render stands between passes. With the film it is all a render needs to go on
/// to the same image (`--checkpoint` saves both, `--resume` continues from them).
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Position {
    /// The pixels of the current round, in camera-ray order; `None`: all pixels in
    /// [`tile_order`] (every round but the later rounds of adaptive sampling).
    pub active: Option<Vec<u32>>,
    /// The round's first sample index.
    pub sample_base: u32,
    /// Samples per active pixel in the round.
    pub count: u32,
    /// Paths of the round already in the film.
    pub first: u64,
    /// Paths of the render already in the film.
    pub done: u64,
    /// Passes already in the film.
    pub passes: u64,
    /// Rounds already finished (adaptive sampling).
    pub rounds: u64,
}

/// A render to continue: the film and position a checkpoint saved.
pub struct Resume {
    /// The film so far.
    pub film: Film,
    /// Where the render stood.
    pub position: Position,
}

/// Renders `prepared` with `settings`; `backend` traces for the wavefront modes (classic
/// mode traces with the BVH directly, per ray). `observer` hears of every depth and pass.
pub fn render(
    prepared: &Prepared,
    settings: &RenderSettings,
    backend: &dyn TraceBackend,
    observer: &dyn Observer,
) -> Result<RenderOutput, RenderError> {
    render_from(prepared, settings, backend, observer, None)
}

/// [`render`], continuing from `resume` when given: the image is the one an uninterrupted
/// render gives, to the bit. The stats count the work done since the resume.
pub fn render_from(
    prepared: &Prepared,
    settings: &RenderSettings,
    backend: &dyn TraceBackend,
    observer: &dyn Observer,
    resume: Option<Resume>,
) -> Result<RenderOutput, RenderError> {
    settings.validate(&prepared.scene)?;
    let tiles = tile_order(settings.width, settings.height);
    let camera = settings.camera(prepared);
    let pixels = u64::from(settings.width) * u64::from(settings.height);
    let total = settings.paths();
    let mut stats = RenderStats {
        schema: 1,
        mode: settings.mode.name().into(),
        ..RenderStats::default()
    };
    let start = Instant::now();
    let (mut film, mut at) = match resume {
        Some(r) => {
            check_resume(&r, settings, total)?;
            (r.film, r.position)
        }
        None => {
            let film = if settings.aovs {
                Film::with_aovs(settings.width, settings.height)
            } else {
                Film::new(settings.width, settings.height)
            };
            let count = match settings.adaptive {
                Some(a) => a.min_spp.clamp(1, settings.spp),
                None => settings.spp,
            };
            let position = Position {
                active: None,
                sample_base: 0,
                count,
                first: 0,
                done: 0,
                passes: 0,
                rounds: 0,
            };
            (film, position)
        }
    };
    stats.totals.resumed_at_paths = at.done;
    if !settings.no_skip && prepared.lights.is_empty() && settings.background == Vec3::ZERO {
        // Nothing emits and nothing comes from outside: every path carries zero radiance.
        // The film stays black, alpha included (coverage is not traced either).
        tracing::warn!(
            "nothing emits light and the background is black: the image is black, nothing traced"
        );
        stats.totals.dark_scene_paths_skipped = total;
        stats.finish(start.elapsed().as_secs_f64());
        observer.finished(&film);
        return Ok(RenderOutput { film, stats });
    }
    // Rounds: all pixels for the first samples, then (adaptive only) the pixels whose error
    // is still above the target, each round doubling their samples up to `spp`. Each pass
    // in flight keeps its path arrays from pass to pass.
    let mut buffers: Vec<PassBuffers> = Vec::new();
    buffers.resize_with(settings.passes_in_flight, PassBuffers::default);
    loop {
        let active = at.active.as_deref().unwrap_or(&tiles);
        let ctx = ShadingContext {
            pixel_order: active,
            sample_base: at.sample_base,
            scene: &prepared.scene,
            lights: &prepared.lights,
            camera,
            width: settings.width,
            max_depth: settings.max_depth,
            rr_depth: settings.rr_depth,
            background: settings.background,
            seed: settings.seed,
            light_sampling: settings.light_sampling,
            no_skip: settings.no_skip,
        };
        let round = active.len() as u64 * u64::from(at.count);
        // Passes in flight share the paths in flight.
        let per_pass = (settings.max_paths_in_flight / settings.passes_in_flight).max(1) as u64;
        while at.first < round {
            let mut ranges = Vec::new();
            let mut first = at.first;
            while ranges.len() < settings.passes_in_flight && first < round {
                let n = (round - first).min(per_pass);
                ranges.push(first..first + n);
                first += n;
            }
            let in_flight: u64 = ranges.iter().map(|r| r.end - r.start).sum();
            stats.totals.paths_in_flight = stats.totals.paths_in_flight.max(in_flight);
            let work = ranges.iter().cloned().zip(buffers.iter_mut()).collect();
            let rendered = render_passes(&ctx, settings, prepared, backend, work, &at, observer);
            for (range, result) in ranges.into_iter().zip(rendered) {
                let (samples, pass_stats) = result?;
                stats.absorb(pass_stats);
                let n = range.end - range.start;
                for s in samples {
                    if s.radiance.is_finite() {
                        film.add(s.pixel, s.radiance, s.alpha);
                    } else {
                        stats.totals.nonfinite_samples += 1;
                        film.add(s.pixel, Vec3::ZERO, s.alpha);
                    }
                    film.add_first_hit(s.pixel, &s.first);
                }
                stats.totals.passes += 1;
                at.first += n;
                at.done += n;
                at.passes += 1;
                let rays = stats
                    .depths
                    .iter()
                    .map(|d| d.closest.rays + d.shadow.rays)
                    .sum();
                let report = PassDone {
                    pass: at.passes - 1,
                    done: at.done,
                    total,
                    resumed_at: stats.totals.resumed_at_paths,
                    rays,
                    elapsed_s: start.elapsed().as_secs_f64(),
                    stats: &stats,
                };
                observer.pass_done(&report, &film, &at);
            }
        }
        let Some(adaptive) = settings.adaptive else {
            break;
        };
        at.rounds += 1;
        let a = stats.totals.adaptive.get_or_insert_default();
        a.rounds = at.rounds;
        a.samples = at.done;
        let next_base = at.sample_base + at.count;
        if next_base >= settings.spp {
            break;
        }
        let next = adaptive::unconverged(&film, active, &adaptive);
        if next.is_empty() {
            break;
        }
        at = Position {
            active: Some(next),
            sample_base: next_base,
            count: next_base.min(settings.spp - next_base),
            first: 0,
            ..at
        };
    }
    if let Some(a) = &mut stats.totals.adaptive {
        a.samples_saved = total - at.done;
        a.pixels_stopped_early = (0..pixels as u32)
            .filter(|&p| film.samples(p) < settings.spp)
            .count() as u64;
    }
    stats.finish(start.elapsed().as_secs_f64());
    observer.finished(&film);
    Ok(RenderOutput { film, stats })
}

/// Refuses to continue from a checkpoint that does not fit `settings`.
fn check_resume(r: &Resume, settings: &RenderSettings, total: u64) -> Result<(), SettingsError> {
    let bad = |m: String| Err(SettingsError::Invalid(m));
    if (r.film.width, r.film.height) != (settings.width, settings.height) {
        return bad(format!(
            "the checkpoint's film is {}x{}, the render {}x{}",
            r.film.width, r.film.height, settings.width, settings.height
        ));
    }
    if r.film.has_aovs() != settings.aovs {
        return bad("the checkpoint was saved with other --aov settings".into());
    }
    let p = &r.position;
    let pixels = u64::from(settings.width) * u64::from(settings.height);
    let in_range = p.done <= total
        && p.sample_base
            .checked_add(p.count)
            .is_some_and(|s| s <= settings.spp)
        && p.active
            .as_ref()
            .is_none_or(|a| a.iter().all(|&x| u64::from(x) < pixels))
        && p.first <= p.active.as_ref().map_or(pixels, |a| a.len() as u64) * u64::from(p.count);
    if !in_range {
        return bad("the checkpoint's position does not fit this render's settings".into());
    }
    Ok(())
}

/// The pass being rendered: its paths, and what its reports need.
pub struct Pass<'a> {
    /// Its index over the whole render.
    pub index: u64,
    /// The numbers of its paths.
    pub paths: std::ops::Range<u64>,
    /// Who hears of its depths.
    pub observer: &'a dyn Observer,
}

/// What one pass gives: its samples in path order and its statistics.
type PassResult = Result<(Vec<PathSample>, RenderStats), TraceError>;

/// The passes of `work` (numbered from `at.passes`: their paths, each with buffers of its
/// own), at once when there are several, each on a thread of the current pool; results in
/// pass order.
fn render_passes(
    ctx: &ShadingContext,
    settings: &RenderSettings,
    prepared: &Prepared,
    backend: &dyn TraceBackend,
    work: Vec<(std::ops::Range<u64>, &mut PassBuffers)>,
    at: &Position,
    observer: &dyn Observer,
) -> Vec<PassResult> {
    let one = |k: usize, paths, buffers: &mut PassBuffers| -> PassResult {
        let pass = Pass {
            index: at.passes + k as u64,
            paths,
            observer,
        };
        let mut stats = RenderStats::default();
        let samples = render_pass(ctx, settings, prepared, backend, pass, buffers, &mut stats)?;
        Ok((samples, stats))
    };
    if work.len() == 1 {
        return work
            .into_iter()
            .map(|(paths, b)| one(0, paths, b))
            .collect();
    }
    let mut results: Vec<Option<PassResult>> = (0..work.len()).map(|_| None).collect();
    rayon::scope(|s| {
        for (k, (slot, (paths, b))) in results.iter_mut().zip(work).enumerate() {
            let one = &one;
            s.spawn(move |_| *slot = Some(one(k, paths, b)));
        }
    });
    results
        .into_iter()
        .map(|r| r.unwrap_or_else(|| Err(TraceError("a pass did not finish".into()))))
        .collect()
}

/// One pass in the loop of `settings.mode`, the wavefront modes in `buffers`.
fn render_pass(
    ctx: &ShadingContext,
    settings: &RenderSettings,
    prepared: &Prepared,
    backend: &dyn TraceBackend,
    pass: Pass,
    buffers: &mut PassBuffers,
    stats: &mut RenderStats,
) -> Result<Vec<PathSample>, TraceError> {
    Ok(match settings.mode {
        Mode::Classic => classic::render_pass(ctx, &prepared.bvh, pass.paths, stats),
        Mode::Wavefront | Mode::Clustered => wavefront::render_pass(
            ctx,
            settings,
            backend,
            wavefront::SceneFacts {
                bounds: prepared.bounds,
                bvh_bytes: prepared.bvh.memory_bytes(),
            },
            pass,
            buffers,
            stats,
        )?,
    })
}

/// A finished path: its pixel, radiance, alpha (1 if the camera ray hit) and first hit.
#[derive(Clone, Copy, Debug)]
pub struct PathSample {
    /// The pixel.
    pub pixel: u32,
    /// The radiance it carries.
    pub radiance: Vec3,
    /// 1 if its camera ray hit geometry, else 0.
    pub alpha: f32,
    /// What its camera ray hit (the AOVs).
    pub first: FirstHit,
}

impl PathSample {
    /// The sample a finished path state makes.
    pub fn of(state: &path::PathState) -> PathSample {
        PathSample {
            pixel: state.pixel,
            radiance: state.radiance,
            alpha: state.alpha,
            first: state.first,
        }
    }
}

/// Pixels in the order camera rays are generated: 8×8 tiles row by row, pixels inside a
/// tile row by row, so consecutive camera rays are neighbours (coherent at depth 0). Only the
/// order of work changes; each sample still lands on its own pixel.
pub fn tile_order(width: u32, height: u32) -> Vec<u32> {
    const TILE: u32 = 8;
    let mut order = Vec::with_capacity(width as usize * height as usize);
    for ty in (0..height).step_by(TILE as usize) {
        for tx in (0..width).step_by(TILE as usize) {
            for y in ty..(ty + TILE).min(height) {
                for x in tx..(tx + TILE).min(width) {
                    order.push(y * width + x);
                }
            }
        }
    }
    order
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tile_order_is_a_permutation_of_the_pixels() {
        for (w, h) in [(1, 1), (8, 8), (13, 5), (64, 17)] {
            let mut o = tile_order(w, h);
            assert_eq!(o.len(), (w * h) as usize);
            o.sort_unstable();
            assert!(o.iter().enumerate().all(|(i, &p)| i as u32 == p), "{w}x{h}");
        }
        assert_eq!(&tile_order(16, 2)[..10], &[0, 1, 2, 3, 4, 5, 6, 7, 16, 17]);
    }
}
