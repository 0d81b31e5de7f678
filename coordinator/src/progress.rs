//! The render's progress for a person watching: on a terminal, two bars (the whole render in
//! paths with its rays/s and ETA, and the current pass's depths); elsewhere (a log file, a
//! container's output) one line per pass; nothing with `--quiet`.

use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

use clustrace_common::film::Film;

use crate::render::{DepthDone, Observer, PassDone, Position};

/// How progress is shown.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Style {
    /// Bars on a terminal.
    Bars,
    /// One line per pass on stderr.
    Lines,
    /// Nothing.
    Quiet,
}

/// Shows a render's progress on stderr.
pub struct Progress {
    style: Style,
    total: u64,
    paths_per_pass: u64,
    bars: Option<(MultiProgress, ProgressBar, ProgressBar)>,
    /// When the current pass started (the previous one ended) and its rays so far.
    state: Mutex<State>,
}

struct State {
    pass_start: Instant,
    pass_rays: u64,
}

impl Progress {
    /// Progress of a render of `total` paths in passes of at most `paths_per_pass`.
    pub fn new(style: Style, total: u64, paths_per_pass: u64, max_depth: u32) -> Progress {
        let bars = (style == Style::Bars).then(|| {
            let multi = MultiProgress::new();
            let style = |t: &str| {
                ProgressStyle::with_template(t).unwrap_or_else(|_| ProgressStyle::default_bar())
            };
            let all = multi.add(ProgressBar::new(total));
            all.set_style(style(
                "{elapsed_precise} [{bar:40}] {percent:>3}% of {human_len} paths, {msg}, eta {eta}",
            ));
            all.set_message("starting");
            all.enable_steady_tick(Duration::from_millis(500));
            let depth = multi.add(ProgressBar::new(u64::from(max_depth) + 1));
            depth.set_style(style("           [{bar:40}] {msg}"));
            (multi, all, depth)
        });
        Progress {
            style,
            total,
            paths_per_pass: paths_per_pass.max(1),
            bars,
            state: Mutex::new(State {
                pass_start: Instant::now(),
                pass_rays: 0,
            }),
        }
    }

    fn state(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Seconds as "1h02m", "3m05s" or "12s".
pub fn human_duration(s: f64) -> String {
    if !s.is_finite() {
        return "?".into();
    }
    let s = s.round() as u64;
    match s {
        0..60 => format!("{s}s"),
        60..3600 => format!("{}m{:02}s", s / 60, s % 60),
        _ => format!("{}h{:02}m", s / 3600, s % 3600 / 60),
    }
}

impl Observer for Progress {
    fn depth_done(&self, d: &DepthDone) {
        let Some((_, _, bar)) = &self.bars else {
            return;
        };
        let mut st = self.state();
        st.pass_rays += d.rays + d.shadow_rays;
        let rate = st.pass_rays as f64 / st.pass_start.elapsed().as_secs_f64().max(1e-9);
        bar.set_position(u64::from(d.depth) + 1);
        bar.set_message(format!(
            "pass {} depth {}/{}: {} rays + {} shadow rays, {:.2} M rays/s",
            d.pass + 1,
            d.depth,
            d.max_depth,
            d.rays,
            d.shadow_rays,
            rate / 1e6
        ));
    }

    fn pass_done(&self, p: &PassDone, _film: &Film, _position: &Position) {
        {
            // The next pass's depths are timed from here.
            let mut st = self.state();
            st.pass_start = Instant::now();
            st.pass_rays = 0;
        }
        let rate = p.rays as f64 / p.elapsed_s.max(1e-9);
        let fresh = p.done.saturating_sub(p.resumed_at).max(1);
        let eta = p.elapsed_s * p.total.saturating_sub(p.done) as f64 / fresh as f64;
        match (&self.bars, self.style) {
            (Some((_, all, depth)), _) => {
                all.set_position(p.done);
                all.set_message(format!("{:.2} M rays/s", rate / 1e6));
                depth.set_position(0);
            }
            (None, Style::Lines) => eprintln!(
                "clustrace: pass {}/{}: {} of {} paths ({:.1} %), {:.2} M rays/s, {} elapsed, eta {}",
                p.pass + 1,
                self.total.div_ceil(self.paths_per_pass).max(p.pass + 1),
                p.done,
                p.total,
                100.0 * p.done as f64 / p.total.max(1) as f64,
                rate / 1e6,
                human_duration(p.elapsed_s),
                human_duration(eta),
            ),
            _ => {}
        }
    }

    fn finished(&self, _film: &Film) {
        if let Some((multi, all, depth)) = &self.bars {
            depth.finish_and_clear();
            all.finish_and_clear();
            let _ = multi.clear();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_read_as_a_person_writes_them() {
        assert_eq!(human_duration(12.4), "12s");
        assert_eq!(human_duration(185.0), "3m05s");
        assert_eq!(human_duration(3720.0), "1h02m");
        assert_eq!(human_duration(f64::INFINITY), "?");
    }
}
