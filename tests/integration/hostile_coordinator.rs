//! The real worker binary against a coordinator that lies: scene bytes that do not hash to
//! the hash it named are refused (no ready, nothing built from them), and a task for a scene
//! the worker did not fetch and verify is refused (a failure, never a result). Besides, the
//! worker honours cancels: a task cancelled while queued or while traced is dropped, and
//! answered as cancelled. The fake coordinator is a hand-written gRPC server on loopback.

use std::pin::Pin;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::wrappers::{TcpListenerStream, UnboundedReceiverStream};
use tonic::{Request, Response, Status, Streaming};

use clustrace_common::procedural::cornell_box;
use clustrace_common::wire;
use clustrace_proto as pb;
use clustrace_tests::binary;
use pb::worker_message::Msg as In;

/// What the fake coordinator says, and what it heard.
struct Liar {
    /// The bytes it serves as the scene.
    served: Vec<u8>,
    /// The hash it names for them.
    named: [u8; 32],
    /// What it sends once the worker is ready (tasks, cancels).
    on_ready: Vec<pb::coordinator_message::Msg>,
    heard: Arc<Mutex<Vec<String>>>,
}

type Out = Pin<Box<dyn Stream<Item = Result<pb::CoordinatorMessage, Status>> + Send>>;
type Chunks = Pin<Box<dyn Stream<Item = Result<pb::SceneChunk, Status>> + Send>>;

#[tonic::async_trait]
impl pb::farm_server::Farm for Liar {
    type WorkStream = Out;
    type FetchSceneStream = Chunks;

    async fn work(
        &self,
        req: Request<Streaming<pb::WorkerMessage>>,
    ) -> Result<Response<Out>, Status> {
        let mut inbound = req.into_inner();
        let _hello = inbound.message().await?;
        let (tx, rx) = mpsc::unbounded_channel();
        let _ = tx.send(Ok(pb::CoordinatorMessage {
            msg: Some(pb::coordinator_message::Msg::Welcome(pb::Welcome {
                protocol_version: pb::PROTOCOL_VERSION,
                worker_id: 0,
                scene_hash: self.named.to_vec(),
                scene_bytes: self.served.len() as u64,
                max_message_bytes: pb::DEFAULT_MAX_MESSAGE_BYTES as u64,
            })),
        }));
        let heard = self.heard.clone();
        let on_ready = self.on_ready.clone();
        tokio::spawn(async move {
            while let Ok(Some(m)) = inbound.message().await {
                let line = match m.msg {
                    Some(In::Ready(_)) => {
                        for msg in &on_ready {
                            let _ = tx.send(Ok(pb::CoordinatorMessage {
                                msg: Some(msg.clone()),
                            }));
                        }
                        "ready".to_string()
                    }
                    Some(In::Failed(f)) => format!("failed: {}", f.reason),
                    Some(In::Result(r)) => format!("result {}", r.lease),
                    Some(In::Cancelled(c)) => {
                        format!("cancelled {} after {} s", c.lease, c.trace_s)
                    }
                    other => format!("{other:?}"),
                };
                heard.lock().expect("lock").push(line);
            }
        });
        Ok(Response::new(Box::pin(UnboundedReceiverStream::new(rx))))
    }

    async fn fetch_scene(
        &self,
        _req: Request<pb::SceneRequest>,
    ) -> Result<Response<Chunks>, Status> {
        self.heard.lock().expect("lock").push("fetch".into());
        let chunk = pb::SceneChunk {
            offset: 0,
            data: self.served.clone(),
            total: self.served.len() as u64,
        };
        Ok(Response::new(Box::pin(tokio_stream::iter([Ok(chunk)]))))
    }
}

