//! The wavefront loop (and, with clustering on, the paper's clustered loop): at each depth
//! the stages run over all live paths of the pass, one after the other:
//!
//! ```text
//! generate   camera rays for every path                         (depth 0 only)
//! order      cluster the depth's rays, or keep them in path order in fixed chunks; the
//!            previous depth's queued shadow rays the same way
//! traverse   the backend traces both sets as one batch; results are matched back to
//!            paths by ray id
//! resolve    the previous depth's unoccluded shadow rays add their light: that depth is done
//! shade      emission, next-event estimation (shadow ray queued as data), BSDF sample
//! end        paths without a next ray retire; the others form the next depth
//! ```
//!
//! A depth's shadow rays and the next depth's rays do not depend on each other, so they
//! share a batch (on a farm, one barrier per depth instead of two); each path still adds
//! its shadow light before it shades its next hit, in the order the classic loop does.
//!
//! Ray id = path id (index in the pass): every queue entry carries it and results are
//! written back through it, never by position in a sorted order.

use std::time::Instant;

use glam::Vec3;
use rayon::prelude::*;

use clustrace_common::ray::{Hit, Ray};
use clustrace_common::trace::{SetCost, TraceBackend, TraceError, TraceSet, Traversal};

use super::path::{PathState, ShadingContext};
use super::{DepthDone, Mode, Pass, PathSample, RenderSettings};
use crate::cluster::{self, Clustering};
use crate::stats::{RayStats, RenderStats};

/// What the trace stages need to know of the scene, computed once per render.
#[derive(Clone, Copy, Debug)]
pub struct SceneFacts {
    /// The scene's bounds (min, max): the origin grid of the cluster keys.
    pub bounds: (Vec3, Vec3),
    /// Bytes of the BVH: the automatic clustering policy's input.
    pub bvh_bytes: usize,
}

/// How many paths ahead the shade stage prefetches a hit's triangle data (24 did no better
/// than 8 in one paired run of four renders each).
const SHADE_PREFETCH_AHEAD: usize = 8;

/// Paths per task of the shade stage: each task shades the live paths of its chunk of the
/// pass.
const SHADE_CHUNK: usize = 4096;

/// What the trace stages of a pass share.
struct StageContext<'a> {
    settings: &'a RenderSettings,
    bounds: (Vec3, Vec3),
    bvh_bytes: usize,
}

/// Puts the rays `ids` in trace order, and says how to traverse them: clusters in
/// clustered mode where the policy says sorting pays, path order in fixed chunks otherwise;
/// records the decision.
fn order_rays(
    sc: &StageContext,
    camera_rays: bool,
    rays: &[Ray],
    ids: &[u32],
    stats: &mut RayStats,
) -> (Clustering, Traversal) {
    let settings = sc.settings;
    // Unclustered chunks are traced ray by ray.
    let mut traversal = Traversal::PerRay;
    if settings.mode == Mode::Clustered {
        let d = cluster::decide(
            settings.cluster_policy,
            camera_rays,
            ids.len(),
            sc.bvh_bytes,
            settings.traversal,
        );
        stats.sorted.push((d.sort, d.traversal, d.why.to_string()));
        if d.sort {
            let params = settings.cluster.sized_for(ids.len());
            stats.cluster_params.push(params);
            let clustering = cluster::cluster(rays, ids, sc.bounds.0, sc.bounds.1, &params);
            return (clustering, d.traversal);
        }
        traversal = d.traversal;
    }
    // Unsorted, in path order: fixed chunks. A stream amortizes each node fetch over its
    // rays, so streams take chunks of the largest cluster size.
    let chunk = match traversal {
        Traversal::Stream => settings.cluster.max_size.max(1),
        Traversal::PerRay => settings.chunk_size,
    };
    let clustering = Clustering {
        order: ids.to_vec(),
        clusters: cluster::chunks(ids.len(), chunk),
    };
    (clustering, traversal)
}

/// Orders one set of a batch, timing it into `stats`.
fn order_stage(
    sc: &StageContext,
    camera_rays: bool,
    rays: &[Ray],
    ids: &[u32],
    stats: &mut RayStats,
) -> (Clustering, Traversal) {
    let t = Instant::now();
    let ordered = order_rays(sc, camera_rays, rays, ids, stats);
    stats.cluster_s += t.elapsed().as_secs_f64();
    ordered
}

/// Scatters one set's results (in trace order) back by ray id into `out`, recording its
/// cost and how many found something (`found`: a hit, an occlusion); returns the bytes of
/// its order, sort pairs and sorted results.
fn finish_stage<T: Copy>(
    clustering: &Clustering,
    sorted: &[T],
    out: &mut [T],
    found: impl Fn(&T) -> bool,
    cost: &SetCost,
    stats: &mut RayStats,
) -> usize {
    let t = Instant::now();
    for (&id, r) in clustering.order.iter().zip(sorted) {
        out[id as usize] = *r;
    }
    stats.traverse_s += cost.seconds + t.elapsed().as_secs_f64();
    stats.found += sorted.iter().filter(|r| found(r)).count() as u64;
    stats.add_trace(&cost.counters, &clustering.clusters);
    clustering.order.capacity() * 4
        + clustering.order.len() * (12 + 16)
        + std::mem::size_of_val(sorted)
}

