//! The farm, coordinator side (DESIGN.md, "The farm"): workers connect to the coordinator's
//! gRPC server ([`service`]), pull tasks with credits, and return results that are checked
//! before they are accepted. [`Farm`] is the scheduler: the current batch of tasks, the
//! leases in flight, the workers and their counters, all behind one mutex whose critical
//! sections never block. The render thread hands it one batch at a time through
//! [`backend::RemoteBackend`] and waits; the server's tasks feed it worker messages.
//!
//! Rules (invariant 3, no lost work): every dispatch is a new lease; a lease that expires or
//! whose worker disconnects puts the task back at the front of the queue; a result whose
//! lease is not active (late or duplicate) is dropped; a result that fails its checks is
//! rejected and the task re-queued; a worker that fails `max_failures` tasks of the job is
//! blocklisted. Each result returns the credit its task took.

pub mod backend;
pub mod job;
pub mod local;
pub mod service;

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde::Serialize;
use tokio::sync::mpsc::UnboundedSender;

use clustrace_common::bvh::{Bvh, TraceCounters};
use clustrace_common::ray::{Hit, Ray};
use clustrace_common::trace::TraceError;
use clustrace_common::wire;
use clustrace_proto as pb;
use pb::coordinator_message::Msg as Out;

/// How the farm schedules and checks work.
#[derive(Clone, Debug)]
pub struct FarmConfig {
    /// Shared token every call must carry; `None` accepts any caller.
    pub token: Option<String>,
    /// A task not answered within this time is re-queued.
    pub lease_timeout: Duration,
    /// With work queued and no worker able to take it for this long, the render fails.
    pub worker_timeout: Duration,
    /// Largest gRPC message sent or accepted; tasks are cut to fit.
    pub max_message_bytes: usize,
    /// Most rays in one task.
    pub max_task_rays: usize,
    /// Seconds one task should take on one worker thread.
    pub target_task_s: f64,
    /// Failed tasks (rejected, failed or expired) after which a worker is blocklisted.
    pub max_failures: u32,
    /// Rays of each result re-traced on the coordinator and compared bit for bit.
    pub spot_checks: usize,
    /// How tasks are given to workers.
    pub schedule: Schedule,
    /// Pull schedule: straggler backups (a second lease on a task its holder will finish
    /// late; see `dispatch_backups`).
    pub backups: bool,
    /// Most workers connected at once; more are refused (`resource exhausted`).
    pub max_workers: usize,
    /// A work stream that sends no hello within this time is closed.
    pub hello_timeout: Duration,
    /// A connection that sends no byte within this time is closed (before any HTTP/2 or TLS
    /// handshake: a client that connects and stalls holds a socket for this long at most).
    pub handshake_timeout: Duration,
    /// Most concurrent HTTP/2 streams on one connection (a worker needs two).
    pub max_streams_per_connection: u32,
    /// Calls with a wrong or missing token one address may make per `auth_window`; beyond,
    /// every call from it is refused until the window ends.
    pub max_failed_auth: u32,
    /// The window of `max_failed_auth`.
    pub auth_window: Duration,
}

/// Why a worker was not registered.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Refusal {
    /// Its name is blocklisted for this job.
    Blocklisted,
    /// `max_workers` workers are connected.
    Full(usize),
}

/// How tasks are given to workers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Schedule {
    /// Workers pull: each task goes to the next worker with a free credit, so faster
    /// workers take more (the load balancing).
    #[default]
    Pull,
    /// The baseline to beat: at the start of each batch its tasks are split between the
    /// ready workers in equal shares of rays, whatever their speed (a task whose worker
    /// leaves goes to any other).
    Static,
}

impl Default for FarmConfig {
    fn default() -> Self {
        FarmConfig {
            token: None,
            lease_timeout: Duration::from_secs(30),
            worker_timeout: Duration::from_secs(120),
            max_message_bytes: pb::DEFAULT_MAX_MESSAGE_BYTES,
            max_task_rays: 1 << 16,
            target_task_s: 0.03,
            max_failures: 3,
            spot_checks: 2,
            schedule: Schedule::Pull,
            backups: true,
            max_workers: 256,
            hello_timeout: Duration::from_secs(10),
            handshake_timeout: Duration::from_secs(10),
            max_streams_per_connection: 8,
            max_failed_auth: 20,
            auth_window: Duration::from_secs(60),
        }
    }
}

/// The job's scene as the farm ships it: the encoded geometry and its BLAKE3 hash.
pub struct SceneBlob {
    /// BLAKE3 of `bytes`.
    pub hash: [u8; 32],
    /// [`wire::encode_geometry`] of the triangles.
    pub bytes: Vec<u8>,
    /// Triangle count, the bound of valid primitive ids.
    pub triangles: usize,
}

impl SceneBlob {
    /// The blob of `tris`.
    pub fn new(tris: &[[glam::Vec3; 3]]) -> SceneBlob {
        let bytes = wire::encode_geometry(tris);
        SceneBlob {
            hash: *blake3::hash(&bytes).as_bytes(),
            bytes,
            triangles: tris.len(),
        }
    }
}

pub use clustrace_common::wire::hex;

/// What a task asks for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// Closest hits.
    Closest,
    /// Occlusion.
    Occlusion,
}

/// One task of a batch: consecutive clusters of the trace order.
pub struct TaskSpec {
    /// What is asked.
    pub kind: Kind,
    /// Traversal the worker uses.
    pub traversal: pb::Traversal,
    /// The rays, in trace order (kept to check results).
    pub rays: Arc<Vec<Ray>>,
    /// The rays encoded.
    pub packed: Vec<u8>,
    /// Sizes of the clusters, summing to the ray count.
    pub cluster_sizes: Vec<u32>,
}

/// An accepted result.
#[derive(Debug)]
pub enum Outcome {
    /// One hit per ray.
    Closest(Vec<Hit>),
    /// One flag per ray.
    Occlusion(Vec<bool>),
}

