//! The worker's client loop: dial the coordinator (retrying with exponential backoff), say
//! hello, fetch the job's scene by hash unless cached, report ready with credits, then trace
//! tasks on the thread pool and return one answer per task (its result, or the notice that a
//! cancel dropped it), until the coordinator says goodbye or the worker is stopped. Stopping
//! (SIGTERM) sends `Leaving`, finishes the tasks held, returns their results and closes the
//! stream.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::{Channel, Endpoint};
use tonic::{Code, Request, Status};

use clustrace_common::trace::Traversal;
use clustrace_proto as pb;
use pb::coordinator_message::Msg as In;
use pb::worker_message::Msg as Out;

use crate::scene_cache::{CachedScene, SceneCache, hex};
use crate::{RayKind, trace_packed_unless};

/// A deliberate misbehaviour, for the farm's fault tests.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Fault {
    /// Return results that fail the coordinator's checks (ids out of range, bad misses).
    Corrupt,
    /// Take tasks and never answer them (leases expire).
    Stall,
}

/// How the worker runs.
#[derive(Clone, Debug)]
pub struct WorkerConfig {
    /// The coordinator's URL (http:// or https://).
    pub coordinator: String,
    /// The shared token.
    pub token: Option<String>,
    /// Tracing threads.
    pub threads: usize,
    /// Tasks in flight.
    pub credits: u32,
    /// Name in the coordinator's logs and statistics.
    pub name: String,
    /// Disk cache of scenes.
    pub cache_dir: Option<PathBuf>,
    /// Serve one job, then exit.
    pub once: bool,
    /// Give up after this long without reaching a coordinator (`None`: never).
    pub connect_timeout: Option<Duration>,
    /// CA certificate (PEM) to trust for https://, and the name to check.
    pub tls: Option<(Vec<u8>, Option<String>)>,
    /// Largest message sent or accepted.
    pub max_message_bytes: usize,
    /// Largest scene accepted, in bytes.
    pub max_scene_bytes: u64,
    /// Misbehaviour to inject.
    pub fault: Option<Fault>,
    /// Delay before each result is sent, emulating network latency (experiments).
    pub added_latency: Duration,
}

/// Why the worker stopped for good.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// The coordinator refused this worker (token, version): retrying cannot help.
    #[error("refused by the coordinator: {0}")]
    Refused(String),
    /// No coordinator answered within the connect timeout.
    #[error("no coordinator at {url} answered within {after:?}: {last}")]
    Unreachable {
        /// The URL.
        url: String,
        /// The timeout.
        after: Duration,
        /// The last error.
        last: String,
    },
    /// The configuration is unusable.
    #[error("{0}")]
    Config(String),
}

enum End {
    /// The job ended (goodbye or the coordinator closed the stream).
    JobOver,
    /// This worker was stopped and has drained.
    Stopped,
}

enum Failure {
    /// Could not reach the coordinator.
    Connect(String),
    /// Permanent refusal.
    Refused(String),
    /// The session broke; try again.
    Broken(String),
}

/// A failure before the welcome: the coordinator was not reached as a coordinator (nothing
/// listens, or it speaks another transport), so the connect timeout applies.
fn before_welcome(s: &Status) -> Failure {
    match from_status(s) {
        Failure::Broken(m) => Failure::Connect(m),
        f => f,
    }
}

fn from_status(s: &Status) -> Failure {
    let m = format!("{:?}: {}", s.code(), s.message());
    match s.code() {
        Code::Unauthenticated | Code::FailedPrecondition => Failure::Refused(m),
        Code::Unavailable => Failure::Connect(m),
        _ => Failure::Broken(m),
    }
}

