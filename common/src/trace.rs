//! The trace boundary: a batch of rays in, one result per ray out. Rays are traced in the
//! order of `order` (ray ids, grouped into clusters that are ranges of `order`); results are
//! returned in that order and matched back to rays by id by the caller.
//!
//! [`TraceBackend`] is implemented by the coordinator's in-process thread pool and by the
//! remote farm backend; [`trace_cluster_closest`] and [`trace_cluster_occluded`] are the
//! per-cluster routines that every implementation runs, so results are the same bits.

use crate::bvh::{Bvh, INTERLEAVE, StreamScratch, TraceCounters};
use crate::ray::{Hit, Ray};

/// A cluster: a range of the order array, traced together as one task.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Cluster {
    /// First position in the order array.
    pub start: u32,
    /// Number of rays.
    pub len: u32,
}

/// Why a backend could not trace a batch (a farm with no workers left, say). The in-process
/// backend never fails.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct TraceError(pub String);

/// Where a remote backend's time went in trace calls (in-process backends have none).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct RemoteSplit {
    /// Seconds packing rays into task messages (sending itself is asynchronous: in `wait_s`).
    pub send_s: f64,
    /// Seconds the workers spent tracing, summed over tasks (thread-seconds).
    pub worker_trace_s: f64,
    /// Seconds checking and decoding results.
    pub receive_s: f64,
    /// Seconds the caller waited for the whole batch (transfer, queueing and tracing).
    pub wait_s: f64,
}

impl RemoteSplit {
    /// Adds another split.
    pub fn add(&mut self, o: &RemoteSplit) {
        self.send_s += o.send_s;
        self.worker_trace_s += o.worker_trace_s;
        self.receive_s += o.receive_s;
        self.wait_s += o.wait_s;
    }
}

/// One set of rays of a batch: `rays[order[k]]` is traced into `out[k]`, cluster by cluster.
pub struct TraceSet<'a, T> {
    /// How its clusters are traversed.
    pub traversal: Traversal,
    /// The rays, indexed by ray id.
    pub rays: &'a [Ray],
    /// Ray ids in trace order.
    pub order: &'a [u32],
    /// The clusters: ranges of `order` that tile it.
    pub clusters: &'a [Cluster],
    /// One result per entry of `order`.
    pub out: &'a mut [T],
}

impl<T> TraceSet<'_, T> {
    /// Whether the set has no rays.
    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }
}

/// What one set of a batch cost.
#[derive(Clone, Copy, Debug, Default)]
pub struct SetCost {
    /// Traversal counters of its rays.
    pub counters: TraceCounters,
    /// Seconds spent on it. Where the two sets of a batch are traced together (a farm
    /// batch), the batch's time is split between them by their workers' trace seconds.
    pub seconds: f64,
}

/// Something that traces batches of rays against the scene.
pub trait TraceBackend: Send + Sync {
    /// A short name for statistics.
    fn name(&self) -> String;

    /// Traces one batch: closest hits of the `closest` set and occlusion (true if anything
    /// blocks the ray) of the `occluded` set; either may be empty. The two sets are
    /// independent, so a backend may trace them together: a farm makes them one batch, so
    /// one barrier, instead of two. Returns the cost of each set.
    fn trace_batch(
        &self,
        closest: TraceSet<'_, Hit>,
        occluded: TraceSet<'_, bool>,
    ) -> Result<(SetCost, SetCost), TraceError>;

    /// The time split of the trace calls since the last call of this (remote backends).
    fn take_split(&self) -> Option<RemoteSplit> {
        None
    }
}

/// How the rays of one cluster are traversed; both give the same bits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Traversal {
    /// Each ray from the root on its own (several descending at once, one node each in
    /// turn, so that their cache misses overlap; they share nothing).
    PerRay,
    /// The cluster's rays as one stream: each node fetched once per cluster.
    Stream,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<StreamScratch> = std::cell::RefCell::new(StreamScratch::default());
}

/// Traces the rays `ids` of one cluster for their closest hits into `out` (same length).
pub fn trace_cluster_closest(
    bvh: &Bvh,
    traversal: Traversal,
    rays: &[Ray],
    ids: &[u32],
    out: &mut [Hit],
    counters: &mut TraceCounters,
) {
    match traversal {
        Traversal::PerRay => bvh.closest_interleaved(rays, ids, out, counters, INTERLEAVE),
        Traversal::Stream => {
            SCRATCH.with_borrow_mut(|s| bvh.closest_stream(rays, ids, out, counters, s))
        }
    }
}

/// Traces the rays `ids` of one cluster for occlusion into `out` (same length).
pub fn trace_cluster_occluded(
    bvh: &Bvh,
    traversal: Traversal,
    rays: &[Ray],
    ids: &[u32],
    out: &mut [bool],
    counters: &mut TraceCounters,
) {
    match traversal {
        Traversal::PerRay => bvh.occluded_interleaved(rays, ids, out, counters, INTERLEAVE),
        Traversal::Stream => {
            SCRATCH.with_borrow_mut(|s| bvh.occluded_stream(rays, ids, out, counters, s))
        }
    }
}
