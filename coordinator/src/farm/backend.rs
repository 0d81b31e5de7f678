//! The remote trace backend: a batch of clusters becomes tasks of consecutive clusters (a
//! cluster larger than a task is split; tracing is exact per ray, so the cut never changes a
//! hit), the farm runs them, and the results are written back in trace order.

use std::sync::{Arc, Mutex};
use std::time::Instant;

use clustrace_common::ray::{Hit, Ray};
use clustrace_common::trace::{
    Cluster, RemoteSplit, SetCost, TraceBackend, TraceError, TraceSet, Traversal,
};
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
}

/// Cuts one set of a batch into tasks of `size(rays of the set not yet in a task)` rays.
fn task_specs(
    kind: Kind,
    traversal: pb::Traversal,
    rays: &[Ray],
    order: &[u32],
    clusters: &[Cluster],
    size: impl FnMut(usize) -> usize,
) -> Vec<TaskSpec> {
    cut_tasks(clusters, size)
        .into_iter()
        .map(|(start, sizes)| {
            let start = start as usize;
            let len: u32 = sizes.iter().sum();
            let task_rays: Vec<Ray> = order[start..start + len as usize]
                .iter()
                .map(|&id| rays[id as usize])
                .collect();
            TaskSpec {
                kind,
                traversal,
                packed: wire::encode_rays(&task_rays),
                rays: Arc::new(task_rays),
                cluster_sizes: sizes,
            }
        })
        .collect()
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

    /// Both sets as one farm batch: the closest set's tasks first, then the occluded set's,
    /// sized by guided self-scheduling over the whole batch, so the smallest tasks come last.
    fn trace_batch(
        &self,
        closest: TraceSet<'_, Hit>,
        occluded: TraceSet<'_, bool>,
    ) -> Result<(SetCost, SetCost), TraceError> {
        if closest.is_empty() && occluded.is_empty() {
            return Ok((SetCost::default(), SetCost::default()));
        }
        let t = Instant::now();
        let plan = self.farm.task_plan();
        let wire = |t: Traversal| match t {
            Traversal::PerRay => pb::Traversal::PerRay,
            Traversal::Stream => pb::Traversal::Stream,
        };
        let total = closest.order.len() + occluded.order.len();
        let static_size = total.div_ceil(2 * plan.threads).clamp(1, plan.max);
        // Pull: guided over the whole batch. Static: equal tasks, two per thread, so equal
        // shares are equal task counts.
        let size = |remaining: usize| match self.farm.config().schedule {
            Schedule::Pull => plan.next(remaining),
            Schedule::Static => static_size,
        };
        let later = occluded.order.len();
        let mut tasks = task_specs(
            Kind::Closest,
            wire(closest.traversal),
            closest.rays,
            closest.order,
            closest.clusters,
            |r| size(r + later),
        );
        let closest_tasks = tasks.len();
        tasks.extend(task_specs(
            Kind::Occlusion,
            wire(occluded.traversal),
            occluded.rays,
            occluded.order,
            occluded.clusters,
            size,
        ));
        let send_s = t.elapsed().as_secs_f64();
        self.farm.note_encode(send_s, plan);
        let wait = Instant::now();
        let outputs = self.farm.run_batch(tasks)?;
        let mut split = RemoteSplit {
            send_s,
            wait_s: wait.elapsed().as_secs_f64(),
            ..RemoteSplit::default()
        };
        let mut costs = [SetCost::default(), SetCost::default()];
        let mut worker_s = [0.0f64; 2];
        let (mut hits_at, mut occluded_at) = (0, 0);
        for (i, output) in outputs.into_iter().enumerate() {
            let set = usize::from(i >= closest_tasks);
            split.worker_trace_s += output.trace_s;
            split.receive_s += output.check_s;
            worker_s[set] += output.trace_s;
            costs[set].counters.add(&output.counters);
            match (set, output.outcome) {
                (0, Outcome::Closest(h)) => {
                    closest
                        .out
                        .get_mut(hits_at..hits_at + h.len())
                        .ok_or_else(mismatch)?
                        .copy_from_slice(&h);
                    hits_at += h.len();
                }
                (1, Outcome::Occlusion(b)) => {
                    occluded
                        .out
                        .get_mut(occluded_at..occluded_at + b.len())
                        .ok_or_else(mismatch)?
                        .copy_from_slice(&b);
                    occluded_at += b.len();
                }
                _ => return Err(mismatch()),
            }
        }
        if hits_at != closest.out.len() || occluded_at != occluded.out.len() {
            return Err(mismatch());
        }
        // The batch's time, split by the workers' trace seconds (by rays if none).
        let seconds = t.elapsed().as_secs_f64();
        let share = if worker_s[0] + worker_s[1] > 0.0 {
            worker_s[0] / (worker_s[0] + worker_s[1])
        } else {
            closest.order.len() as f64 / total as f64
        };
        costs[0].seconds = seconds * share;
        costs[1].seconds = seconds * (1.0 - share);
        self.split
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .add(&split);
        Ok((costs[0], costs[1]))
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