/// Runs the worker until stopped (`stop` turns true), or after one job with `once`.
pub async fn run(cfg: WorkerConfig, mut stop: watch::Receiver<bool>) -> Result<(), WorkerError> {
    let pool = Arc::new(
        rayon::ThreadPoolBuilder::new()
            .num_threads(cfg.threads)
            .thread_name(|i| format!("trace-{i}"))
            .build()
            .map_err(|e| {
                WorkerError::Config(format!("cannot start {} threads: {e}", cfg.threads))
            })?,
    );
    let endpoint = endpoint(&cfg)?;
    let mut cache = SceneCache::new(cfg.cache_dir.clone());
    let mut backoff = Duration::from_millis(100);
    let mut unreachable_since: Option<Instant> = None;
    loop {
        if *stop.borrow() {
            return Ok(());
        }
        let failure = match session(&cfg, &endpoint, &pool, &mut cache, &mut stop).await {
            Ok(End::Stopped) => return Ok(()),
            Ok(End::JobOver) => {
                backoff = Duration::from_millis(100);
                unreachable_since = None;
                if cfg.once {
                    return Ok(());
                }
                continue;
            }
            Err(f) => f,
        };
        match failure {
            Failure::Refused(m) => return Err(WorkerError::Refused(m)),
            Failure::Connect(m) => {
                let since = *unreachable_since.get_or_insert_with(Instant::now);
                if let Some(after) = cfg.connect_timeout
                    && since.elapsed() >= after
                {
                    return Err(WorkerError::Unreachable {
                        url: cfg.coordinator.clone(),
                        after,
                        last: m,
                    });
                }
                tracing::debug!(
                    "cannot reach {}: {m}; retrying in {backoff:?}",
                    cfg.coordinator
                );
            }
            Failure::Broken(m) => {
                unreachable_since = None;
                tracing::warn!(
                    "session with {} ended: {m}; retrying in {backoff:?}",
                    cfg.coordinator
                );
            }
        }
        tokio::select! {
            _ = tokio::time::sleep(backoff) => {}
            _ = stop.changed() => return Ok(()),
        }
        backoff = (backoff * 2).min(Duration::from_secs(5));
    }
}

fn endpoint(cfg: &WorkerConfig) -> Result<Endpoint, WorkerError> {
    let mut ep = Endpoint::from_shared(cfg.coordinator.clone())
        .map_err(|e| WorkerError::Config(format!("--coordinator {}: {e}", cfg.coordinator)))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        .http2_keep_alive_interval(Duration::from_secs(5))
        .keep_alive_timeout(Duration::from_secs(10))
        .initial_stream_window_size(Some(pb::STREAM_WINDOW_BYTES))
        .initial_connection_window_size(Some(pb::CONNECTION_WINDOW_BYTES));
    if let Some((ca, domain)) = &cfg.tls {
        let mut tls = tonic::transport::ClientTlsConfig::new()
            .ca_certificate(tonic::transport::Certificate::from_pem(ca));
        if let Some(d) = domain {
            tls = tls.domain_name(d.clone());
        }
        ep = ep
            .tls_config(tls)
            .map_err(|e| WorkerError::Config(format!("TLS: {e}")))?;
    }
    Ok(ep)
}

type Client = pb::farm_client::FarmClient<
    tonic::service::interceptor::InterceptedService<Channel, TokenInterceptor>,
>;

/// Adds the token to every call.
#[derive(Clone)]
pub struct TokenInterceptor(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl TokenInterceptor {
    /// The interceptor for `token`, refusing tokens that cannot travel in a header.
    pub fn new(token: Option<&str>) -> Result<TokenInterceptor, String> {
        token
            .map(|t| {
                format!("Bearer {t}")
                    .parse()
                    .map_err(|_| "the token must be printable ASCII".to_string())
            })
            .transpose()
            .map(TokenInterceptor)
    }
}

impl tonic::service::Interceptor for TokenInterceptor {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert(pb::AUTH_HEADER, v.clone());
        }
        Ok(req)
    }
}

