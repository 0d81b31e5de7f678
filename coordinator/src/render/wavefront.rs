//! The wavefront loop (and, with clustering on, the paper's clustered loop): at each depth
//! the stages run over all live paths of the pass, one after the other:
//!
//! ```text
//! generate   camera rays for every path                         (depth 0 only)
//! order      cluster the depth's rays, or keep them in path order in fixed chunks
//! traverse   the backend traces them; hits are matched back to paths by ray id
//! shade      emission, next-event estimation (shadow ray queued as data), BSDF sample
//! shadow     order, trace and resolve the queued shadow rays the same way
//! end        paths without a next ray retire; the others form the next depth
//! ```
//!
//! Ray id = path id (index in the pass): every queue entry carries it and results are
//! written back through it, never by position in a sorted order.

use std::ops::Range;
use std::time::Instant;

use glam::Vec3;
use rayon::prelude::*;

use clustrace_common::bvh::TraceCounters;
use clustrace_common::ray::{Hit, Ray};
use clustrace_common::trace::{TraceBackend, TraceError, Traversal};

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

/// What the trace stages of a pass share.
struct StageContext<'a> {
    settings: &'a RenderSettings,
    backend: &'a dyn TraceBackend,
    bounds: (Vec3, Vec3),
    bvh_bytes: usize,
}

/// Puts the rays `ids` in trace order: clusters in clustered mode where the policy says
/// sorting pays, path order in fixed chunks otherwise; records the decision.
fn order_rays(
    sc: &StageContext,
    camera_rays: bool,
    rays: &[Ray],
    ids: &[u32],
    stats: &mut RayStats,
) -> Clustering {
    let settings = sc.settings;
    if settings.mode == Mode::Clustered {
        let (sort, why) = cluster::decide(
            settings.cluster_policy,
            camera_rays,
            ids.len(),
            sc.bvh_bytes,
        );
        stats.sorted.push((sort, why.to_string()));
        if sort {
            let params = settings.cluster.sized_for(ids.len());
            stats.cluster_params.push(params);
            return cluster::cluster(rays, ids, sc.bounds.0, sc.bounds.1, &params);
        }
    }
    // Unsorted, in path order: fixed chunks. A stream amortizes each node fetch over its
    // rays, so clustered mode's streams take chunks of the largest cluster size.
    let chunk = match (settings.mode, settings.traversal) {
        (Mode::Clustered, Traversal::Stream) => settings.cluster.max_size.max(1),
        _ => settings.chunk_size,
    };
    Clustering {
        order: ids.to_vec(),
        clusters: cluster::chunks(ids.len(), chunk),
    }
}

/// One trace stage: order, trace with `trace`, scatter the results by ray id into `out`.
fn trace_stage<T: Copy + Send + Default>(
    sc: &StageContext,
    camera_rays: bool,
    rays: &[Ray],
    ids: &[u32],
    out: &mut [T],
    stats: &mut RayStats,
    trace: impl FnOnce(&Clustering, &mut [T]) -> Result<TraceCounters, TraceError>,
) -> Result<usize, TraceError> {
    let t = Instant::now();
    let clustering = order_rays(sc, camera_rays, rays, ids, stats);
    stats.cluster_s += t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mut sorted = vec![T::default(); clustering.order.len()];
    let counters = trace(&clustering, &mut sorted)?;
    for (&id, r) in clustering.order.iter().zip(&sorted) {
        out[id as usize] = *r;
    }
    stats.traverse_s += t.elapsed().as_secs_f64();
    stats.add_trace(&counters, &clustering.clusters);
    if let Some(split) = sc.backend.take_split() {
        stats.remote.get_or_insert_default().add(&split);
    }
    // Bytes of the order, the sort pairs and the sorted results, per ray.
    Ok(clustering.order.capacity() * 4
        + clustering.order.len() * (12 + 16)
        + sorted.capacity() * size_of::<T>())
}

