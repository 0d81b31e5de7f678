//! The farm protocol's edge cases, against the coordinator's real gRPC server on loopback,
//! driven by a hand-written client that can send what a correct worker never would:
//! missing tokens, foreign versions, wrong hashes, truncated, duplicate and oversized results.

use std::sync::Arc;
use std::time::Duration;

use glam::Vec3;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::{Code, Status, Streaming};

use clustrace_common::bvh::{Bvh, TraceCounters};
use clustrace_common::procedural::cornell_box;
use clustrace_common::ray::Ray;
use clustrace_common::trace::TraceError;
use clustrace_common::wire;
use clustrace_coordinator::farm::{
    Farm, FarmConfig, Kind, Outcome, SceneBlob, TaskOutput, TaskSpec, service,
};
use clustrace_proto as pb;
use pb::coordinator_message::Msg as In;
use pb::worker_message::Msg as Out;

pub(crate) const TOKEN: &str = "protocol-test-token";

pub(crate) struct Server {
    pub(crate) rt: tokio::runtime::Runtime,
    pub(crate) farm: Arc<Farm>,
    pub(crate) url: String,
    bvh: Arc<Bvh>,
}

pub(crate) fn server(cfg: FarmConfig) -> Server {
    let scene = cornell_box().to_scene();
    let bvh = Arc::new(Bvh::build(&scene.positions));
    let farm = Arc::new(Farm::new(
        FarmConfig {
            token: Some(TOKEN.into()),
            ..cfg
        },
        SceneBlob::new(&scene.positions),
        bvh.clone(),
    ));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    let (listener, addr) = rt.block_on(service::bind("127.0.0.1:0")).expect("bind");
    rt.spawn(service::serve(
        farm.clone(),
        listener,
        None,
        std::future::pending(),
    ));
    Server {
        rt,
        farm,
        url: format!("http://{addr}"),
        bvh,
    }
}

pub(crate) type Client = pb::farm_client::FarmClient<
    tonic::service::interceptor::InterceptedService<
        Channel,
        clustrace_worker::client::TokenInterceptor,
    >,
>;

pub(crate) async fn client(url: &str, token: Option<&str>, max_message: usize) -> Client {
    let channel = Channel::from_shared(url.to_string())
        .expect("url")
        .connect()
        .await
        .expect("connect");
    let auth = clustrace_worker::client::TokenInterceptor::new(token).expect("token");
    pb::farm_client::FarmClient::with_interceptor(channel, auth)
        .max_encoding_message_size(max_message)
        .max_decoding_message_size(max_message)
}

pub(crate) fn msg(m: Out) -> pb::WorkerMessage {
    pb::WorkerMessage { msg: Some(m) }
}

/// A result message for `lease` carrying the packed `hits`.
pub(crate) fn result(lease: u64, hits: Vec<u8>) -> pb::WorkerMessage {
    msg(Out::Result(pb::TaskResult {
        lease,
        hits,
        counters: None,
        trace_s: 0.0,
    }))
}

pub(crate) fn hello(version: u32, name: &str) -> pb::WorkerMessage {
    msg(Out::Hello(pb::Hello {
        protocol_version: version,
        worker_version: "test".into(),
        name: name.into(),
        threads: 1,
        cached_scenes: Vec::new(),
    }))
}

/// Opens a work stream whose first message is `first`.
pub(crate) async fn open(
    c: &mut Client,
    first: pb::WorkerMessage,
) -> Result<
    (
        mpsc::Sender<pb::WorkerMessage>,
        Streaming<pb::CoordinatorMessage>,
    ),
    Status,
> {
    let (tx, rx) = mpsc::channel(16);
    tx.send(first).await.expect("queue");
    let inbound = c.work(ReceiverStream::new(rx)).await?.into_inner();
    Ok((tx, inbound))
}

async fn next(inbound: &mut Streaming<pb::CoordinatorMessage>) -> In {
    tokio::time::timeout(Duration::from_secs(30), inbound.message())
        .await
        .expect("a message within 30 s")
        .expect("stream ok")
        .and_then(|m| m.msg)
        .expect("a message")
}