/// An accepted result and the worker's counters.
pub struct TaskOutput {
    /// The results, in the task's ray order.
    pub outcome: Outcome,
    /// Work the worker did.
    pub counters: TraceCounters,
    /// Seconds the worker spent tracing it.
    pub trace_s: f64,
    /// Seconds the coordinator spent checking it.
    pub check_s: f64,
}

/// Task sizes for one batch (see [`Farm::task_plan`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TaskPlan {
    /// Largest task, in rays.
    pub max: usize,
    /// Smallest task (but the batch's last), in rays.
    pub min: usize,
    /// Tracing threads of the eligible workers.
    pub threads: usize,
}

impl TaskPlan {
    /// Size of the next task when `remaining` rays of the batch are not yet in a task.
    pub fn next(&self, remaining: usize) -> usize {
        (remaining / (2 * self.threads)).clamp(self.min, self.max)
    }
}

/// Per-worker counters (in `--stats-json` under `farm.workers`).
#[derive(Clone, Debug, Default, Serialize)]
pub struct WorkerStats {
    /// The id the coordinator gave.
    pub id: u32,
    /// The name the worker gave.
    pub name: String,
    /// Its address.
    pub peer: String,
    /// Its tracing threads.
    pub threads: u32,
    /// Accepted tasks.
    pub tasks: u64,
    /// Rays of accepted tasks.
    pub rays: u64,
    /// gRPC message bytes sent to it (tasks).
    pub bytes_out: u64,
    /// gRPC message bytes received from it (results).
    pub bytes_in: u64,
    /// Seconds it spent tracing accepted tasks.
    pub busy_s: f64,
    /// Its leases that expired.
    pub lease_expiries: u64,
    /// Its results dropped because another worker's result for the task came first (or its
    /// lease had expired): work it did that a backup made useless.
    pub late_or_duplicate: u64,
    /// Seconds it spent tracing those results, and tracing leases it then dropped on a
    /// cancel: work the backups made useless.
    pub wasted_s: f64,
    /// Its leases it dropped on a cancel (another lease of the task returned first), before
    /// or while tracing them.
    pub cancelled: u64,
    /// Its results that failed the checks.
    pub rejected: u64,
    /// Tasks it reported it could not trace.
    pub failed: u64,
    /// Scene bytes it fetched for the job (0 when cached).
    pub scene_bytes_fetched: u64,
    /// Seconds from the job's start to its ready message.
    pub ready_at_s: f64,
    /// Seconds it held no task while a batch waited: the straggler cost of the per-depth
    /// barrier (the others' last tasks), plus any gap before its first task of a batch.
    pub barrier_idle_s: f64,
    /// Whether it was blocklisted.
    pub blocklisted: bool,
    /// How it left: "connected", "left", "disconnected".
    pub state: String,
}

/// Farm-wide counters (in `--stats-json` under `farm.totals`).
#[derive(Clone, Debug, Default, Serialize)]
pub struct FarmTotals {
    /// Batches run, each ending at a barrier: one per depth of each pass, holding that
    /// depth's rays and the previous depth's shadow rays, plus one for the last depth's
    /// shadow rays.
    pub batches: u64,
    /// Tasks created.
    pub tasks: u64,
    /// Dispatches (tasks plus retries).
    pub dispatches: u64,
    /// Rays of all dispatches (backups and retries included): what the wire carried.
    pub dispatched_rays: u64,
    /// Tasks put back in the queue (expiry, disconnect, rejection, failure, blocklist).
    pub requeued: u64,
    /// Results dropped because their lease was not active.
    pub late_or_duplicate: u64,
    /// Results rejected by the checks.
    pub rejected: u64,
    /// Leases that expired.
    pub lease_expiries: u64,
    /// Rays in accepted results.
    pub rays: u64,
    /// gRPC message bytes of tasks sent (retries included).
    pub bytes_out: u64,
    /// gRPC message bytes of results received.
    pub bytes_in: u64,
    /// Scene bytes streamed to workers.
    pub scene_bytes_sent: u64,
    /// Seconds the coordinator spent packing rays into tasks.
    pub encode_s: f64,
    /// Seconds it spent checking and decoding results.
    pub check_s: f64,
    /// Seconds the render waited for batches, summed over batches (with passes in flight
    /// their waits overlap: see `batch_wall_s`).
    pub wait_s: f64,
    /// Seconds during which at least one batch waited (wall time).
    pub batch_wall_s: f64,
    /// Most batches waiting at once (passes in flight).
    pub max_batches_in_flight: u64,
    /// Backup leases given for straggling tasks (pull schedule).
    pub backups: u64,
    /// Cancels sent for leases made useless (a backup or the original returned first, or
    /// the lease expired).
    pub cancels: u64,
    /// Leases the workers dropped on a cancel; the rest of the cancelled leases came back as
    /// late results.
    pub cancelled: u64,
    /// Largest task in rays chosen for the last batch.
    pub task_rays: u64,
}

/// The farm's part of `--stats-json`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct FarmStats {
    /// Totals.
    pub totals: FarmTotals,
    /// Every worker that connected during the job.
    pub workers: Vec<WorkerStats>,
}

struct Worker {
    /// Since when it has held no lease while a batch waited.
    idle_since: Option<Instant>,
    tx: UnboundedSender<Result<pb::CoordinatorMessage, tonic::Status>>,
    ready: bool,
    leaving: bool,
    credits: u32,
    failures: u32,
    stats: WorkerStats,
}

impl Worker {
    /// Measured rays per busy second of one thread (0 before its first result).
    fn rate(&self) -> f64 {
        if self.stats.busy_s > 0.0 {
            self.stats.rays as f64 / self.stats.busy_s
        } else {
            0.0
        }
    }

    fn eligible(&self) -> bool {
        self.ready && !self.leaving && !self.stats.blocklisted
    }
}

