//! The remote trace backend: a batch of clusters becomes tasks of consecutive clusters (a
//! cluster larger than a task is split; tracing is exact per ray, so the cut never changes a
//! hit), the farm runs them, and the results are written back in trace order.

use std::sync::{Arc, Mutex};
use std::time::Instant;

use clustrace_common::bvh::TraceCounters;
use clustrace_common::ray::{Hit, Ray};
use clustrace_common::trace::{Cluster, RemoteSplit, TraceBackend, TraceError, Traversal};
use clustrace_common::wire;
use clustrace_proto as pb;

use super::{Farm, Kind, Outcome, Schedule, TaskSpec};

/// Traces on the farm's workers.
pub struct RemoteBackend {
    farm: Arc<Farm>,
    split: Mutex<RemoteSplit>,
}

impl RemoteBackend {
    /// A backend over `farm`.
    pub fn new(farm: Arc<Farm>) -> RemoteBackend {
        RemoteBackend {
            farm,
            split: Mutex::new(RemoteSplit::default()),
        }
    }

    fn run(
        &self,
        kind: Kind,
        traversal: Traversal,
        rays: &[Ray],
        order: &[u32],
        clusters: &[Cluster],
        mut write: impl FnMut(usize, Outcome) -> Result<(), TraceError>,
    ) -> Result<TraceCounters, TraceError> {
        let t = Instant::now();
        let plan = self.farm.task_plan();
        let traversal = match traversal {
            Traversal::PerRay => pb::Traversal::PerRay,
            Traversal::Stream => pb::Traversal::Stream,
        };
        let tasks: Vec<TaskSpec> =
            cut_tasks(clusters, |remaining| match self.farm.config().schedule {
                Schedule::Pull => plan.next(remaining),
                // Equal tasks, two per thread, so equal shares are equal task counts.
                Schedule::Static => order.len().div_ceil(2 * plan.threads).clamp(1, plan.max),
            })
            .into_iter()
            .map(|sizes| {
                let start = sizes.0 as usize;
                let len: u32 = sizes.1.iter().sum();
                let task_rays: Vec<Ray> = order[start..start + len as usize]
                    .iter()
                    .map(|&id| rays[id as usize])
                    .collect();
                TaskSpec {
                    kind,
                    traversal,
                    packed: wire::encode_rays(&task_rays),
                    rays: Arc::new(task_rays),
                    cluster_sizes: sizes.1,
                }
            })
            .collect();
        let send_s = t.elapsed().as_secs_f64();
        self.farm.note_encode(send_s, plan);
        let t = Instant::now();
        let outputs = self.farm.run_batch(tasks)?;
        let mut split = RemoteSplit {
            send_s,
            wait_s: t.elapsed().as_secs_f64(),
            ..RemoteSplit::default()
        };
        let mut counters = TraceCounters::default();
        let mut at = 0;
        for output in outputs {
            split.worker_trace_s += output.trace_s;
            split.receive_s += output.check_s;
            let len = match &output.outcome {
                Outcome::Closest(h) => h.len(),
                Outcome::Occlusion(b) => b.len(),
            };
            write(at, output.outcome)?;
            at += len;
            counters.add(&output.counters);
        }
        self.split
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .add(&split);
        Ok(counters)
    }
}

/// Groups consecutive clusters into tasks, splitting clusters where a task is full; a task
/// holds `size(rays not yet in a task)` rays. Returns each task's first position in the
/// order and its cluster sizes.
pub fn cut_tasks(
    clusters: &[Cluster],
    mut size: impl FnMut(usize) -> usize,
) -> Vec<(u32, Vec<u32>)> {
    let mut remaining: usize = clusters.iter().map(|c| c.len as usize).sum();
    let mut cap = size(remaining).max(1) as u32;
    let mut tasks = Vec::new();
    let (mut first, mut sizes, mut total) = (0u32, Vec::new(), 0u32);
    for c in clusters {
        let (mut start, mut left) = (c.start, c.len);
        while left > 0 {
            if total == 0 {
                first = start;
            }
            let take = left.min(cap - total);
            sizes.push(take);
            total += take;
            start += take;
            left -= take;
            if total == cap {
                tasks.push((first, std::mem::take(&mut sizes)));
                remaining -= total as usize;
                total = 0;
                cap = size(remaining).max(1) as u32;
            }
        }
    }
    if total > 0 {
        tasks.push((first, sizes));
    }
    tasks
}

fn mismatch() -> TraceError {
    TraceError("a result of the wrong kind or length reached the batch".into())
}

impl TraceBackend for RemoteBackend {
    fn name(&self) -> String {
        "farm".into()
    }

    fn take_split(&self) -> Option<RemoteSplit> {
        Some(std::mem::take(
            &mut *self.split.lock().unwrap_or_else(|p| p.into_inner()),
        ))
    }

    fn trace_closest(
        &self,
        traversal: Traversal,
        rays: &[Ray],
        order: &[u32],
        clusters: &[Cluster],
        out: &mut [Hit],
    ) -> Result<TraceCounters, TraceError> {
        self.run(
            Kind::Closest,
            traversal,
            rays,
            order,
            clusters,
            |at, o| match o {
                Outcome::Closest(h) => {
                    out.get_mut(at..at + h.len())
                        .ok_or_else(mismatch)?
                        .copy_from_slice(&h);
                    Ok(())
                }
                Outcome::Occlusion(_) => Err(mismatch()),
            },
        )
    }

    fn trace_occluded(
        &self,
        traversal: Traversal,
        rays: &[Ray],
        order: &[u32],
        clusters: &[Cluster],
        out: &mut [bool],
    ) -> Result<TraceCounters, TraceError> {
        self.run(
            Kind::Occlusion,
            traversal,
            rays,
            order,
            clusters,
            |at, o| match o {
                Outcome::Occlusion(b) => {
                    out.get_mut(at..at + b.len())
                        .ok_or_else(mismatch)?
                        .copy_from_slice(&b);
                    Ok(())
                }
                Outcome::Closest(_) => Err(mismatch()),
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tasks_tile_the_clusters_in_order_and_respect_the_cap() {
        let clusters = [
            Cluster { start: 0, len: 3 },
            Cluster { start: 3, len: 10 },
            Cluster { start: 13, len: 1 },
        ];
        let tasks = cut_tasks(&clusters, |_| 4);
        assert_eq!(
            tasks,
            vec![
                (0, vec![3, 1]),
                (4, vec![4]),
                (8, vec![4]),
                (12, vec![1, 1])
            ]
        );
        assert_eq!(cut_tasks(&clusters, |_| 100), vec![(0, vec![3, 10, 1])]);
        assert!(cut_tasks(&[], |_| 4).is_empty());
        // Guided: half the rest, at least 2.
        let guided = cut_tasks(&clusters, |rest| (rest / 2).max(2));
        let lens: Vec<u32> = guided.iter().map(|t| t.1.iter().sum()).collect();
        assert_eq!(lens, vec![7, 3, 2, 2]);
        let plan = crate::farm::TaskPlan {
            max: 1000,
            min: 100,
            threads: 2,
        };
        assert_eq!(plan.next(1_000_000), 1000);
        assert_eq!(plan.next(2000), 500);
        assert_eq!(plan.next(10), 100);
    }
}