#[test]
fn refusals_name_what_is_wrong() {
    let s = server(FarmConfig::default());
    s.rt.block_on(async {
        let req = || pb::SceneRequest {
            scene_hash: s.farm.scene().hash.to_vec(),
        };
        let mut anonymous = client(&s.url, None, 1 << 20).await;
        let e = anonymous.fetch_scene(req()).await.expect_err("refused");
        assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");
        let mut wrong = client(&s.url, Some("nope"), 1 << 20).await;
        let e = open(&mut wrong, hello(pb::PROTOCOL_VERSION, "w"))
            .await
            .expect_err("refused");
        assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");

        let mut c = client(&s.url, Some(TOKEN), 1 << 20).await;
        let e = c
            .fetch_scene(pb::SceneRequest {
                scene_hash: vec![0xab; 32],
            })
            .await
            .expect_err("unknown hash");
        assert_eq!(e.code(), Code::NotFound);
        assert!(e.message().contains(&"ab".repeat(32)), "{}", e.message());

        let e = open(&mut c, hello(99, "old"))
            .await
            .expect_err("old version");
        assert_eq!(e.code(), Code::FailedPrecondition);
        assert!(e.message().contains("version 99"), "{}", e.message());

        let e = open(&mut c, msg(Out::Leaving(pb::Leaving {})))
            .await
            .expect_err("no hello");
        assert_eq!(e.code(), Code::InvalidArgument);
        assert!(e.message().contains("hello"), "{}", e.message());

        // The right scene arrives whole and hashes to its name.
        let mut chunks = c.fetch_scene(req()).await.expect("scene").into_inner();
        let mut bytes = Vec::new();
        while let Some(chunk) = chunks.message().await.expect("chunk") {
            assert_eq!(chunk.offset as usize, bytes.len());
            bytes.extend_from_slice(&chunk.data);
        }
        assert_eq!(blake3::hash(&bytes).as_bytes(), &s.farm.scene().hash);
        // The scene's own bytes and nothing else: its packed triangles.
        assert!(bytes == wire::encode_geometry(&cornell_box().to_scene().positions));
    });
    assert!(
        s.farm.stats().workers.is_empty(),
        "no refused caller became a worker"
    );
}

fn test_rays(n: usize) -> Vec<Ray> {
    (0..n)
        .map(|i| {
            let k = clustrace_common::rng::PathKey::new(9, i as u32, 0);
            let d = Vec3::new(
                k.uniform(0, 0) - 0.5,
                k.uniform(0, 1) - 0.5,
                k.uniform(0, 2) - 0.5,
            );
            Ray {
                origin: Vec3::new(0.0, 1.0, 0.0),
                dir: d.normalize(),
                t_max: f32::INFINITY,
            }
        })
        .collect()
}

/// The render thread's side: one batch of closest-hit rays, waited for on its own thread.
fn one_batch(
    s: &Server,
    rays: &[Ray],
    cluster_sizes: Vec<u32>,
) -> std::thread::JoinHandle<Result<Vec<TaskOutput>, TraceError>> {
    let spec = TaskSpec {
        kind: Kind::Closest,
        traversal: pb::Traversal::PerRay,
        packed: wire::encode_rays(rays),
        rays: Arc::new(rays.to_vec()),
        cluster_sizes,
    };
    let farm = s.farm.clone();
    std::thread::spawn(move || farm.run_batch(vec![spec]))
}

/// A hand-driven worker named `name`, welcomed to the job and ready with one credit.
async fn ready_worker(
    s: &Server,
    name: &str,
) -> (
    mpsc::Sender<pb::WorkerMessage>,
    Streaming<pb::CoordinatorMessage>,
) {
    let mut c = client(&s.url, Some(TOKEN), 1 << 20).await;
    let (tx, mut inbound) = open(&mut c, hello(pb::PROTOCOL_VERSION, name))
        .await
        .expect("open");
    let In::Welcome(w) = next(&mut inbound).await else {
        panic!("expected a welcome")
    };
    assert_eq!(w.scene_hash, s.farm.scene().hash.to_vec());
    tx.send(msg(Out::Ready(pb::Ready {
        credits: 1,
        ..pb::Ready::default()
    })))
    .await
    .expect("send");
    (tx, inbound)
}

/// The packed closest hits a correct worker returns for `task`.
fn trace_exactly(s: &Server, task: &pb::Task) -> Vec<u8> {
    clustrace_worker::trace_packed(
        &s.bvh,
        clustrace_worker::RayKind::Closest,
        clustrace_common::trace::Traversal::PerRay,
        &task.rays,
        &task.cluster_sizes,
    )
    .expect("trace")
    .0
}

/// The batch ended with exactly the coordinator's own hits for `rays`.
fn assert_exact_hits(
    s: &Server,
    rays: &[Ray],
    batch: std::thread::JoinHandle<Result<Vec<TaskOutput>, TraceError>>,
) {
    let outputs = batch.join().expect("batch thread").expect("batch");
    let Outcome::Closest(hits) = &outputs[0].outcome else {
        panic!("closest hits expected")
    };
    let mut c = TraceCounters::default();
    for (r, h) in rays.iter().zip(hits) {
        assert_eq!(*h, s.bvh.closest(r, &mut c));
    }
}

