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
pub mod path;
pub mod wavefront;

use std::sync::Arc;
use std::time::Instant;

use glam::Vec3;

use clustrace_common::bvh::Bvh;
use clustrace_common::camera::{Camera, CameraDesc};
use clustrace_common::film::Film;
use clustrace_common::light::LightSet;
use clustrace_common::scene::Scene;
use clustrace_common::trace::{TraceBackend, TraceError, Traversal};

use crate::cluster::{ClusterParams, ClusterPolicy};
use crate::stats::RenderStats;
pub use path::LightSampling;
use path::ShadingContext;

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
    /// Most paths in flight in one pass.
    pub max_paths_in_flight: usize,
    /// How direct light is estimated.
    pub light_sampling: LightSampling,
    /// Do the work the skips avoid (`--no-skip`): a dark scene is traced, shadow rays toward
    /// culled light samples are traced. For tests: the image must not change.
    pub no_skip: bool,
    /// Adaptive sampling: pixels stop at their target error (`spp` is then the cap).
    pub adaptive: Option<adaptive::Adaptive>,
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
            light_sampling: LightSampling::Mis,
            no_skip: false,
            adaptive: None,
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
        if self.cluster.dir_bins == 0
            || self.cluster.origin_level > 10
            || self.cluster.max_size == 0
        {
            return bad(
                "cluster parameters: direction bins >= 1, origin level <= 10, max size >= 1".into(),
            );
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

/// Renders `prepared` with `settings`; `backend` traces for the wavefront modes (classic
/// mode traces with the BVH directly, per ray). `progress(done, total)` is called after
/// each pass with counts of paths.
pub fn render(
    prepared: &Prepared,
    settings: &RenderSettings,
    backend: &dyn TraceBackend,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<RenderOutput, RenderError> {
    settings.validate(&prepared.scene)?;
    let tiles = tile_order(settings.width, settings.height);
    let camera = settings.camera(prepared);
    let pixels = u64::from(settings.width) * u64::from(settings.height);
    let total = pixels * u64::from(settings.spp);
    let mut film = Film::new(settings.width, settings.height);
    let mut stats = RenderStats {
        schema: 1,
        mode: settings.mode.name().into(),
        ..RenderStats::default()
    };
    let start = Instant::now();
    if !settings.no_skip && prepared.lights.is_empty() && settings.background == Vec3::ZERO {
        // Nothing emits and nothing comes from outside: every path carries zero radiance.
        // The film stays black, alpha included (coverage is not traced either).
        tracing::warn!(
            "nothing emits light and the background is black: the image is black, nothing traced"
        );
        stats.totals.dark_scene_paths_skipped = total;
        progress(total, total);
        stats.finish(start.elapsed().as_secs_f64());
        return Ok(RenderOutput { film, stats });
    }
    // Rounds: all pixels for the first samples, then (adaptive only) the pixels whose error
    // is still above the target, each round doubling their samples up to `spp`.
    let mut active = tiles.clone();
    let mut count = match settings.adaptive {
        Some(a) => a.min_spp.clamp(1, settings.spp),
        None => settings.spp,
    };
    let mut done = 0u64;
    let mut sample_base = 0u32;
    loop {
        let ctx = ShadingContext {
            pixel_order: &active,
            sample_base,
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
        let round = active.len() as u64 * u64::from(count);
        let mut first = 0u64;
        while first < round {
            let n = (round - first).min(settings.max_paths_in_flight as u64);
            let samples = render_pass(
                &ctx,
                settings,
                prepared,
                backend,
                first..first + n,
                &mut stats,
            )?;
            for (pixel, radiance, alpha) in samples {
                if radiance.is_finite() {
                    film.add(pixel, radiance, alpha);
                } else {
                    stats.totals.nonfinite_samples += 1;
                    film.add(pixel, Vec3::ZERO, alpha);
                }
            }
            stats.totals.passes += 1;
            stats.totals.paths_in_flight = stats.totals.paths_in_flight.max(n);
            first += n;
            done += n;
            progress(done, total);
        }
        let Some(adaptive) = settings.adaptive else {
            break;
        };
        let a = stats.totals.adaptive.get_or_insert_default();
        a.rounds += 1;
        a.samples = done;
        sample_base += count;
        if sample_base >= settings.spp {
            break;
        }
        active = adaptive::unconverged(&film, &active, &adaptive);
        if active.is_empty() {
            break;
        }
        count = sample_base.min(settings.spp - sample_base);
    }
    if let Some(a) = &mut stats.totals.adaptive {
        a.samples_saved = total - done;
        a.pixels_stopped_early = (0..pixels as u32)
            .filter(|&p| film.samples(p) < settings.spp)
            .count() as u64;
    }
    if done < total {
        // Adaptive sampling stopped early: the render is complete all the same.
        progress(total, total);
    }
    stats.finish(start.elapsed().as_secs_f64());
    Ok(RenderOutput { film, stats })
}

/// One pass of the paths numbered `range` in the loop of `settings.mode`.
fn render_pass(
    ctx: &ShadingContext,
    settings: &RenderSettings,
    prepared: &Prepared,
    backend: &dyn TraceBackend,
    range: std::ops::Range<u64>,
    stats: &mut RenderStats,
) -> Result<Vec<PathSample>, TraceError> {
    Ok(match settings.mode {
        Mode::Classic => classic::render_pass(ctx, &prepared.bvh, range, stats),
        Mode::Wavefront | Mode::Clustered => wavefront::render_pass(
            ctx,
            settings,
            backend,
            wavefront::SceneFacts {
                bounds: prepared.bounds,
                bvh_bytes: prepared.bvh.memory_bytes(),
            },
            range,
            stats,
        )?,
    })
}

/// A finished path: its pixel, its radiance and its alpha (1 if the camera ray hit).
pub type PathSample = (u32, Vec3, f32);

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
