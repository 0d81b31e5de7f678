//! The clustrace worker: the tracing core (decode a task's packed rays, trace its clusters
//! with the shared per-cluster routines of `clustrace_common::trace`, encode the results),
//! the scene cache, and the gRPC client loop that pulls tasks from a coordinator (the `client`
//! feature, on by default).

#[cfg(feature = "client")]
pub mod client;
pub mod scene_cache;

use std::sync::atomic::{AtomicBool, Ordering};

use clustrace_common::bvh::{Bvh, TraceCounters};
use clustrace_common::ray::Hit;
use clustrace_common::trace::{Traversal, trace_cluster_closest, trace_cluster_occluded};
use clustrace_common::wire::{self, WireError};

/// What a task asks for each ray.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RayKind {
    /// The closest hit (a packed hit per ray).
    Closest,
    /// Whether anything blocks the ray (one byte per ray, 1 = blocked).
    Occlusion,
}

/// Traces one task's packed rays, cluster by cluster (`cluster_sizes` sum to the ray count;
/// empty means one cluster); returns the packed results and the work counters.
pub fn trace_packed(
    bvh: &Bvh,
    kind: RayKind,
    traversal: Traversal,
    rays: &[u8],
    cluster_sizes: &[u32],
) -> Result<(Vec<u8>, TraceCounters), WireError> {
    let never = AtomicBool::new(false);
    trace_packed_unless(bvh, kind, traversal, rays, cluster_sizes, &never)
        .map(|done| done.expect("never cancelled"))
}

/// As [`trace_packed`], but gives up (`Ok(None)`) once `cancelled` is set, checked before
/// each cluster: a cancelled task stops within one cluster's work.
pub fn trace_packed_unless(
    bvh: &Bvh,
    kind: RayKind,
    traversal: Traversal,
    rays: &[u8],
    cluster_sizes: &[u32],
    cancelled: &AtomicBool,
) -> Result<Option<(Vec<u8>, TraceCounters)>, WireError> {
    let rays = wire::decode_rays(rays)?;
    let whole = [rays.len() as u32];
    let sizes = if cluster_sizes.is_empty() {
        &whole[..]
    } else {
        cluster_sizes
    };
    let total: u64 = sizes.iter().map(|&s| u64::from(s)).sum();
    if total != rays.len() as u64 {
        return Err(WireError::Count {
            what: "rays in the task's clusters",
            got: rays.len(),
            want: usize::try_from(total).unwrap_or(usize::MAX),
        });
    }
    IDS.with_borrow_mut(|ids| {
        if ids.len() < rays.len() {
            ids.extend(ids.len() as u32..rays.len() as u32);
        }
        trace_decoded(
            bvh,
            kind,
            traversal,
            &rays,
            sizes,
            &ids[..rays.len()],
            cancelled,
        )
    })
}

thread_local! {
    /// 0, 1, 2, ...: the ray ids of a task, kept between tasks.
    static IDS: std::cell::RefCell<Vec<u32>> = const { std::cell::RefCell::new(Vec::new()) };
}

fn trace_decoded(
    bvh: &Bvh,
    kind: RayKind,
    traversal: Traversal,
    rays: &[clustrace_common::ray::Ray],
    sizes: &[u32],
    ids: &[u32],
    cancelled: &AtomicBool,
) -> Result<Option<(Vec<u8>, TraceCounters)>, WireError> {
    let mut counters = TraceCounters::default();
    let mut at = 0usize;
    let stop = || cancelled.load(Ordering::Relaxed);
    let bytes = match kind {
        RayKind::Closest => {
            let mut hits = vec![Hit::MISS; rays.len()];
            for &len in sizes {
                if stop() {
                    return Ok(None);
                }
                let r = at..at + len as usize;
                trace_cluster_closest(
                    bvh,
                    traversal,
                    rays,
                    &ids[r.clone()],
                    &mut hits[r],
                    &mut counters,
                );
                at += len as usize;
            }
            wire::encode_hits(&hits)
        }
        RayKind::Occlusion => {
            let mut blocked = vec![false; rays.len()];
            for &len in sizes {
                if stop() {
                    return Ok(None);
                }
                let r = at..at + len as usize;
                trace_cluster_occluded(
                    bvh,
                    traversal,
                    rays,
                    &ids[r.clone()],
                    &mut blocked[r],
                    &mut counters,
                );
                at += len as usize;
            }
            blocked.into_iter().map(u8::from).collect()
        }
    };
    Ok(Some((bytes, counters)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use clustrace_common::procedural::cornell_box;
    use clustrace_common::ray::Ray;
    use glam::Vec3;

    #[test]
    fn packed_tracing_matches_direct_tracing_bit_for_bit() {
        let scene = cornell_box().to_scene();
        let bvh = Bvh::build(&scene.positions);
        let rays: Vec<Ray> = (0..500)
            .map(|i| {
                let k = clustrace_common::rng::PathKey::new(1, i, 0);
                let d = Vec3::new(
                    k.uniform(0, 0) - 0.5,
                    k.uniform(0, 1) - 0.5,
                    k.uniform(0, 2) - 0.5,
                )
                .normalize();
                Ray {
                    origin: Vec3::new(0.0, 1.0, 0.0),
                    dir: d,
                    t_max: if i % 2 == 0 { f32::INFINITY } else { 0.5 },
                }
            })
            .collect();
        let packed = wire::encode_rays(&rays);
        let (bytes, counters) = trace_packed(
            &bvh,
            RayKind::Closest,
            Traversal::Stream,
            &packed,
            &[100, 400],
        )
        .expect("trace");
        assert_eq!(counters.rays, 500);
        let hits = wire::decode_hits(&bytes).expect("hits");
        let mut c = TraceCounters::default();
        for (r, h) in rays.iter().zip(&hits) {
            assert_eq!(*h, bvh.closest(r, &mut c));
        }
        let (blocked, _) =
            trace_packed(&bvh, RayKind::Occlusion, Traversal::PerRay, &packed, &[]).expect("trace");
        for (r, b) in rays.iter().zip(&blocked) {
            assert_eq!(*b == 1, bvh.occluded(r, &mut c));
        }
        assert!(trace_packed(&bvh, RayKind::Closest, Traversal::PerRay, &[1, 2, 3], &[]).is_err());
        assert!(
            trace_packed(
                &bvh,
                RayKind::Closest,
                Traversal::PerRay,
                &packed,
                &[100, 399]
            )
            .is_err(),
            "cluster sizes must cover the rays"
        );
        let cancelled = AtomicBool::new(true);
        let dropped = trace_packed_unless(
            &bvh,
            RayKind::Closest,
            Traversal::Stream,
            &packed,
            &[100, 400],
            &cancelled,
        )
        .expect("valid rays");
        assert!(dropped.is_none(), "a cancelled task is not traced");
    }
}