/// The arrays of a pass's paths, kept from pass to pass: a pass of a million paths holds
/// about 270 MB of them, and arrays allocated afresh for each pass are mapped afresh, their
/// pages faulted in and zeroed by the kernel on first write (on the Cornell box at 16 spp,
/// four passes, 8 % of a single-threaded render's samples were the kernel's, the largest
/// share of them page faults writing a new pass's path states). Every pass writes every
/// entry it reads.
#[derive(Default)]
pub struct PassBuffers {
    states: Vec<PathState>,
    rays: Vec<Ray>,
    active: Vec<u32>,
    alive: Vec<bool>,
    hits: Vec<Hit>,
    shadow_rays: Vec<Ray>,
    shadow_value: Vec<Vec3>,
    has_shadow: Vec<bool>,
    occluded: Vec<bool>,
    shadow_ids: Vec<u32>,
}

/// Clears `v` and fills it with `n` copies of `value`, in the memory it already holds.
fn refill<T: Copy>(v: &mut Vec<T>, n: usize, value: T) {
    v.clear();
    v.resize(n, value);
}

/// Renders the paths of `pass` in the arrays of `buffers`; returns (pixel, radiance,
/// alpha) in path order.
pub fn render_pass(
    ctx: &ShadingContext,
    settings: &RenderSettings,
    backend: &dyn TraceBackend,
    facts: SceneFacts,
    pass: Pass,
    buffers: &mut PassBuffers,
    stats: &mut RenderStats,
) -> Result<Vec<PathSample>, TraceError> {
    let sc = StageContext {
        settings,
        bounds: facts.bounds,
        bvh_bytes: facts.bvh_bytes,
    };
    let range = pass.paths;
    let n = (range.end - range.start) as usize;

    let PassBuffers {
        states,
        rays,
        active,
        alive,
        hits,
        shadow_rays,
        shadow_value,
        has_shadow,
        occluded,
        shadow_ids,
    } = buffers;

    // generate
    let t = Instant::now();
    (0..n)
        .into_par_iter()
        .map(|i| ctx.numbered_path(range.start + i as u64))
        .unzip_into_vecs(states, rays);
    stats.depth(0).generate_s += t.elapsed().as_secs_f64();

    active.clear();
    active.extend(0..n as u32);
    refill(alive, n, true);
    refill(hits, n, Hit::MISS);
    let no_ray = Ray {
        origin: Vec3::ZERO,
        dir: Vec3::X,
        t_max: 0.0,
    };
    refill(shadow_rays, n, rays.first().copied().unwrap_or(no_ray));
    refill(shadow_value, n, Vec3::ZERO);
    refill(has_shadow, n, false);
    refill(occluded, n, false);
    shadow_ids.clear();
    let mut depth = 0u32;
    let mut peak_stage_bytes = 0usize;
    let mut depth_rays = 0u64;
    loop {
        // order + traverse, as one batch: this depth's rays and the previous depth's shadow
        // rays (they do not depend on each other), so a farm waits at one barrier per depth
        let (closest, closest_traversal) = if active.is_empty() {
            (Clustering::default(), Traversal::PerRay)
        } else {
            order_stage(
                &sc,
                depth == 0,
                rays,
                active,
                &mut stats.depth(depth).closest,
            )
        };
        let (shadows, shadow_traversal) = match depth.checked_sub(1) {
            Some(previous) if !shadow_ids.is_empty() => order_stage(
                &sc,
                false,
                shadow_rays,
                shadow_ids,
                &mut stats.depth(previous).shadow,
            ),
            _ => (Clustering::default(), Traversal::PerRay),
        };
        let mut sorted_hits = vec![Hit::MISS; closest.order.len()];
        let mut sorted_occluded = vec![false; shadows.order.len()];
        let (closest_cost, shadow_cost) = if active.is_empty() && shadow_ids.is_empty() {
            Default::default()
        } else {
            backend.trace_batch(
                TraceSet {
                    traversal: closest_traversal,
                    rays,
                    order: &closest.order,
                    clusters: &closest.clusters,
                    out: &mut sorted_hits,
                },
                TraceSet {
                    traversal: shadow_traversal,
                    rays: shadow_rays,
                    order: &shadows.order,
                    clusters: &shadows.clusters,
                    out: &mut sorted_occluded,
                },
            )?
        };
        let split = backend.take_split();
        let mut stage_bytes = 0;
        if !active.is_empty() {
            let d = &mut stats.depth(depth).closest;
            stage_bytes +=
                finish_stage(&closest, &sorted_hits, hits, Hit::is_hit, &closest_cost, d);
            // A farm batch's time split is counted with its closest rays.
            if let Some(split) = &split {
                d.remote.get_or_insert_default().add(split);
            }
        }

        // resolve the previous depth's shadow rays; that depth is done
        if let Some(previous) = depth.checked_sub(1) {
            if !shadow_ids.is_empty() {
                let d = &mut stats.depth(previous).shadow;
                stage_bytes += finish_stage(
                    &shadows,
                    &sorted_occluded,
                    occluded,
                    |&o| o,
                    &shadow_cost,
                    d,
                );
                if active.is_empty()
                    && let Some(split) = &split
                {
                    d.remote.get_or_insert_default().add(split);
                }
                for &id in shadow_ids.iter() {
                    if !occluded[id as usize] {
                        states[id as usize].radiance += shadow_value[id as usize];
                    }
                }
            }
            pass.observer.depth_done(&DepthDone {
                pass: pass.index,
                depth: previous,
                rays: depth_rays,
                shadow_rays: shadow_ids.len() as u64,
                paths: n as u64,
                max_depth: settings.max_depth,
            });
        }
        peak_stage_bytes = peak_stage_bytes.max(stage_bytes);
        if active.is_empty() {
            break;
        }

        // shade: every live path, in parallel, each touching only its own entries. The hits
        // are in path order but land anywhere in the scene's triangle arrays: each path
        // prefetches the triangle of the path a few places ahead, so its loads overlap the
        // shading in between (5 M triangles: the stage 5–21 % faster in six renders each,
        // median 12 %, BENCHMARKS.md, sixth session). Only the live paths (`active`) are
        // visited, chunk by chunk of the pass, so a deep depth does not walk every path in
        // flight; a path's shadow flag is set only when it queues a shadow ray, so the
        // flags of the last depth's shadow rays are cleared first.
        let t = Instant::now();
        for &id in shadow_ids.iter() {
            has_shadow[id as usize] = false;
        }
        states
            .par_chunks_mut(SHADE_CHUNK)
            .zip(rays.par_chunks_mut(SHADE_CHUNK))
            .zip(alive.par_chunks_mut(SHADE_CHUNK))
            .zip(
                shadow_rays
                    .par_chunks_mut(SHADE_CHUNK)
                    .zip(shadow_value.par_chunks_mut(SHADE_CHUNK))
                    .zip(has_shadow.par_chunks_mut(SHADE_CHUNK)),
            )
            .enumerate()
            .for_each(|(c, (((states, rays), alive), ((srays, svalues), shas)))| {
                let base = c * SHADE_CHUNK;
                let first = active.partition_point(|&id| (id as usize) < base);
                let end = first
                    + active[first..].partition_point(|&id| (id as usize) < base + states.len());
                for at in first..end {
                    if let Some(&ahead) = active.get(at + SHADE_PREFETCH_AHEAD)
                        && let ahead = &hits[ahead as usize]
                        && ahead.is_hit()
                    {
                        ctx.scene.prefetch_hit(ahead.prim);
                    }
                    let id = active[at] as usize;
                    let i = id - base;
                    let result = ctx.shade(&mut states[i], &rays[i], &hits[id]);
                    if let Some((r, v)) = result.shadow {
                        (srays[i], svalues[i], shas[i]) = (r, v, true);
                    }
                    match result.next {
                        Some(next) => rays[i] = next,
                        None => alive[i] = false,
                    }
                }
            });
        stats.depth(depth).shade_s += t.elapsed().as_secs_f64();

        // end: the shadow rays wait for the next batch; the paths that continue form the
        // next depth
        shadow_ids.clear();
        shadow_ids.extend(active.iter().copied().filter(|&i| has_shadow[i as usize]));
        depth_rays = active.len() as u64;
        active.retain(|&id| alive[id as usize]);
        depth += 1;
    }
    let pass_bytes = states.capacity() * size_of::<PathState>()
        + rays.capacity() * size_of::<Ray>()
        + hits.capacity() * size_of::<Hit>()
        + shadow_rays.capacity() * size_of::<Ray>()
        + shadow_value.capacity() * size_of::<Vec3>()
        + alive.capacity()
        + has_shadow.capacity()
        + occluded.capacity()
        + (active.capacity() + shadow_ids.capacity()) * 4
        + peak_stage_bytes;
    for s in states.iter() {
        stats.totals.work.add_path(&s.work);
    }
    // Per path the arrays hold room for: a pass smaller than the one before keeps its room.
    let per_path = pass_bytes as f64 / n.max(states.capacity()).max(1) as f64;
    stats.totals.bytes_per_path_in_flight = stats.totals.bytes_per_path_in_flight.max(per_path);
    Ok(states.iter().map(PathSample::of).collect())
}
