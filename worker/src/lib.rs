//! The clustrace worker's tracing core: decode a task's packed rays, trace them against the
//! scene's BVH with the shared per-cluster routines of `clustrace_common::trace`, encode the
//! results. The gRPC client loop around it (hello, credits, scene cache, leases) is the farm
//! issue's work; this crate holds what does not depend on the network.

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

/// Traces one task's packed rays; returns the packed results and the work counters.
pub fn trace_packed(
    bvh: &Bvh,
    kind: RayKind,
    rays: &[u8],
) -> Result<(Vec<u8>, TraceCounters), WireError> {
    let rays = wire::decode_rays(rays)?;
    let ids: Vec<u32> = (0..rays.len() as u32).collect();
    let mut counters = TraceCounters::default();
    let bytes = match kind {
        RayKind::Closest => {
            let mut hits = vec![Hit::MISS; rays.len()];
            trace_cluster_closest(
                bvh,
                Traversal::Stream,
                &rays,
                &ids,
                &mut hits,
                &mut counters,
            );
            wire::encode_hits(&hits)
        }
        RayKind::Occlusion => {
            let mut blocked = vec![false; rays.len()];
            trace_cluster_occluded(
                bvh,
                Traversal::Stream,
                &rays,
                &ids,
                &mut blocked,
                &mut counters,
            );
            blocked.into_iter().map(u8::from).collect()
        }
    };
    Ok((bytes, counters))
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
        let (bytes, counters) =
            trace_packed(&bvh, RayKind::Closest, &wire::encode_rays(&rays)).expect("trace");
        assert_eq!(counters.rays, 500);
        let hits = wire::decode_hits(&bytes).expect("hits");
        let mut c = TraceCounters::default();
        for (r, h) in rays.iter().zip(&hits) {
            assert_eq!(*h, bvh.closest(r, &mut c));
        }
        let (blocked, _) =
            trace_packed(&bvh, RayKind::Occlusion, &wire::encode_rays(&rays)).expect("trace");
        for (r, b) in rays.iter().zip(&blocked) {
            assert_eq!(*b == 1, bvh.occluded(r, &mut c));
        }
        assert!(trace_packed(&bvh, RayKind::Closest, &[1, 2, 3]).is_err());
    }
}
