//! What a render reports while it runs: a depth of a pass traced, a pass added to the film.
//! The command line hangs its progress bars, previews, checkpoints and the web page on it;
//! tests and benchmarks pass [`Silent`]. An observer only reads: it never changes a sample.

use clustrace_common::film::Film;

use super::Position;
use crate::stats::RenderStats;

/// A depth of a pass, traced and shaded (wavefront and clustered modes; classic mode traces
/// each path to its end and reports passes only).
#[derive(Clone, Copy, Debug)]
pub struct DepthDone {
    /// The pass (0-based, counted over the whole render).
    pub pass: u64,
    /// The depth (0 = camera rays).
    pub depth: u32,
    /// Closest-hit rays traced at this depth.
    pub rays: u64,
    /// Shadow rays traced at this depth.
    pub shadow_rays: u64,
    /// Paths of the pass.
    pub paths: u64,
    /// The bounce limit: no pass goes deeper than `max_depth` + 1 depths.
    pub max_depth: u32,
}

/// A pass added to the film.
#[derive(Clone, Copy, Debug)]
pub struct PassDone<'a> {
    /// The pass (0-based).
    pub pass: u64,
    /// Paths done so far, this pass included.
    pub done: u64,
    /// Paths of the whole render (pixels × spp; adaptive sampling may stop short of it).
    pub total: u64,
    /// Paths that were in the film when this run started (from a checkpoint), else 0.
    pub resumed_at: u64,
    /// Closest-hit and shadow rays traced so far (since the start or the resume).
    pub rays: u64,
    /// Seconds since the render (or the resume) started.
    pub elapsed_s: f64,
    /// The render's statistics so far (per depth: rays, clusters and their sizes).
    pub stats: &'a RenderStats,
}

/// Receives a render's reports. Every method defaults to doing nothing.
pub trait Observer: Send + Sync {
    /// A depth of the current pass is done.
    fn depth_done(&self, _report: &DepthDone) {}

    /// A pass is in the film: `film` is the image so far, `position` where the render stands
    /// (enough to continue it). An observer that fails (a full disk) says so in the log: the
    /// render goes on.
    fn pass_done(&self, _report: &PassDone, _film: &Film, _position: &Position) {}

    /// The render has ended, complete (adaptive sampling may have stopped it early).
    fn finished(&self, _film: &Film) {}
}

/// The observer that ignores everything.
pub struct Silent;

impl Observer for Silent {}

/// Several observers, told in order.
pub struct Fanout(pub Vec<std::sync::Arc<dyn Observer>>);

impl Observer for Fanout {
    fn depth_done(&self, report: &DepthDone) {
        for o in &self.0 {
            o.depth_done(report);
        }
    }

    fn pass_done(&self, report: &PassDone, film: &Film, position: &Position) {
        for o in &self.0 {
            o.pass_done(report, film, position);
        }
    }

    fn finished(&self, film: &Film) {
        for o in &self.0 {
            o.finished(film);
        }
    }
}