#[test]
fn truncated_duplicate_and_oversized_results_lose_nothing() {
    let s = server(FarmConfig {
        max_message_bytes: 64 << 10,
        ..FarmConfig::default()
    });
    let rays = test_rays(1000);
    let batch = one_batch(&s, &rays, vec![600, 400]);
    s.rt.block_on(async {
        let (tx, mut inbound) = ready_worker(&s, "raw").await;
        let In::Task(task) = next(&mut inbound).await else {
            panic!("expected a task")
        };
        assert_eq!(task.attempt, 0);
        assert_eq!(task.cluster_sizes, vec![600, 400]);
        let good = trace_exactly(&s, &task);
        // Truncated: refused, and the task comes back as a new lease.
        tx.send(result(task.lease, good[..good.len() - 1].to_vec()))
            .await
            .expect("send");
        let In::Task(retry) = next(&mut inbound).await else {
            panic!("expected the task again")
        };
        assert_eq!(retry.attempt, 1);
        assert_ne!(retry.lease, task.lease);
        assert_eq!(retry.rays, task.rays);
        // The old lease is dead even with good hits; the new one is accepted once.
        tx.send(result(task.lease, good.clone()))
            .await
            .expect("send");
        tx.send(result(retry.lease, good.clone()))
            .await
            .expect("send");
        tx.send(result(retry.lease, good.clone()))
            .await
            .expect("send");
        drop(tx);
        while let Ok(Some(_)) = inbound.message().await {}
    });
    assert_exact_hits(&s, &rays, batch);
    let stats = s.farm.stats();
    assert_eq!(stats.totals.rejected, 1);
    assert_eq!(stats.totals.requeued, 1);
    assert_eq!(stats.totals.late_or_duplicate, 2);
    assert_eq!(stats.totals.rays, 1000);

    // Oversized: above the server's 64 KiB limit, the stream is refused, nothing accepted,
    // and the server goes on serving.
    s.rt.block_on(async {
        let mut c = client(&s.url, Some(TOKEN), 1 << 20).await;
        let (tx, mut inbound) = open(&mut c, hello(pb::PROTOCOL_VERSION, "big"))
            .await
            .expect("open");
        let _ = next(&mut inbound).await;
        tx.send(result(12345, vec![0; 100 << 10]))
            .await
            .expect("send");
        let end = tokio::time::timeout(Duration::from_secs(30), async {
            loop {
                match inbound.message().await {
                    Ok(Some(_)) => continue,
                    other => break other,
                }
            }
        })
        .await
        .expect("the stream ends");
        assert!(!matches!(end, Ok(Some(_))));
        let mut again = client(&s.url, Some(TOKEN), 1 << 20).await;
        assert!(
            open(&mut again, hello(pb::PROTOCOL_VERSION, "after"))
                .await
                .is_ok()
        );
    });
    let stats = s.farm.stats();
    let big = stats.workers.iter().find(|w| w.name == "big").expect("big");
    assert_eq!(big.state, "disconnected");
    assert_eq!(big.tasks, 0);
    assert_eq!(
        stats.totals.rays, 1000,
        "nothing accepted from the oversized message"
    );
}

/// A lease that expires is cancelled at its holder; the holder's cancelled answer returns the
/// credit, and a task a worker gives back uncancelled goes to the queue again: every answer
/// counts once, and the batch still ends with the exact hits.
#[test]
fn expired_leases_are_cancelled_and_given_back_tasks_requeued() {
    let s = server(FarmConfig {
        lease_timeout: Duration::from_millis(300),
        ..FarmConfig::default()
    });
    let rays = test_rays(500);
    let batch = one_batch(&s, &rays, vec![500]);
    s.rt.block_on(async {
        let (tx, mut inbound) = ready_worker(&s, "slow").await;
        let In::Task(first) = next(&mut inbound).await else {
            panic!("expected a task")
        };
        // Not answered: the lease expires and its holder is told to drop it.
        let In::Cancel(cancel) = next(&mut inbound).await else {
            panic!("expected the expired lease's cancel")
        };
        assert_eq!(cancel.lease, first.lease);
        let dropped = |lease: u64| {
            msg(Out::Cancelled(pb::TaskCancelled {
                lease,
                trace_s: 0.5,
            }))
        };
        // The expired lease took the only credit: the answer returns it, and the task comes
        // back.
        tx.send(dropped(first.lease)).await.expect("send");
        let In::Task(second) = next(&mut inbound).await else {
            panic!("expected the task again")
        };
        assert_eq!(
            (second.attempt, second.rays.clone()),
            (1, first.rays.clone())
        );
        // Given back without a cancel: queued again, under a new lease.
        tx.send(dropped(second.lease)).await.expect("send");
        let In::Task(third) = next(&mut inbound).await else {
            panic!("expected the given-back task again")
        };
        assert_eq!(third.attempt, 2);
        assert_ne!(third.lease, second.lease);
        tx.send(result(third.lease, trace_exactly(&s, &third)))
            .await
            .expect("send");
        drop(tx);
        while let Ok(Some(_)) = inbound.message().await {}
    });
    assert_exact_hits(&s, &rays, batch);
    let stats = s.farm.stats();
    let t = &stats.totals;
    assert_eq!(
        (t.lease_expiries, t.cancels, t.cancelled, t.requeued),
        (1, 1, 2, 2)
    );
    assert_eq!((t.dispatches, t.rays, t.late_or_duplicate), (3, 500, 0));
    let w = stats
        .workers
        .iter()
        .find(|w| w.name == "slow")
        .expect("slow");
    assert_eq!((w.cancelled, w.tasks), (2, 1));
    assert!((w.wasted_s - 1.0).abs() < 1e-9, "{}", w.wasted_s);
}

