//! The in-process trace backend: clusters are traced in parallel on the current rayon pool,
//! each by the shared per-cluster routine of `clustrace_common::trace`.

use std::sync::Arc;
use std::time::Instant;

use rayon::prelude::*;

use clustrace_common::bvh::{Bvh, TraceCounters};
use clustrace_common::ray::Hit;
use clustrace_common::trace::{
    Cluster, SetCost, TraceBackend, TraceError, TraceSet, trace_cluster_closest,
    trace_cluster_occluded,
};

/// Traces on this process's threads.
pub struct LocalBackend {
    bvh: Arc<Bvh>,
}

impl LocalBackend {
    /// A backend over `bvh`.
    pub fn new(bvh: Arc<Bvh>) -> LocalBackend {
        LocalBackend { bvh }
    }
}

/// Splits `out` into one mutable slice per cluster (clusters tile `out` in order).
fn split_by_clusters<'a, T>(mut out: &'a mut [T], clusters: &[Cluster]) -> Vec<&'a mut [T]> {
    let mut parts = Vec::with_capacity(clusters.len());
    for c in clusters {
        let (head, tail) = out.split_at_mut(c.len as usize);
        parts.push(head);
        out = tail;
    }
    parts
}

fn run<T: Send>(
    order: &[u32],
    clusters: &[Cluster],
    out: &mut [T],
    trace: impl Fn(&[u32], &mut [T], &mut TraceCounters) + Sync,
) -> TraceCounters {
    debug_assert_eq!(
        clusters.iter().map(|c| c.len as usize).sum::<usize>(),
        out.len()
    );
    split_by_clusters(out, clusters)
        .into_par_iter()
        .zip(clusters.par_iter())
        .map(|(slot, c)| {
            let mut counters = TraceCounters::default();
            trace(
                &order[c.start as usize..(c.start + c.len) as usize],
                slot,
                &mut counters,
            );
            counters
        })
        .reduce(TraceCounters::default, |mut a, b| {
            a.add(&b);
            a
        })
}

impl TraceBackend for LocalBackend {
    fn name(&self) -> String {
        format!("local({} threads)", rayon::current_num_threads())
    }

    /// The closest set, then the occluded set, each timed on its own.
    fn trace_batch(
        &self,
        closest: TraceSet<'_, Hit>,
        occluded: TraceSet<'_, bool>,
    ) -> Result<(SetCost, SetCost), TraceError> {
        let t = Instant::now();
        let counters = run(
            closest.order,
            closest.clusters,
            closest.out,
            |ids, slot, c| {
                trace_cluster_closest(&self.bvh, closest.traversal, closest.rays, ids, slot, c)
            },
        );
        let closest_cost = SetCost {
            counters,
            seconds: t.elapsed().as_secs_f64(),
        };
        let t = Instant::now();
        let counters = run(
            occluded.order,
            occluded.clusters,
            occluded.out,
            |ids, slot, c| {
                trace_cluster_occluded(&self.bvh, occluded.traversal, occluded.rays, ids, slot, c)
            },
        );
        let occluded_cost = SetCost {
            counters,
            seconds: t.elapsed().as_secs_f64(),
        };
        Ok((closest_cost, occluded_cost))
    }
}
