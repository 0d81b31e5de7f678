//! The coordinator's gRPC server: the `Work` stream of each worker, `FetchScene`, the token
//! check on every call, message size limits, and the lease clock.

use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::mpsc;
use tokio_stream::wrappers::{TcpListenerStream, UnboundedReceiverStream};
use tokio_stream::{Stream, StreamExt};
use tonic::service::interceptor::InterceptedService;
use tonic::{Request, Response, Status, Streaming};

use clustrace_proto as pb;
use pb::farm_server::{Farm as FarmRpc, FarmServer};
use pb::worker_message::Msg as In;

use super::{Farm, hex};

/// Seconds a new stream may take to say hello before it is closed (a connection that says
/// nothing holds no lease and gets no work, but must not hold a slot forever).
const HELLO_TIMEOUT: Duration = Duration::from_secs(10);

/// Checks the shared token of every call (`authorization: Bearer <token>`).
#[derive(Clone)]
pub struct Auth {
    token: Option<Arc<str>>,
    refused: Arc<AtomicU64>,
}

impl Auth {
    /// A check against `token` (`None`: every call passes).
    pub fn new(token: Option<&str>) -> Auth {
        Auth {
            token: token.map(Arc::from),
            refused: Arc::new(AtomicU64::new(0)),
        }
    }
}

/// Compares without an early exit, so the time taken does not tell how much matched.
fn same_secret(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(token) = &self.token else {
            return Ok(req);
        };
        let given = req
            .metadata()
            .get(pb::AUTH_HEADER)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        if given.is_some_and(|g| same_secret(g.as_bytes(), token.as_bytes())) {
            return Ok(req);
        }
        let n = self.refused.fetch_add(1, Ordering::Relaxed) + 1;
        // Logged with the peer, but rate-limited: the first ten, then powers of two.
        if n <= 10 || n.is_power_of_two() {
            let peer = req
                .remote_addr()
                .map_or_else(|| "unknown peer".to_string(), |a| a.to_string());
            tracing::warn!(
                "refused a call from {peer}: wrong or missing token ({n} refused so far)"
            );
        }
        Err(Status::unauthenticated(
            "wrong or missing token (set --token or CLUSTRACE_TOKEN to the coordinator's)",
        ))
    }
}

/// The service over one farm.
pub struct FarmService {
    farm: Arc<Farm>,
}

type Outbound = Pin<Box<dyn Stream<Item = Result<pb::CoordinatorMessage, Status>> + Send>>;
type Chunks = Pin<Box<dyn Stream<Item = Result<pb::SceneChunk, Status>> + Send>>;

#[tonic::async_trait]
impl FarmRpc for FarmService {
    type WorkStream = Outbound;
    type FetchSceneStream = Chunks;

    async fn work(
        &self,
        req: Request<Streaming<pb::WorkerMessage>>,
    ) -> Result<Response<Outbound>, Status> {
        let peer = req
            .remote_addr()
            .map_or_else(|| "unknown".to_string(), |a| a.to_string());
        let mut inbound = req.into_inner();
        let first = tokio::time::timeout(HELLO_TIMEOUT, inbound.message())
            .await
            .map_err(|_| Status::deadline_exceeded("no hello within 10 s"))??;
        let Some(pb::WorkerMessage {
            msg: Some(In::Hello(hello)),
        }) = first
        else {
            return Err(Status::invalid_argument(
                "the first message must be a hello",
            ));
        };
        if hello.protocol_version != pb::PROTOCOL_VERSION {
            tracing::warn!(
                "refused worker {} at {peer}: protocol {} (this coordinator speaks {})",
                hello.name,
                hello.protocol_version,
                pb::PROTOCOL_VERSION
            );
            return Err(Status::failed_precondition(format!(
                "worker protocol version {} is not this coordinator's {} (worker {}, coordinator {})",
                hello.protocol_version,
                pb::PROTOCOL_VERSION,
                hello.worker_version,
                env!("CARGO_PKG_VERSION")
            )));
        }
        let (tx, rx) = mpsc::unbounded_channel();
        let farm = self.farm.clone();
        let Some(id) = farm.register(&hello, peer, tx.clone()) else {
            return Err(Status::permission_denied(format!(
                "worker {} is blocklisted for this job",
                hello.name
            )));
        };
        let scene = farm.scene();
        let _ = tx.send(Ok(pb::CoordinatorMessage {
            msg: Some(pb::coordinator_message::Msg::Welcome(pb::Welcome {
                protocol_version: pb::PROTOCOL_VERSION,
                worker_id: id,
                scene_hash: scene.hash.to_vec(),
                scene_bytes: scene.bytes.len() as u64,
                max_message_bytes: farm.config().max_message_bytes as u64,
            })),
        }));
        tokio::spawn(async move {
            let how = loop {
                match inbound.message().await {
                    Ok(Some(pb::WorkerMessage { msg: Some(msg) })) => match msg {
                        In::Ready(r) => farm.on_ready(id, &r),
                        In::Result(r) => farm.on_result(id, r),
                        In::Failed(f) => farm.on_failed(id, &f),
                        In::Leaving(_) => farm.on_leaving(id),
                        In::Hello(_) => {
                            let _ = tx.send(Err(Status::invalid_argument("a second hello")));
                            break "disconnected";
                        }
                    },
                    Ok(Some(pb::WorkerMessage { msg: None })) => {}
                    Ok(None) => break "left",
                    Err(e) => {
                        tracing::warn!("worker {id}: stream broke: {}", e.message());
                        break "disconnected";
                    }
                }
            };
            farm.on_disconnect(id, how);
        });
        Ok(Response::new(Box::pin(UnboundedReceiverStream::new(rx))))
    }

