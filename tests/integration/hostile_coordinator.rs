//! The real worker binary against a coordinator that lies: scene bytes that do not hash to
//! the hash it named are refused (no ready, nothing built from them), and a task for a scene
//! the worker did not fetch and verify is refused (a failure, never a result). The fake
//! coordinator is a hand-written gRPC server on loopback.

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
    /// A task it sends once the worker is ready.
    task: Option<pb::Task>,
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
        let task = self.task.clone();
        tokio::spawn(async move {
            while let Ok(Some(m)) = inbound.message().await {
                let line = match m.msg {
                    Some(In::Ready(_)) => {
                        if let Some(t) = &task {
                            let _ = tx.send(Ok(pb::CoordinatorMessage {
                                msg: Some(pb::coordinator_message::Msg::Task(t.clone())),
                            }));
                        }
                        "ready".to_string()
                    }
                    Some(In::Failed(f)) => format!("failed: {}", f.reason),
                    Some(In::Result(_)) => "result".to_string(),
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
        task: None,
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
        task: Some(task),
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
        !heard.iter().any(|l| l == "result"),
        "traced a foreign scene: {heard:?}"
    );
}