async fn session(
    cfg: &WorkerConfig,
    endpoint: &Endpoint,
    pool: &Arc<rayon::ThreadPool>,
    cache: &mut SceneCache,
    stop: &mut watch::Receiver<bool>,
) -> Result<End, Failure> {
    let channel = endpoint
        .connect()
        .await
        .map_err(|e| Failure::Connect(format!("{e}: {:?}", std::error::Error::source(&e))))?;
    let auth = TokenInterceptor::new(cfg.token.as_deref()).map_err(Failure::Refused)?;
    let mut client: Client = pb::farm_client::FarmClient::with_interceptor(channel, auth)
        .max_decoding_message_size(cfg.max_message_bytes)
        .max_encoding_message_size(cfg.max_message_bytes);
    let (tx, rx) = mpsc::channel::<pb::WorkerMessage>(64);
    let send = |msg: Out| pb::WorkerMessage { msg: Some(msg) };
    let _ = tx
        .send(send(Out::Hello(pb::Hello {
            protocol_version: pb::PROTOCOL_VERSION,
            worker_version: env!("CARGO_PKG_VERSION").into(),
            name: cfg.name.clone(),
            threads: cfg.threads as u32,
            cached_scenes: cache.hashes(),
        })))
        .await;
    let mut inbound = client
        .work(ReceiverStream::new(rx))
        .await
        .map_err(|s| before_welcome(&s))?
        .into_inner();
    let welcome = match inbound.message().await.map_err(|s| before_welcome(&s))? {
        Some(pb::CoordinatorMessage {
            msg: Some(In::Welcome(w)),
        }) => w,
        other => {
            return Err(Failure::Broken(format!(
                "expected a welcome, got {other:?}"
            )));
        }
    };
    let hash: [u8; 32] = welcome
        .scene_hash
        .as_slice()
        .try_into()
        .map_err(|_| Failure::Broken("the scene hash is not 32 bytes".into()))?;
    tracing::info!(
        "joined {} as worker {}: scene {}",
        cfg.coordinator,
        welcome.worker_id,
        hex(&hash)
    );
    let (scene, fetched, build_s) = match cache.get(&hash) {
        Some(s) => (s, 0, 0.0),
        None => fetch_scene(cfg, &mut client, cache, &hash, welcome.scene_bytes).await?,
    };
    let _ = tx
        .send(send(Out::Ready(pb::Ready {
            credits: cfg.credits,
            scene_bytes_fetched: fetched,
            bvh_build_s: build_s,
        })))
        .await;

    let (done_tx, mut done_rx) = mpsc::unbounded_channel::<pb::WorkerMessage>();
    let (delayed_tx, mut delayed_rx) = mpsc::unbounded_channel::<pb::WorkerMessage>();
    // The leases held, each with the flag a cancel sets.
    let mut held: HashMap<u64, Arc<AtomicBool>> = HashMap::new();
    let mut in_flight = 0usize;
    let mut goodbye = false;
    let mut stopped = false;
    loop {
        if (goodbye || stopped) && in_flight == 0 {
            // Close our half, then let the coordinator close its half, so the departure is
            // seen as clean, not as a broken stream.
            drop(tx);
            let _ = tokio::time::timeout(Duration::from_secs(2), async {
                while let Ok(Some(_)) = inbound.message().await {}
            })
            .await;
            return Ok(if stopped { End::Stopped } else { End::JobOver });
        }
        tokio::select! {
            m = inbound.message(), if !goodbye => match m {
                Ok(Some(pb::CoordinatorMessage { msg: Some(In::Task(task)) })) => {
                    if cfg.fault == Some(Fault::Stall) {
                        continue;
                    }
                    in_flight += 1;
                    let cancelled = Arc::new(AtomicBool::new(false));
                    held.insert(task.lease, cancelled.clone());
                    let (scene, done, fault) = (scene.clone(), done_tx.clone(), cfg.fault);
                    pool.spawn(move || {
                        let answer = trace_task(&scene, task, fault, &cancelled);
                        let _ = done.send(pb::WorkerMessage { msg: Some(answer) });
                    });
                }
                Ok(Some(pb::CoordinatorMessage { msg: Some(In::Cancel(c)) })) => {
                    // Unknown: already answered (the answer crosses the cancel), or never held.
                    if let Some(flag) = held.get(&c.lease) {
                        flag.store(true, Ordering::Relaxed);
                    }
                }
                Ok(Some(pb::CoordinatorMessage { msg: Some(In::Goodbye(g)) })) => {
                    tracing::info!("coordinator says goodbye: {}", g.reason);
                    goodbye = true;
                }
                Ok(Some(_)) => {}
                Ok(None) => return Ok(if stopped { End::Stopped } else { End::JobOver }),
                Err(s) => return Err(from_status(&s)),
            },
            Some(result) = done_rx.recv() => {
                if let Some(lease) = lease_of(&result) {
                    held.remove(&lease);
                }
                if cfg.added_latency.is_zero() {
                    in_flight -= 1;
                    let _ = tx.send(result).await;
                } else {
                    let (later, delay) = (delayed_tx.clone(), cfg.added_latency);
                    tokio::spawn(async move {
                        tokio::time::sleep(delay).await;
                        let _ = later.send(result);
                    });
                }
            }
            Some(result) = delayed_rx.recv() => {
                in_flight -= 1;
                let _ = tx.send(result).await;
            }
            _ = stop.changed(), if !stopped => {
                stopped = true;
                tracing::info!("stopping: finishing {in_flight} task(s), then leaving");
                let _ = tx.send(send(Out::Leaving(pb::Leaving {}))).await;
            }
        }
    }
}