    async fn fetch_scene(
        &self,
        req: Request<pb::SceneRequest>,
    ) -> Result<Response<Chunks>, Status> {
        let want = req.into_inner().scene_hash;
        let scene = self.farm.scene();
        if want != scene.hash {
            return Err(Status::not_found(format!(
                "no scene with hash {} (this job's scene is {})",
                hex(&want),
                hex(&scene.hash)
            )));
        }
        let total = scene.bytes.len() as u64;
        let farm = self.farm.clone();
        let chunks = (0..scene.bytes.len())
            .step_by(pb::SCENE_CHUNK_BYTES)
            .map(move |offset| {
                let bytes = &farm.scene().bytes;
                let end = (offset + pb::SCENE_CHUNK_BYTES).min(bytes.len());
                farm.note_scene_sent((end - offset) as u64);
                Ok(pb::SceneChunk {
                    offset: offset as u64,
                    data: bytes[offset..end].to_vec(),
                    total,
                })
            });
        Ok(Response::new(Box::pin(tokio_stream::iter(chunks))))
    }
}

/// TLS identity of the server: PEM certificate chain and key.
pub struct TlsFiles {
    /// Certificate chain (PEM).
    pub cert: Vec<u8>,
    /// Private key (PEM).
    pub key: Vec<u8>,
}

/// Serves `farm` on `listener` until `shutdown` resolves; also runs the lease clock.
pub async fn serve(
    farm: Arc<Farm>,
    listener: tokio::net::TcpListener,
    tls: Option<TlsFiles>,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    let cfg = farm.config().clone();
    let clock = {
        let farm = farm.clone();
        let tick = (cfg.lease_timeout / 4).clamp(Duration::from_millis(20), Duration::from_secs(1));
        tokio::spawn(async move {
            let mut interval = tokio::time::interval(tick);
            loop {
                interval.tick().await;
                farm.expire_leases(Instant::now());
            }
        })
    };
    let service = FarmServer::new(FarmService { farm })
        .max_decoding_message_size(cfg.max_message_bytes)
        .max_encoding_message_size(cfg.max_message_bytes);
    let service = InterceptedService::new(service, Auth::new(cfg.token.as_deref()));
    let mut builder = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(Duration::from_secs(5)))
        .http2_keepalive_timeout(Some(Duration::from_secs(10)))
        // Tasks are hundreds of kilobytes: HTTP/2's default 64 KiB windows would stall
        // every message on window updates.
        .initial_stream_window_size(Some(pb::STREAM_WINDOW_BYTES))
        .initial_connection_window_size(Some(pb::CONNECTION_WINDOW_BYTES));
    if let Some(tls) = tls {
        builder = builder.tls_config(
            tonic::transport::ServerTlsConfig::new()
                .identity(tonic::transport::Identity::from_pem(tls.cert, tls.key)),
        )?;
    }
    let result = builder
        .add_service(service)
        .serve_with_incoming_shutdown(
            TcpListenerStream::new(listener).map(|conn| {
                if let Ok(c) = &conn {
                    let _ = c.set_nodelay(true);
                }
                conn
            }),
            shutdown,
        )
        .await;
    clock.abort();
    result
}

/// Binds `addr` (port 0 picks a free port); returns the listener and its address.
pub async fn bind(addr: &str) -> std::io::Result<(tokio::net::TcpListener, SocketAddr)> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let local = listener.local_addr()?;
    Ok((listener, local))
}