struct Slot {
    /// The batch it belongs to.
    batch: u64,
    spec: TaskSpec,
    attempt: u32,
    output: Option<TaskOutput>,
    /// The worker a static schedule gave it to.
    owner: Option<u32>,
}

struct Lease {
    task: usize,
    worker: u32,
    deadline: Instant,
    sent: Instant,
}

#[derive(Default)]
struct State {
    workers: BTreeMap<u32, Worker>,
    departed: Vec<WorkerStats>,
    next_worker: u32,
    /// The tasks of every batch in flight, by task id (ids count up over the job).
    tasks: HashMap<usize, Slot>,
    next_task: usize,
    pending: VecDeque<usize>,
    /// The batches in flight (several when passes overlap): tasks without a result yet.
    batches: HashMap<u64, usize>,
    next_batch: u64,
    /// Since when at least one batch has been waiting.
    waiting_since: Option<Instant>,
    leases: HashMap<u64, Lease>,
    next_lease: u64,
    totals: FarmTotals,
    /// Rays and seconds of accepted tasks: the per-thread trace rate.
    traced: (u64, f64),
    aborted: Option<String>,
    blocklisted_names: std::collections::HashSet<String>,
}

/// The scheduler shared by the server's tasks and the render thread.
pub struct Farm {
    cfg: FarmConfig,
    scene: SceneBlob,
    bvh: Arc<Bvh>,
    started: Instant,
    state: Mutex<State>,
    changed: Condvar,
}