async fn fetch_scene(
    cfg: &WorkerConfig,
    client: &mut Client,
    cache: &mut SceneCache,
    hash: &[u8; 32],
    total: u64,
) -> Result<(Arc<CachedScene>, u64, f64), Failure> {
    if total > cfg.max_scene_bytes {
        return Err(Failure::Refused(format!(
            "the scene is {total} bytes, above --max-scene-bytes {}",
            cfg.max_scene_bytes
        )));
    }
    let mut stream = client
        .fetch_scene(pb::SceneRequest {
            scene_hash: hash.to_vec(),
        })
        .await
        .map_err(|s| from_status(&s))?
        .into_inner();
    let mut bytes = Vec::with_capacity(total as usize);
    while let Some(chunk) = stream.message().await.map_err(|s| from_status(&s))? {
        let fits = chunk.offset == bytes.len() as u64
            && chunk.total == total
            && bytes.len() as u64 + chunk.data.len() as u64 <= total;
        if !fits {
            return Err(Failure::Broken(format!(
                "scene chunk at {} of {} bytes does not continue the {} bytes received of {total}",
                chunk.offset,
                chunk.data.len(),
                bytes.len()
            )));
        }
        bytes.extend_from_slice(&chunk.data);
    }
    if bytes.len() as u64 != total {
        return Err(Failure::Broken(format!(
            "scene stream ended after {} of {total} bytes",
            bytes.len()
        )));
    }
    let t = Instant::now();
    let scene = tokio::task::block_in_place(|| cache.insert(hash, &bytes))
        .map_err(|e| Failure::Broken(e.to_string()))?;
    Ok((scene, total, t.elapsed().as_secs_f64()))
}

/// The lease an answer is for.
fn lease_of(answer: &pb::WorkerMessage) -> Option<u64> {
    match &answer.msg {
        Some(Out::Result(r)) => Some(r.lease),
        Some(Out::Failed(f)) => Some(f.lease),
        Some(Out::Cancelled(c)) => Some(c.lease),
        _ => None,
    }
}

fn trace_task(
    scene: &CachedScene,
    task: pb::Task,
    fault: Option<Fault>,
    cancelled: &AtomicBool,
) -> Out {
    let start = Instant::now();
    let fail = |reason: String| {
        Out::Failed(pb::TaskFailed {
            lease: task.lease,
            reason,
        })
    };
    if task.scene_hash != scene.hash {
        return fail(format!(
            "task for scene {}, not this job's",
            hex(&task.scene_hash)
        ));
    }
    let kind = match pb::RayKind::try_from(task.kind) {
        Ok(pb::RayKind::Closest) => RayKind::Closest,
        Ok(pb::RayKind::Occlusion) => RayKind::Occlusion,
        _ => return fail(format!("unknown ray kind {}", task.kind)),
    };
    let traversal = match pb::Traversal::try_from(task.traversal) {
        Ok(pb::Traversal::Stream) => Traversal::Stream,
        _ => Traversal::PerRay,
    };
    let traced = trace_packed_unless(
        &scene.bvh,
        kind,
        traversal,
        &task.rays,
        &task.cluster_sizes,
        cancelled,
    );
    match traced {
        Ok(None) => Out::Cancelled(pb::TaskCancelled {
            lease: task.lease,
            trace_s: start.elapsed().as_secs_f64(),
        }),
        Ok(Some((mut hits, c))) => {
            if fault == Some(Fault::Corrupt) {
                corrupt(kind, &mut hits);
            }
            Out::Result(pb::TaskResult {
                lease: task.lease,
                hits,
                counters: Some(pb::Counters {
                    rays: c.rays,
                    node_tests: c.node_tests,
                    tri_tests: c.tri_tests,
                    node_fetches: c.node_fetches,
                }),
                trace_s: start.elapsed().as_secs_f64(),
            })
        }
        Err(e) => fail(e.to_string()),
    }
}

/// Makes every result invalid: hits point past the last triangle, misses carry a distance,
/// occlusion bytes are 2.
fn corrupt(kind: RayKind, bytes: &mut [u8]) {
    match kind {
        RayKind::Closest => {
            for h in bytes.chunks_exact_mut(clustrace_common::wire::HIT_BYTES) {
                h[4..8].copy_from_slice(&(u32::MAX - 1).to_le_bytes());
            }
        }
        RayKind::Occlusion => bytes.fill(2),
    }
}