/// Each set of a batch names its own traversal, as the automatic policy chooses it per set:
/// the tasks of a per-ray closest set and of a stream occlusion set reach the worker saying
/// so, and the exact answers make the batch's results.
#[test]
fn each_set_of_a_batch_travels_with_its_own_traversal() {
    use clustrace_common::ray::Hit;
    use clustrace_common::trace::{Cluster, TraceBackend, TraceSet, Traversal};
    use clustrace_coordinator::farm::backend::RemoteBackend;

    let s = server(FarmConfig::default());
    let rays = test_rays(300);
    let order: Vec<u32> = (0..rays.len() as u32).collect();
    let farm = s.farm.clone();
    let (rays_c, order_c) = (rays.clone(), order.clone());
    let batch = std::thread::spawn(move || {
        let backend = RemoteBackend::new(farm);
        let clusters = [Cluster {
            start: 0,
            len: order_c.len() as u32,
        }];
        let mut hits = vec![Hit::MISS; order_c.len()];
        let mut blocked = vec![false; order_c.len()];
        backend
            .trace_batch(
                TraceSet {
                    traversal: Traversal::PerRay,
                    rays: &rays_c,
                    order: &order_c,
                    clusters: &clusters,
                    out: &mut hits,
                },
                TraceSet {
                    traversal: Traversal::Stream,
                    rays: &rays_c,
                    order: &order_c,
                    clusters: &clusters,
                    out: &mut blocked,
                },
            )
            .map(|_| (hits, blocked))
    });
    let seen = s.rt.block_on(async {
        let (tx, mut inbound) = ready_worker(&s, "mixed").await;
        // However the batch is cut into tasks, answer until both sets' rays are traced.
        let (mut seen, mut answered) = (Vec::new(), 0);
        while answered < 2 * rays.len() {
            let In::Task(task) = next(&mut inbound).await else {
                panic!("expected a task")
            };
            let (kind, traversal) = match (task.kind(), task.traversal()) {
                (pb::RayKind::Closest, t) => (clustrace_worker::RayKind::Closest, t),
                (pb::RayKind::Occlusion, t) => (clustrace_worker::RayKind::Occlusion, t),
                (other, _) => panic!("unexpected kind {other:?}"),
            };
            let ours = match traversal {
                pb::Traversal::PerRay => Traversal::PerRay,
                pb::Traversal::Stream => Traversal::Stream,
            };
            seen.push((task.kind(), traversal));
            answered += task.cluster_sizes.iter().sum::<u32>() as usize;
            let (packed, _) =
                clustrace_worker::trace_packed(&s.bvh, kind, ours, &task.rays, &task.cluster_sizes)
                    .expect("trace");
            tx.send(result(task.lease, packed)).await.expect("send");
        }
        drop(tx);
        while let Ok(Some(_)) = inbound.message().await {}
        seen
    });
    let (hits, blocked) = batch.join().expect("batch thread").expect("batch");
    assert!(
        seen.contains(&(pb::RayKind::Closest, pb::Traversal::PerRay)),
        "{seen:?}"
    );
    assert!(
        seen.contains(&(pb::RayKind::Occlusion, pb::Traversal::Stream)),
        "{seen:?}"
    );
    let mut c = TraceCounters::default();
    for (k, r) in rays.iter().enumerate() {
        assert_eq!(hits[k], s.bvh.closest(r, &mut c), "ray {k}");
        assert_eq!(blocked[k], s.bvh.occluded(r, &mut c), "ray {k}");
    }
}