impl Farm {
    /// A farm for one job on `scene`, whose BVH (`bvh`, the coordinator's own) serves the
    /// spot checks.
    pub fn new(cfg: FarmConfig, scene: SceneBlob, bvh: Arc<Bvh>) -> Farm {
        Farm {
            cfg,
            scene,
            bvh,
            started: Instant::now(),
            state: Mutex::new(State::default()),
            changed: Condvar::new(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &FarmConfig {
        &self.cfg
    }

    /// The job's scene.
    pub fn scene(&self) -> &SceneBlob {
        &self.scene
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock cannot leave the state half-updated in a way later
        // calls rely on (every update is a few field writes), so poisoning is ignored.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Waits for a change (or `ms` milliseconds) with the lock released.
    fn wait<'a>(&'a self, st: MutexGuard<'a, State>, ms: u64) -> MutexGuard<'a, State> {
        self.changed
            .wait_timeout(st, Duration::from_millis(ms))
            .map(|(g, _)| g)
            .unwrap_or_else(|p| p.into_inner().0)
    }

    /// A worker said hello: it gets an id, and tasks once ready; `None` if a worker of
    /// that name was blocklisted in this job (reconnecting does not clear the blocklist).
    pub fn register(
        &self,
        hello: &pb::Hello,
        peer: String,
        tx: UnboundedSender<Result<pb::CoordinatorMessage, tonic::Status>>,
    ) -> Result<u32, Refusal> {
        let mut st = self.lock();
        if st.blocklisted_names.contains(&hello.name) {
            return Err(Refusal::Blocklisted);
        }
        if st.workers.len() >= self.cfg.max_workers {
            tracing::warn!(
                "refused worker {} at {peer}: {} workers connected, the most --max-workers allows",
                hello.name,
                st.workers.len()
            );
            return Err(Refusal::Full(self.cfg.max_workers));
        }
        let id = st.next_worker;
        st.next_worker += 1;
        let stats = WorkerStats {
            id,
            name: hello.name.clone(),
            peer,
            threads: hello.threads,
            state: "connected".into(),
            ..WorkerStats::default()
        };
        tracing::info!(
            "worker {id} ({}, {} threads, {}) connected",
            stats.name,
            stats.threads,
            stats.peer
        );
        st.workers.insert(
            id,
            Worker {
                idle_since: None,
                tx,
                ready: false,
                leaving: false,
                credits: 0,
                failures: 0,
                stats,
            },
        );
        Ok(id)
    }

    /// Scene bytes were streamed to a worker.
    pub fn note_scene_sent(&self, bytes: u64) {
        self.lock().totals.scene_bytes_sent += bytes;
    }

    /// A worker holds the scene and wants tasks.
    pub fn on_ready(&self, id: u32, ready: &pb::Ready) {
        let mut st = self.lock();
        let at = self.started.elapsed().as_secs_f64();
        if let Some(w) = st.workers.get_mut(&id) {
            w.ready = true;
            w.credits = ready.credits.clamp(1, 256);
            w.stats.scene_bytes_fetched = ready.scene_bytes_fetched;
            w.stats.ready_at_s = at;
            tracing::info!(
                "worker {id} ready with {} credits (fetched {} scene bytes, BVH {:.2} s)",
                w.credits,
                ready.scene_bytes_fetched,
                ready.bvh_build_s
            );
        }
        self.dispatch(&mut st);
        self.changed.notify_all();
    }

    /// A worker is stopping: no more tasks for it.
    pub fn on_leaving(&self, id: u32) {
        let mut st = self.lock();
        if let Some(w) = st.workers.get_mut(&id) {
            w.leaving = true;
            tracing::info!("worker {id} is leaving");
        }
        self.changed.notify_all();
    }

    /// A worker's stream ended: its leases go back to the queue.
    pub fn on_disconnect(&self, id: u32, how: &str) {
        let mut st = self.lock();
        let Some(mut w) = st.workers.remove(&id) else {
            return;
        };
        let lost: Vec<u64> = st
            .leases
            .iter()
            .filter(|(_, l)| l.worker == id)
            .map(|(&k, _)| k)
            .collect();
        for lease in &lost {
            if let Some(l) = st.leases.remove(lease) {
                requeue(&mut st, l.task);
            }
        }
        tracing::info!("worker {id} {how}; {} of its tasks re-queued", lost.len());
        w.stats.state = how.into();
        st.departed.push(w.stats);
        self.dispatch(&mut st);
        self.changed.notify_all();
    }

    /// A worker could not trace a task.
    pub fn on_failed(&self, id: u32, failed: &pb::TaskFailed) {
        let mut st = self.lock();
        tracing::warn!(
            "worker {id} failed lease {}: {}",
            failed.lease,
            failed.reason
        );
        if let Some(w) = st.workers.get_mut(&id) {
            w.credits += 1;
            w.stats.failed += 1;
        }
        if st.leases.get(&failed.lease).is_some_and(|l| l.worker == id)
            && let Some(l) = st.leases.remove(&failed.lease)
        {
            requeue(&mut st, l.task);
        }
        self.note_failure(&mut st, id);
        self.dispatch(&mut st);
    }

    /// A worker returned a result: checked outside the lock, then accepted or rejected.
    pub fn on_result(&self, id: u32, result: pb::TaskResult) {
        let bytes_in = prost::Message::encoded_len(&result) as u64;
        let target = {
            let mut st = self.lock();
            st.totals.bytes_in += bytes_in;
            if let Some(w) = st.workers.get_mut(&id) {
                w.stats.bytes_in += bytes_in;
            }
            match st.leases.get(&result.lease) {
                Some(l) if l.worker == id => {
                    let spec = &st.tasks[&l.task].spec;
                    Some((spec.kind, spec.rays.clone()))
                }
                _ => None,
            }
        };
        let checked = target.map(|(kind, rays)| {
            let t = Instant::now();
            let checked = self.check(kind, &rays, &result.hits, result.lease);
            (checked, t.elapsed().as_secs_f64())
        });
        let mut st = self.lock();
        if let Some(w) = st.workers.get_mut(&id) {
            w.credits += 1;
        }
        let lease = match checked {
            Some(_) => st.leases.remove(&result.lease),
            None => None,
        };
        match (lease, checked) {
            (Some(lease), Some((Ok(outcome), check_s))) => {
                let counters = result.counters.map(counters_from).unwrap_or_default();
                let rays = st.tasks[&lease.task].spec.rays.len() as u64;
                st.totals.check_s += check_s;
                st.totals.rays += rays;
                st.traced.0 += rays;
                st.traced.1 += result.trace_s.max(0.0);
                if let Some(w) = st.workers.get_mut(&id) {
                    w.stats.tasks += 1;
                    w.stats.rays += rays;
                    w.stats.busy_s += result.trace_s.max(0.0);
                }
                // A backup lease of the same task (or its original) is now dead: its holder
                // is told to drop it.
                let dead: Vec<(u64, u32)> = st
                    .leases
                    .iter()
                    .filter(|(_, l)| l.task == lease.task)
                    .map(|(&k, l)| (k, l.worker))
                    .collect();
                for (k, holder) in dead {
                    st.leases.remove(&k);
                    cancel(&mut st, k, holder);
                }
                if let Some(slot) = st.tasks.get_mut(&lease.task) {
                    slot.output = Some(TaskOutput {
                        outcome,
                        counters,
                        trace_s: result.trace_s.max(0.0),
                        check_s,
                    });
                    let batch = slot.batch;
                    if let Some(left) = st.batches.get_mut(&batch) {
                        *left -= 1;
                    }
                }
                self.changed.notify_all();
            }
            (Some(lease), Some((Err(why), _))) => {
                tracing::warn!(
                    "worker {id}: result of lease {} rejected: {why}",
                    result.lease
                );
                st.totals.rejected += 1;
                if let Some(w) = st.workers.get_mut(&id) {
                    w.stats.rejected += 1;
                }
                requeue(&mut st, lease.task);
                self.note_failure(&mut st, id);
            }
            _ => {
                st.totals.late_or_duplicate += 1;
                if let Some(w) = st.workers.get_mut(&id) {
                    w.stats.late_or_duplicate += 1;
                    w.stats.wasted_s += result.trace_s.max(0.0);
                }
            }
        }
        self.dispatch(&mut st);
    }

    /// A worker dropped a lease on a cancel: its credit returns. A lease still active (a
    /// worker giving back a task nobody cancelled) goes back to the queue.
    pub fn on_cancelled(&self, id: u32, dropped: &pb::TaskCancelled) {
        let mut st = self.lock();
        if let Some(w) = st.workers.get_mut(&id) {
            w.credits += 1;
            w.stats.cancelled += 1;
            w.stats.wasted_s += dropped.trace_s.max(0.0);
        }
        st.totals.cancelled += 1;
        if st
            .leases
            .get(&dropped.lease)
            .is_some_and(|l| l.worker == id)
            && let Some(l) = st.leases.remove(&dropped.lease)
        {
            requeue(&mut st, l.task);
        }
        self.dispatch(&mut st);
    }

    /// Checks a result against its task's rays: the wire checks, then `spot_checks` rays
    /// re-traced here and compared bit for bit.
    fn check(&self, kind: Kind, rays: &[Ray], bytes: &[u8], lease: u64) -> Result<Outcome, String> {
        let spots: Vec<usize> = if rays.is_empty() {
            Vec::new()
        } else {
            let n = rays.len() as u64;
            (0..self.cfg.spot_checks as u64)
                .map(|k| {
                    (lease
                        .wrapping_mul(0x9e37_79b9_7f4a_7c15)
                        .wrapping_add(k * 7919)
                        % n) as usize
                })
                .collect()
        };
        let mut c = TraceCounters::default();
        match kind {
            Kind::Closest => {
                let hits = wire::decode_hits(bytes).map_err(|e| e.to_string())?;
                wire::check_hits(&hits, rays, self.scene.triangles).map_err(|e| e.to_string())?;
                for i in spots {
                    let want = self.bvh.closest(&rays[i], &mut c);
                    if !same_hit(&want, &hits[i]) {
                        return Err(format!(
                            "spot check of ray {i}: got {:?}, expected {want:?}",
                            hits[i]
                        ));
                    }
                }
                Ok(Outcome::Closest(hits))
            }
            Kind::Occlusion => {
                let blocked =
                    wire::decode_occlusion(bytes, rays.len()).map_err(|e| e.to_string())?;
                for i in spots {
                    if self.bvh.occluded(&rays[i], &mut c) != blocked[i] {
                        return Err(format!("spot check of shadow ray {i} disagrees"));
                    }
                }
                Ok(Outcome::Occlusion(blocked))
            }
        }
    }

    /// Expires the leases past their deadline; called periodically by the server.
    pub fn expire_leases(&self, now: Instant) {
        let mut st = self.lock();
        let expired: Vec<u64> = st
            .leases
            .iter()
            .filter(|(_, l)| l.deadline <= now)
            .map(|(&k, _)| k)
            .collect();
        for lease in expired {
            let Some(l) = st.leases.remove(&lease) else {
                continue;
            };
            tracing::warn!(
                "lease {lease} of worker {} expired after {:?}; task re-queued",
                l.worker,
                self.cfg.lease_timeout
            );
            st.totals.lease_expiries += 1;
            if let Some(w) = st.workers.get_mut(&l.worker) {
                w.stats.lease_expiries += 1;
            }
            // A worker alive but slow stops spending time on a task now queued again.
            cancel(&mut st, lease, l.worker);
            // Static schedule: a worker that lets a lease expire gives up its share of the
            // batch to whoever is free.
            for slot in st.tasks.values_mut().filter(|t| t.owner == Some(l.worker)) {
                slot.owner = None;
            }
            requeue(&mut st, l.task);
            self.note_failure(&mut st, l.worker);
        }
        self.dispatch(&mut st);
    }

    fn note_failure(&self, st: &mut State, id: u32) {
        let Some(w) = st.workers.get_mut(&id) else {
            return;
        };
        w.failures += 1;
        if w.failures < self.cfg.max_failures || w.stats.blocklisted {
            return;
        }
        w.stats.blocklisted = true;
        let name = w.stats.name.clone();
        let reason = format!("blocklisted for this job after {} failed tasks", w.failures);
        tracing::warn!("worker {id} ({name}) {reason}");
        st.blocklisted_names.insert(name);
        let _ = w.tx.send(Ok(pb::CoordinatorMessage {
            msg: Some(Out::Goodbye(pb::Goodbye { reason })),
        }));
        let held: Vec<u64> = st
            .leases
            .iter()
            .filter(|(_, l)| l.worker == id)
            .map(|(&k, _)| k)
            .collect();
        for lease in held {
            if let Some(l) = st.leases.remove(&lease) {
                requeue(st, l.task);
            }
        }
        self.changed.notify_all();
    }

    /// Sends queued tasks to workers with credits, one at a time round the workers; then
    /// brings the workers' idle clocks up to date.
    fn dispatch(&self, st: &mut State) {
        let now = Instant::now();
        self.dispatch_queued(st, now);
        settle_idle(st, now);
    }

    fn dispatch_queued(&self, st: &mut State, now: Instant) {
        while !st.pending.is_empty() {
            let eligible: Vec<u32> = st
                .workers
                .iter()
                .filter(|(_, w)| w.eligible() && w.credits > 0)
                .map(|(&id, _)| id)
                .collect();
            if eligible.is_empty() {
                return;
            }
            let mut sent_any = false;
            let mut skipped = None;
            for id in eligible {
                let Some(task) = self.next_task_for(st, id) else {
                    continue;
                };
                if self.cfg.schedule == Schedule::Pull
                    && straggles(st, &Projection::of(st, now), id, task)
                {
                    st.pending.push_front(task);
                    skipped.get_or_insert(id);
                    continue;
                }
                if self.send_task(st, id, task, now) {
                    sent_any = true;
                } else {
                    st.pending.push_front(task);
                }
            }
            if !sent_any {
                // With nothing in flight no result would dispatch again: the first skipped
                // worker takes the task after all.
                if let Some(id) = skipped
                    && st.leases.is_empty()
                    && let Some(task) = st.pending.pop_front()
                {
                    if self.send_task(st, id, task, now) {
                        continue;
                    }
                    st.pending.push_front(task);
                }
                return;
            }
        }
        if self.cfg.schedule == Schedule::Pull && self.cfg.backups {
            self.dispatch_backups(st, now);
        }
    }

    /// Sends `task` to worker `id` under a new lease; false if the worker's stream is gone.
    fn send_task(&self, st: &mut State, id: u32, task: usize, now: Instant) -> bool {
        let lease = st.next_lease;
        st.next_lease += 1;
        let slot = &st.tasks[&task];
        let msg = pb::Task {
            lease,
            attempt: slot.attempt,
            scene_hash: self.scene.hash.to_vec(),
            kind: match slot.spec.kind {
                Kind::Closest => pb::RayKind::Closest,
                Kind::Occlusion => pb::RayKind::Occlusion,
            } as i32,
            traversal: slot.spec.traversal as i32,
            rays: slot.spec.packed.clone(),
            cluster_sizes: slot.spec.cluster_sizes.clone(),
        };
        let bytes = prost::Message::encoded_len(&msg) as u64;
        let rays = slot.spec.rays.len() as u64;
        let Some(w) = st.workers.get_mut(&id) else {
            return false;
        };
        let sent = w.tx.send(Ok(pb::CoordinatorMessage {
            msg: Some(Out::Task(msg)),
        }));
        if sent.is_err() {
            // The stream is gone; its reader reports the disconnect.
            w.ready = false;
            return false;
        }
        w.credits -= 1;
        w.stats.bytes_out += bytes;
        st.totals.bytes_out += bytes;
        st.totals.dispatches += 1;
        st.totals.dispatched_rays += rays;
        st.leases.insert(
            lease,
            Lease {
                task,
                worker: id,
                deadline: now + self.cfg.lease_timeout,
                sent: now,
            },
        );
        true
    }

    /// Straggler backups (as MapReduce's backup tasks): with nothing left in the queue, a
    /// worker with a free credit takes a second lease on an unfinished task that its holder,
    /// working through its leases in order at its measured speed, is expected to finish
    /// later than this worker could (after its own leases, with a 25 % margin). The first
    /// valid result wins; the other lease is dropped.
    fn dispatch_backups(&self, st: &mut State, now: Instant) {
        let p = Projection::of(st, now);
        let takers: Vec<u32> = st
            .workers
            .iter()
            .filter(|(_, w)| w.eligible() && w.credits > 0 && w.rate() > 0.0)
            .map(|(&id, _)| id)
            .collect();
        for id in takers {
            let mine = st.workers.get(&id).map_or(0.0, Worker::rate);
            let my_free = p.free(id);
            let mut best: Option<(usize, f64)> = None;
            for (lease, l) in &st.leases {
                if l.worker == id || st.leases.values().filter(|o| o.task == l.task).count() > 1 {
                    continue;
                }
                let rays = st.tasks[&l.task].spec.rays.len() as f64;
                let theirs = p.finish.get(lease).copied().unwrap_or(f64::INFINITY);
                let gain = theirs - (my_free + 1.25 * rays / mine);
                if gain > 0.0 && best.is_none_or(|(_, g)| gain > g) {
                    best = Some((l.task, gain));
                }
            }
            if let Some((task, _)) = best {
                if let Some(slot) = st.tasks.get_mut(&task) {
                    slot.attempt += 1;
                }
                if self.send_task(st, id, task, now) {
                    st.totals.backups += 1;
                }
            }
        }
    }

    /// The queued task worker `id` takes next: the first in line (pull), or the first it
    /// owns or whose owner can no longer take it (static).
    fn next_task_for(&self, st: &mut State, id: u32) -> Option<usize> {
        match self.cfg.schedule {
            Schedule::Pull => st.pending.pop_front(),
            Schedule::Static => {
                // An owner that cannot take its tasks (gone, blocklisted, leaving, or holding
                // no credit and no lease: stuck) releases them to whoever asks.
                let stuck = |o: u32| {
                    st.workers.get(&o).is_none_or(|w| {
                        !w.eligible()
                            || (w.credits == 0 && !st.leases.values().any(|l| l.worker == o))
                    })
                };
                let pos = st.pending.iter().position(|&t| match st.tasks[&t].owner {
                    Some(o) if o == id => true,
                    Some(o) => stuck(o),
                    None => true,
                })?;
                st.pending.remove(pos)
            }
        }
    }

    /// Waits until `min` workers are ready, failing after the worker timeout.
    pub fn wait_for_workers(&self, min: usize) -> Result<(), TraceError> {
        let start = Instant::now();
        let mut last_log = Instant::now();
        let mut st = self.lock();
        loop {
            if let Some(why) = &st.aborted {
                return Err(TraceError(why.clone()));
            }
            let ready = st.workers.values().filter(|w| w.eligible()).count();
            if ready >= min {
                return Ok(());
            }
            if start.elapsed() >= self.cfg.worker_timeout {
                return Err(TraceError(format!(
                    "{ready} of the {min} workers needed were ready after {:?}",
                    self.cfg.worker_timeout
                )));
            }
            if last_log.elapsed() >= Duration::from_secs(5) {
                tracing::warn!("waiting for workers: {ready} of {min} ready");
                last_log = Instant::now();
            }
            st = self.wait(st, 200);
        }
    }

    /// How to cut a batch into tasks: guided self-scheduling, so tasks shrink as the batch
    /// drains and the last ones, which decide when the batch barrier falls, are short.
    pub fn task_plan(&self) -> TaskPlan {
        let st = self.lock();
        let threads: usize = st
            .workers
            .values()
            .filter(|w| w.eligible())
            .map(|w| w.stats.threads.max(1) as usize)
            .sum::<usize>()
            .max(1);
        // The largest task takes about `target_task_s` at the measured per-thread rate.
        let by_rate = if st.traced.1 > 0.0 {
            (st.traced.0 as f64 / st.traced.1 * self.cfg.target_task_s) as usize
        } else {
            8192
        };
        let by_message = (self.cfg.max_message_bytes.saturating_sub(4096)) / wire::RAY_BYTES;
        let max = by_rate
            .clamp(256, self.cfg.max_task_rays.max(256))
            .min(by_message.max(1));
        TaskPlan {
            max,
            min: (max / 16).max(256).min(max),
            threads,
        }
    }

    /// Runs one batch to completion: every task gets exactly one accepted result, returned
    /// in task order. Several batches may run at once (passes in flight, one per thread):
    /// their tasks share the queue, the older batch's first.
    pub fn run_batch(&self, tasks: Vec<TaskSpec>) -> Result<Vec<TaskOutput>, TraceError> {
        let n = tasks.len();
        let start = Instant::now();
        let mut st = self.lock();
        if st.batches.is_empty() {
            st.waiting_since = Some(start);
        }
        let batch = st.next_batch;
        st.next_batch += 1;
        st.totals.batches += 1;
        st.totals.tasks += n as u64;
        let first = st.next_task;
        st.next_task += n;
        let ids: Vec<usize> = (first..first + n).collect();
        for (id, spec) in ids.iter().zip(tasks) {
            let slot = Slot {
                batch,
                spec,
                attempt: 0,
                output: None,
                owner: None,
            };
            st.tasks.insert(*id, slot);
        }
        st.batches.insert(batch, n);
        st.totals.max_batches_in_flight =
            st.totals.max_batches_in_flight.max(st.batches.len() as u64);
        if self.cfg.schedule == Schedule::Static {
            assign_equal_shares(&mut st, &ids);
        }
        st.pending.extend(ids.iter().copied());
        self.dispatch(&mut st);
        let mut stuck_since: Option<Instant> = None;
        let mut last_log = Instant::now();
        let outcome = loop {
            if st.batches.get(&batch) == Some(&0) {
                break Ok(());
            }
            if let Some(why) = &st.aborted {
                break Err(TraceError(why.clone()));
            }
            let eligible = st.workers.values().any(Worker::eligible);
            let working = !st.leases.is_empty();
            if eligible || working {
                stuck_since = None;
            } else {
                let since = *stuck_since.get_or_insert_with(Instant::now);
                let connected = st.workers.len();
                let blocked = st.workers.values().filter(|w| w.stats.blocklisted).count();
                let why = format!(
                    "no worker can take the {} queued tasks: {connected} connected, {blocked} blocklisted, {} leaving",
                    st.pending.len(),
                    st.workers.values().filter(|w| w.leaving).count()
                );
                if since.elapsed() >= self.cfg.worker_timeout {
                    break Err(TraceError(format!(
                        "{why}, for {:?} (--worker-timeout)",
                        self.cfg.worker_timeout
                    )));
                }
                if last_log.elapsed() >= Duration::from_secs(5) {
                    tracing::warn!("waiting: {why}");
                    last_log = Instant::now();
                }
            }
            st = self.wait(st, 200);
        };
        // The batch leaves the farm, finished or not.
        st.batches.remove(&batch);
        let mine = first..first + n;
        st.pending.retain(|t| !mine.contains(t));
        st.leases.retain(|_, l| !mine.contains(&l.task));
        let slots: Vec<Slot> = ids.iter().filter_map(|t| st.tasks.remove(t)).collect();
        let now = Instant::now();
        if st.batches.is_empty()
            && let Some(since) = st.waiting_since.take()
        {
            st.totals.batch_wall_s += (now - since).as_secs_f64();
        }
        settle_idle(&mut st, now);
        st.totals.wait_s += start.elapsed().as_secs_f64();
        outcome?;
        slots
            .into_iter()
            .map(|s| s.output)
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| TraceError("a task finished without a result".into()))
    }

    /// Adds coordinator-side packing time to the totals.
    pub fn note_encode(&self, seconds: f64, plan: TaskPlan) {
        let mut st = self.lock();
        st.totals.encode_s += seconds;
        st.totals.task_rays = plan.max as u64;
    }

    /// Makes every wait fail with `why` (Ctrl-C, server failure).
    pub fn abort(&self, why: &str) {
        self.lock().aborted = Some(why.into());
        self.changed.notify_all();
    }

    /// Tells every worker the job is over.
    pub fn finish(&self, reason: &str) {
        let st = self.lock();
        for w in st.workers.values() {
            let _ = w.tx.send(Ok(pb::CoordinatorMessage {
                msg: Some(Out::Goodbye(pb::Goodbye {
                    reason: reason.into(),
                })),
            }));
        }
    }

    /// Waits up to `limit` for the workers told goodbye to close their streams.
    pub fn wait_for_departures(&self, limit: Duration) {
        let start = Instant::now();
        let mut st = self.lock();
        while !st.workers.is_empty() && start.elapsed() < limit {
            st = self.wait(st, 50);
        }
    }

    /// The counters so far.
    pub fn stats(&self) -> FarmStats {
        let st = self.lock();
        let mut workers: Vec<WorkerStats> = st.departed.clone();
        workers.extend(st.workers.values().map(|w| w.stats.clone()));
        workers.sort_by_key(|w| w.id);
        FarmStats {
            totals: st.totals.clone(),
            workers,
        }
    }
}

/// Where the workers stand, seconds from now: each worker's lanes (one per tracing thread)
/// working through its leases in the order sent at its measured speed, and when each lease
/// is expected to finish.
struct Projection {
    finish: HashMap<u64, f64>,
    lanes: HashMap<u32, Vec<f64>>,
}

impl Projection {
    fn of(st: &State, now: Instant) -> Projection {
        let mut by_worker: HashMap<u32, Vec<(u64, &Lease)>> = HashMap::new();
        for (&k, l) in &st.leases {
            by_worker.entry(l.worker).or_default().push((k, l));
        }
        let mut finish = HashMap::new();
        let mut lanes = HashMap::new();
        for (&id, w) in &st.workers {
            let rate = w.rate();
            let mut mine = by_worker.remove(&id).unwrap_or_default();
            mine.sort_by_key(|(_, l)| l.sent);
            let mut ends = vec![0.0f64; w.stats.threads.max(1) as usize];
            for (k, (lease, l)) in mine.into_iter().enumerate() {
                let work = if rate > 0.0 {
                    st.tasks[&l.task].spec.rays.len() as f64 / rate
                } else {
                    f64::INFINITY
                };
                let lane = (0..ends.len())
                    .min_by(|&a, &b| ends[a].total_cmp(&ends[b]))
                    .unwrap_or(0);
                // The first `threads` leases are being traced since they were sent.
                let started = if k < ends.len() {
                    -(now - l.sent).as_secs_f64()
                } else {
                    ends[lane]
                };
                ends[lane] = (started + work).max(0.0);
                finish.insert(lease, ends[lane]);
            }
            lanes.insert(id, ends);
        }
        Projection { finish, lanes }
    }

    /// When worker `id` has a thread free.
    fn free(&self, id: u32) -> f64 {
        self.lanes
            .get(&id)
            .map_or(0.0, |l| l.iter().copied().fold(f64::INFINITY, f64::min))
    }
}

/// Pull's tail rule: whether worker `id`, taking `task` now, would finish it later than the
/// other ready workers would finish their leases and every queued task (this one included)
/// at their measured speeds. At the end of a batch a slow worker then leaves the last tasks
/// to faster ones instead of becoming the straggler the barrier waits for; early in a batch,
/// with much queued, it takes its share.
fn straggles(st: &State, p: &Projection, id: u32, task: usize) -> bool {
    let rate = st.workers.get(&id).map_or(0.0, Worker::rate);
    if rate <= 0.0 {
        return false;
    }
    let rays = st.tasks[&task].spec.rays.len() as f64;
    let mine = p.free(id) + rays / rate;
    let queued = rays
        + st.pending
            .iter()
            .map(|&t| st.tasks[&t].spec.rays.len() as f64)
            .sum::<f64>();
    let (mut work, mut speed) = (queued, 0.0);
    for (&v, o) in &st.workers {
        let r = o.rate();
        if v == id || !o.eligible() || r <= 0.0 {
            continue;
        }
        let lanes = p.lanes.get(&v).map_or(&[][..], Vec::as_slice);
        work += lanes.iter().sum::<f64>() * r;
        speed += r * lanes.len().max(1) as f64;
    }
    speed > 0.0 && mine > work / speed
}

/// Starts or stops each worker's idle clock: idle is holding no lease while a batch waits
/// (the straggler cost of the per-depth barrier, and any gap before a batch's first task).
fn settle_idle(st: &mut State, now: Instant) {
    let mut holding: HashMap<u32, usize> = HashMap::new();
    for l in st.leases.values() {
        *holding.entry(l.worker).or_default() += 1;
    }
    let waiting = !st.batches.is_empty();
    for (id, w) in &mut st.workers {
        if waiting && w.eligible() && !holding.contains_key(id) {
            w.idle_since.get_or_insert(now);
        } else if let Some(since) = w.idle_since.take() {
            w.stats.barrier_idle_s += (now - since).as_secs_f64();
        }
    }
}

/// Static schedule: each task to the ready worker with the fewest rays so far (tasks arrive
/// largest first, so the shares come out equal to within the smallest task).
fn assign_equal_shares(st: &mut State, batch: &[usize]) {
    let ids: Vec<u32> = st
        .workers
        .iter()
        .filter(|(_, w)| w.eligible())
        .map(|(&id, _)| id)
        .collect();
    if ids.is_empty() {
        return;
    }
    let mut load = vec![0usize; ids.len()];
    for t in batch {
        let Some(slot) = st.tasks.get_mut(t) else {
            continue;
        };
        let k = (0..ids.len()).min_by_key(|&k| load[k]).unwrap_or(0);
        load[k] += slot.spec.rays.len();
        slot.owner = Some(ids[k]);
    }
}

/// Tells worker `id` to drop `lease`, which the scheduler no longer holds: it answers with a
/// cancelled notice, or with a result counted as late.
fn cancel(st: &mut State, lease: u64, id: u32) {
    let Some(w) = st.workers.get(&id) else {
        return;
    };
    let sent = w.tx.send(Ok(pb::CoordinatorMessage {
        msg: Some(Out::Cancel(pb::Cancel { lease })),
    }));
    if sent.is_ok() {
        st.totals.cancels += 1;
    }
}

fn requeue(st: &mut State, task: usize) {
    // Another lease (a backup) still working on it: nothing is lost yet.
    if st.leases.values().any(|l| l.task == task) {
        return;
    }
    if let Some(slot) = st.tasks.get_mut(&task)
        && slot.output.is_none()
    {
        slot.attempt += 1;
        slot.owner = None;
        st.pending.push_front(task);
        st.totals.requeued += 1;
    }
}

fn same_hit(a: &Hit, b: &Hit) -> bool {
    a.prim == b.prim
        && a.t.to_bits() == b.t.to_bits()
        && a.u.to_bits() == b.u.to_bits()
        && a.v.to_bits() == b.v.to_bits()
}

fn counters_from(c: pb::Counters) -> TraceCounters {
    TraceCounters {
        rays: c.rays,
        node_tests: c.node_tests,
        tri_tests: c.tri_tests,
        node_fetches: c.node_fetches,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A ready worker with one credit that traced `rays_per_s` rays per busy second.
    fn worker(rays_per_s: u64) -> Worker {
        let (tx, _rx) = tokio::sync::mpsc::unbounded_channel();
        Worker {
            idle_since: None,
            tx,
            ready: true,
            leaving: false,
            credits: 1,
            failures: 0,
            stats: WorkerStats {
                threads: 1,
                rays: rays_per_s,
                busy_s: 1.0,
                ..WorkerStats::default()
            },
        }
    }

    fn task(rays: usize) -> Slot {
        let ray = Ray {
            origin: glam::Vec3::ZERO,
            dir: glam::Vec3::X,
            t_max: 1.0,
        };
        Slot {
            batch: 0,
            spec: TaskSpec {
                kind: Kind::Closest,
                traversal: pb::Traversal::PerRay,
                rays: Arc::new(vec![ray; rays]),
                packed: Vec::new(),
                cluster_sizes: vec![rays as u32],
            },
            attempt: 0,
            output: None,
            owner: None,
        }
    }

    #[test]
    fn a_slow_worker_leaves_a_batchs_last_task_to_a_faster_one_but_takes_its_share_early() {
        let now = Instant::now();
        let mut st = State::default();
        st.workers.insert(0, worker(4_000_000));
        st.workers.insert(1, worker(1_000_000));
        // The last task of a batch, both workers free: 10 ms on the slow one, 2.5 on the fast.
        st.tasks = HashMap::from([(0, task(10_000))]);
        let p = Projection::of(&st, now);
        assert!(straggles(&st, &p, 1, 0));
        assert!(!straggles(&st, &p, 0, 0));
        // Forty more queued: the fast one alone would need 100 ms, so the slow one takes.
        st.tasks = (0..41).map(|t| (t, task(10_000))).collect();
        st.pending = (1..41).collect();
        let p = Projection::of(&st, now);
        assert!(!straggles(&st, &p, 1, 0));
        // The last task again, the fast worker busy for 50 ms more: the slow one takes it.
        st.tasks = HashMap::from([(0, task(10_000)), (1, task(200_000))]);
        st.pending.clear();
        st.leases.insert(
            7,
            Lease {
                task: 1,
                worker: 0,
                deadline: now + Duration::from_secs(30),
                sent: now,
            },
        );
        let p = Projection::of(&st, now);
        assert!(!straggles(&st, &p, 1, 0));
        // A worker not measured yet is never held back.
        st.workers.insert(2, worker(0));
        assert!(!straggles(&st, &Projection::of(&st, now), 2, 0));
    }
}
