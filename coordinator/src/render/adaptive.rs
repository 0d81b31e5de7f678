//! Adaptive sampling: after each round a pixel stops receiving samples once the estimated
//! relative error of its mean is below the target. A pixel's samples are the same
//! (pixel, sample) paths as in a uniform render, taken in the same order, so an adaptive
//! pixel that stopped at n samples is exactly the uniform render's pixel at n spp.
//!
//! The error of a pixel is the standard error of its mean luminance over the larger of its
//! mean and a floor of 5 % of the image's mean luminance: dark pixels are judged against the
//! image's brightness, not their own (which would keep them sampling forever for an error
//! nobody sees). A pixel needs `min_spp` samples before it may stop, and a pixel whose samples
//! are all equal so far (zero variance: all black, say) needs four times that, so that a
//! rare bright path is not ruled out after a few dark ones. A pixel stops only with its
//! eight neighbours below the target too.
//!
//! Stopping on the samples' own error estimate is not unbiased: a pixel whose samples
//! happened to agree stops early with a value off the truth (measured in BENCHMARKS.md).

use serde::Serialize;

use clustrace_common::film::Film;

/// Adaptive sampling settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Adaptive {
    /// Target relative error of a pixel's mean (e.g. 0.05).
    pub target_error: f32,
    /// Samples every pixel gets before it may stop.
    pub min_spp: u32,
}

/// What adaptive sampling did (in `--stats-json` under `totals.adaptive`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct AdaptiveStats {
    /// Rounds rendered.
    pub rounds: u64,
    /// Samples taken.
    pub samples: u64,
    /// Samples not taken: pixels × spp − samples.
    pub samples_saved: u64,
    /// Pixels that stopped below `spp`.
    pub pixels_stopped_early: u64,
}

/// Floor of the error's denominator, as a fraction of the image's mean luminance.
pub const DARK_FLOOR: f64 = 0.05;

/// The pixels of `active` that have not reached the target, in their order. A pixel stops
/// only when it and its eight neighbours are all below the target: an edge pixel whose few
/// samples happen to agree (all sky, say) is held back by its neighbours' variance.
pub fn unconverged(film: &Film, active: &[u32], a: &Adaptive) -> Vec<u32> {
    let (w, h) = (film.width, film.height);
    let pixels = w * h;
    let stats: Vec<(f64, f64)> = (0..pixels).map(|p| film.mean_and_error(p)).collect();
    let image_mean = stats.iter().map(|s| s.0).sum::<f64>() / f64::from(pixels.max(1));
    let floor = (DARK_FLOOR * image_mean).max(1e-12);
    // Each pixel's own verdict: still above the target (or short of its minimum samples).
    let open: Vec<bool> = (0..pixels)
        .map(|p| {
            let (mean, err) = stats[p as usize];
            let needed = if err == 0.0 { 4 * a.min_spp } else { a.min_spp };
            film.samples(p) < needed || err / mean.max(floor) >= f64::from(a.target_error)
        })
        .collect();
    active
        .iter()
        .copied()
        .filter(|&p| {
            let (x, y) = ((p % w) as i64, (p / w) as i64);
            (-1..=1).any(|dy| {
                (-1..=1).any(|dx| {
                    let (nx, ny) = (x + dx, y + dy);
                    nx >= 0
                        && ny >= 0
                        && nx < i64::from(w)
                        && ny < i64::from(h)
                        && open[(ny * i64::from(w) + nx) as usize]
                })
            })
        })
        .collect()
}