/// Renders the paths numbered `range`; returns (pixel, radiance, alpha)
/// in path order.
pub fn render_pass(
    ctx: &ShadingContext,
    settings: &RenderSettings,
    backend: &dyn TraceBackend,
    facts: SceneFacts,
    range: Range<u64>,
    pass: Pass,
    stats: &mut RenderStats,
) -> Result<Vec<PathSample>, TraceError> {
    let sc = StageContext {
        settings,
        backend,
        bounds: facts.bounds,
        bvh_bytes: facts.bvh_bytes,
    };
    // Clusters are traced as the settings say; unclustered chunks always ray by ray.
    let traversal = match settings.mode {
        Mode::Clustered => settings.traversal,
        _ => Traversal::PerRay,
    };
    let n = (range.end - range.start) as usize;

    // generate
    let t = Instant::now();
    let (mut states, mut rays): (Vec<PathState>, Vec<Ray>) =
        range.into_par_iter().map(|p| ctx.numbered_path(p)).unzip();
    stats.depth(0).generate_s += t.elapsed().as_secs_f64();

    let mut active: Vec<u32> = (0..n as u32).collect();
    let mut alive = vec![true; n];
    let mut hits = vec![Hit::MISS; n];
    let mut shadow_rays = vec![
        rays.first().copied().unwrap_or(Ray {
            origin: Vec3::ZERO,
            dir: Vec3::X,
            t_max: 0.0
        });
        n
    ];
    let mut shadow_value = vec![Vec3::ZERO; n];
    let mut has_shadow = vec![false; n];
    let mut occluded = vec![false; n];
    let mut depth = 0u32;
    let mut peak_stage_bytes = 0usize;
    while !active.is_empty() {
        let d = stats.depth(depth);
        // order + traverse
        let stage_bytes = trace_stage(
            &sc,
            depth == 0,
            &rays,
            &active,
            &mut hits,
            &mut d.closest,
            |c, out| backend.trace_closest(traversal, &rays, &c.order, &c.clusters, out),
        )?;
        peak_stage_bytes = peak_stage_bytes.max(stage_bytes);

        // shade: every live path, in parallel, each touching only its own entries
        let t = Instant::now();
        states
            .par_iter_mut()
            .zip(rays.par_iter_mut())
            .zip(alive.par_iter_mut())
            .zip(hits.par_iter())
            .zip(
                shadow_rays
                    .par_iter_mut()
                    .zip(shadow_value.par_iter_mut())
                    .zip(has_shadow.par_iter_mut()),
            )
            .for_each(|((((state, ray), alive), hit), ((sray, svalue), shas))| {
                *shas = false;
                if !*alive {
                    return;
                }
                let result = ctx.shade(state, ray, hit);
                if let Some((r, v)) = result.shadow {
                    (*sray, *svalue, *shas) = (r, v, true);
                }
                match result.next {
                    Some(next) => *ray = next,
                    None => *alive = false,
                }
            });
        d.shade_s += t.elapsed().as_secs_f64();

        // shadow: order, trace, resolve
        let shadow_ids: Vec<u32> = (0..n as u32).filter(|&i| has_shadow[i as usize]).collect();
        if !shadow_ids.is_empty() {
            let stage_bytes = trace_stage(
                &sc,
                false,
                &shadow_rays,
                &shadow_ids,
                &mut occluded,
                &mut d.shadow,
                |c, out| {
                    backend.trace_occluded(traversal, &shadow_rays, &c.order, &c.clusters, out)
                },
            )?;
            peak_stage_bytes = peak_stage_bytes.max(stage_bytes);
            for &id in &shadow_ids {
                if !occluded[id as usize] {
                    states[id as usize].radiance += shadow_value[id as usize];
                }
            }
        }

        // end: the paths that continue form the next depth
        pass.observer.depth_done(&DepthDone {
            pass: pass.index,
            depth,
            rays: active.len() as u64,
            shadow_rays: shadow_ids.len() as u64,
            paths: n as u64,
            max_depth: settings.max_depth,
        });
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
        + n * 4
        + peak_stage_bytes;
    for s in &states {
        stats.totals.work.add(&s.work);
    }
    let per_path = pass_bytes as f64 / n.max(1) as f64;
    stats.totals.bytes_per_path_in_flight = stats.totals.bytes_per_path_in_flight.max(per_path);
    Ok(states.iter().map(PathSample::of).collect())
}
