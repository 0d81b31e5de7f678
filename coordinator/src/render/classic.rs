//! The classic loop, the paper's baseline: each path is traced, shaded and continued to its
//! end before the next one starts; threads take paths in chunks. Rays are traced one at a
//! time with the shared BVH routines, so hits are the same bits as in the other modes.

use std::ops::Range;
use std::time::Instant;

use rayon::prelude::*;

use clustrace_common::bvh::{Bvh, TraceCounters};

use super::PathSample;
use super::path::{ShadeWork, ShadingContext};
use crate::stats::RenderStats;

/// Per-depth counters of one thread: (closest, shadow) per depth.
type DepthCounters = Vec<(TraceCounters, TraceCounters)>;

/// What one thread's chunk of paths counted.
#[derive(Default)]
struct ChunkCounters {
    depths: DepthCounters,
    /// (closest rays that hit, shadow rays occluded) per depth.
    found: Vec<(u64, u64)>,
    work: ShadeWork,
}

/// Renders the paths numbered `range`; returns (pixel, radiance, alpha)
/// in path order.
pub fn render_pass(
    ctx: &ShadingContext,
    bvh: &Bvh,
    range: Range<u64>,
    stats: &mut RenderStats,
) -> Vec<PathSample> {
    let start = Instant::now();
    let ids: Vec<u64> = range.collect();
    let (samples, counters): (Vec<Vec<PathSample>>, Vec<ChunkCounters>) = ids
        .par_chunks(1024)
        .map(|chunk| {
            let mut counters = ChunkCounters::default();
            let out = chunk
                .iter()
                .map(|&p| trace_path(ctx, bvh, p, &mut counters))
                .collect();
            (out, counters)
        })
        .unzip();
    let mut n_depths = 0;
    for thread in &counters {
        stats.totals.work.add(&thread.work);
        for (depth, ((closest, shadow), found)) in
            thread.depths.iter().zip(&thread.found).enumerate()
        {
            let d = stats.depth(depth as u32);
            d.closest.add_trace(closest, &[]);
            d.shadow.add_trace(shadow, &[]);
            d.closest.found += found.0;
            d.shadow.found += found.1;
            n_depths = n_depths.max(depth + 1);
        }
    }
    // Classic mode cannot separate stages in time: the pass time is booked as traversal of
    // depth 0, the other stage times stay zero.
    stats.depth(0).closest.traverse_s += start.elapsed().as_secs_f64();
    // In flight per path: its id and its (pixel, radiance, alpha) result.
    let per_path = (size_of::<u64>() + size_of::<PathSample>()) as f64;
    stats.totals.bytes_per_path_in_flight = stats.totals.bytes_per_path_in_flight.max(per_path);
    samples.into_iter().flatten().collect()
}

fn trace_path(ctx: &ShadingContext, bvh: &Bvh, p: u64, chunk: &mut ChunkCounters) -> PathSample {
    let (mut state, mut ray) = ctx.numbered_path(p);
    let (counters, found) = (&mut chunk.depths, &mut chunk.found);
    loop {
        let depth = state.depth as usize;
        if counters.len() <= depth {
            counters.resize(depth + 1, Default::default());
            found.resize(depth + 1, Default::default());
        }
        let hit = bvh.closest(&ray, &mut counters[depth].0);
        found[depth].0 += u64::from(hit.is_hit());
        let result = ctx.shade(&mut state, &ray, &hit);
        if let Some((shadow_ray, contribution)) = result.shadow {
            if bvh.occluded(&shadow_ray, &mut counters[depth].1) {
                found[depth].1 += 1;
            } else {
                state.radiance += contribution;
            }
        }
        match result.next {
            Some(next) => ray = next,
            None => {
                chunk.work.add_path(&state.work);
                return PathSample::of(&state);
            }
        }
    }
}