/// Runs the worker against `liar` until `done(heard)` or 60 s; returns what was heard and
/// the worker's stderr.
fn against(liar: Liar, done: impl Fn(&[String]) -> bool) -> (Vec<String>, String) {
    let heard = liar.heard.clone();
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let listener = rt
        .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .expect("bind");
    let addr = listener.local_addr().expect("addr");
    rt.spawn(
        tonic::transport::Server::builder()
            .add_service(pb::farm_server::FarmServer::new(liar))
            .serve_with_incoming(TcpListenerStream::new(listener)),
    );
    let mut worker = Command::new(binary("clustrace-worker"))
        .args(["--coordinator", &format!("http://{addr}"), "--threads", "1"])
        .args(["--name", "victim"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the worker");
    let deadline = Instant::now() + Duration::from_secs(60);
    while !done(&heard.lock().expect("lock")) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    // Time for anything that should not come (a ready, a result) to arrive.
    std::thread::sleep(Duration::from_millis(500));
    let _ = worker.kill();
    let out = worker.wait_with_output().expect("worker output");
    let heard = heard.lock().expect("lock").clone();
    (heard, String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn scene_bytes_that_do_not_match_their_hash_are_refused() {
    let bytes = wire::encode_geometry(&cornell_box().to_scene().positions);
    let mut named = *blake3::hash(&bytes).as_bytes();
    named[0] ^= 1; // the coordinator names another scene than it serves
    let liar = Liar {
        served: bytes,
        named,
        on_ready: Vec::new(),
        heard: Arc::default(),
    };
    let (heard, stderr) = against(liar, |h| h.iter().any(|l| l == "fetch"));
    assert!(
        heard.iter().any(|l| l == "fetch"),
        "the worker never fetched: {heard:?}"
    );
    assert!(
        !heard.iter().any(|l| l == "ready"),
        "the worker declared itself ready on bytes it could not verify: {heard:?}"
    );
    assert!(stderr.contains("not to the requested"), "{stderr}");
}

#[test]
fn a_task_for_a_scene_the_worker_did_not_fetch_is_refused() {
    let bytes = wire::encode_geometry(&cornell_box().to_scene().positions);
    let named = *blake3::hash(&bytes).as_bytes();
    let ray = clustrace_common::ray::Ray {
        origin: glam::Vec3::new(0.0, 1.0, 3.0),
        dir: -glam::Vec3::Z,
        t_max: f32::INFINITY,
    };
    let task = pb::Task {
        lease: 9,
        attempt: 0,
        scene_hash: vec![0x5a; 32], // not the scene it fetched
        kind: pb::RayKind::Closest as i32,
        traversal: pb::Traversal::PerRay as i32,
        rays: wire::encode_rays(&[ray]),
        cluster_sizes: vec![1],
    };
    let liar = Liar {
        served: bytes,
        named,
        on_ready: vec![pb::coordinator_message::Msg::Task(task)],
        heard: Arc::default(),
    };
    let (heard, _) = against(liar, |h| h.iter().any(|l| l.starts_with("failed")));
    assert!(heard.iter().any(|l| l == "ready"), "{heard:?}");
    assert!(
        heard
            .iter()
            .any(|l| l.starts_with("failed") && l.contains("not this job's")),
        "{heard:?}"
    );
    assert!(
        !heard.iter().any(|l| l.starts_with("result")),
        "traced a foreign scene: {heard:?}"
    );
}

#[test]
fn cancelled_tasks_are_dropped_queued_or_half_traced() {
    use pb::coordinator_message::Msg;
    let scene = cornell_box().to_scene();
    let bytes = wire::encode_geometry(&scene.positions);
    let named = *blake3::hash(&bytes).as_bytes();
    // 400 clusters of 1000 rays: long enough on one thread that the cancels, sent right
    // behind the tasks, arrive while the first is traced and the second waits.
    let rays: Vec<clustrace_common::ray::Ray> = (0..400_000u32)
        .map(|i| {
            let k = clustrace_common::rng::PathKey::new(3, i, 0);
            clustrace_common::ray::Ray {
                origin: glam::Vec3::new(0.0, 1.0, 0.0),
                dir: glam::Vec3::new(k.uniform(0, 0) - 0.5, k.uniform(0, 1) - 0.5, 0.3).normalize(),
                t_max: f32::INFINITY,
            }
        })
        .collect();
    let task = |lease: u64, rays: &[clustrace_common::ray::Ray]| {
        Msg::Task(pb::Task {
            lease,
            attempt: 0,
            scene_hash: named.to_vec(),
            kind: pb::RayKind::Closest as i32,
            traversal: pb::Traversal::PerRay as i32,
            rays: wire::encode_rays(rays),
            cluster_sizes: vec![1000; rays.len() / 1000],
        })
    };
    let liar = Liar {
        served: bytes,
        named,
        on_ready: vec![
            task(1, &rays),
            task(2, &rays[..2000]),
            Msg::Cancel(pb::Cancel { lease: 2 }),
            Msg::Cancel(pb::Cancel { lease: 1 }),
            // Never held: ignored.
            Msg::Cancel(pb::Cancel { lease: 77 }),
        ],
        heard: Arc::default(),
    };
    let answers = |h: &[String]| h.iter().filter(|l| *l != "ready" && *l != "fetch").count();
    let answered = |h: &[String]| answers(h) >= 2;
    let (heard, stderr) = against(liar, answered);
    let started_one = heard
        .iter()
        .find_map(|l| l.strip_prefix("cancelled 1 after "))
        .and_then(|s| s.strip_suffix(" s"))
        .and_then(|s| s.parse::<f64>().ok());
    assert!(
        started_one.is_some_and(|s| s > 0.0),
        "the task being traced was not dropped: {heard:?}\n{stderr}"
    );
    assert!(
        heard.iter().any(|l| l.starts_with("cancelled 2 ")),
        "the queued task was not dropped: {heard:?}\n{stderr}"
    );
    assert!(
        !heard.iter().any(|l| l.starts_with("result")),
        "a cancelled task was answered with a result: {heard:?}"
    );
    assert_eq!(
        answers(&heard),
        2,
        "one answer per task, none for the unknown lease: {heard:?}"
    );
}
