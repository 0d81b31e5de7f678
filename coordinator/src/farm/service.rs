//! The coordinator's gRPC server: the `Work` stream of each worker, `FetchScene`, the token
//! check on every call (failures logged with the peer and rate-limited per address), message
//! size limits, bounds on streams per connection and on connected workers, timeouts for
//! connections that stall before their first byte or their hello, and the lease clock.

use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::mpsc;
use tokio_stream::wrappers::{TcpListenerStream, UnboundedReceiverStream};
use tokio_stream::{Stream, StreamExt};
use tonic::service::interceptor::InterceptedService;
use tonic::{Request, Response, Status, Streaming};

use clustrace_proto as pb;
use pb::farm_server::{Farm as FarmRpc, FarmServer};
use pb::worker_message::Msg as In;

use super::{Farm, Refusal, hex};
use deadline::HandshakeDeadline;

/// Addresses whose failed calls are remembered at most; beyond, the oldest windows go.
const MAX_TRACKED_PEERS: usize = 4096;

/// Checks the shared token of every call (`authorization: Bearer <token>`). An address
/// with `max_failed` failures in the current window is refused outright until it ends,
/// whatever token it sends, so a token cannot be guessed at network speed.
#[derive(Clone)]
pub struct Auth {
    token: Option<Arc<str>>,
    refused: Arc<AtomicU64>,
    max_failed: u32,
    window: Duration,
    /// Per address: the window's start and its failures.
    failures: Arc<Mutex<HashMap<IpAddr, (Instant, u32)>>>,
}

impl Auth {
    /// A check against `token` (`None`: every call passes), locking an address out after
    /// `max_failed` failures within `window`.
    pub fn new(token: Option<&str>, max_failed: u32, window: Duration) -> Auth {
        Auth {
            token: token.map(Arc::from),
            refused: Arc::new(AtomicU64::new(0)),
            max_failed,
            window,
            failures: Arc::new(Mutex::new(HashMap::new())),
        }
    }

    /// The failures of `ip` in its current window, after counting one more if `failed`.
    fn count(&self, ip: IpAddr, failed: bool, now: Instant) -> u32 {
        let mut map = self.failures.lock().unwrap_or_else(|e| e.into_inner());
        if map.len() >= MAX_TRACKED_PEERS && !map.contains_key(&ip) {
            map.retain(|_, (start, _)| now.duration_since(*start) < self.window);
            if map.len() >= MAX_TRACKED_PEERS {
                return 0; // flooded from everywhere: keep checking tokens, forget no one
            }
        }
        let entry = map.entry(ip).or_insert((now, 0));
        if now.duration_since(entry.0) >= self.window {
            *entry = (now, 0);
        }
        if failed {
            entry.1 += 1;
        }
        entry.1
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
        let ip = req.remote_addr().map(|a| a.ip());
        let now = Instant::now();
        if let Some(ip) = ip
            && self.count(ip, false, now) >= self.max_failed
        {
            return Err(Status::resource_exhausted(format!(
                "too many calls with a wrong token from {ip}: refused for up to {} s",
                self.window.as_secs()
            )));
        }
        let given = req
            .metadata()
            .get(pb::AUTH_HEADER)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        if given.is_some_and(|g| same_secret(g.as_bytes(), token.as_bytes())) {
            return Ok(req);
        }
        if let Some(ip) = ip {
            self.count(ip, true, now);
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
        let hello_timeout = self.farm.config().hello_timeout;
        let first = tokio::time::timeout(hello_timeout, inbound.message())
            .await
            .map_err(|_| {
                tracing::warn!("closed a stream from {peer}: no hello within {hello_timeout:?}");
                Status::deadline_exceeded(format!("no hello within {hello_timeout:?}"))
            })??;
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
        let id = match farm.register(&hello, peer, tx.clone()) {
            Ok(id) => id,
            Err(Refusal::Blocklisted) => {
                return Err(Status::permission_denied(format!(
                    "worker {} is blocklisted for this job",
                    hello.name
                )));
            }
            Err(Refusal::Full(max)) => {
                return Err(Status::resource_exhausted(format!(
                    "{max} workers are connected, the most this coordinator takes (--max-workers)"
                )));
            }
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
                        In::Cancelled(c) => farm.on_cancelled(id, &c),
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
    let auth = Auth::new(cfg.token.as_deref(), cfg.max_failed_auth, cfg.auth_window);
    let service = InterceptedService::new(service, auth);
    let mut builder = tonic::transport::Server::builder()
        .max_concurrent_streams(Some(cfg.max_streams_per_connection))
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
            TcpListenerStream::new(listener).map(move |conn| {
                conn.map(|c| {
                    let _ = c.set_nodelay(true);
                    HandshakeDeadline::new(c, cfg.handshake_timeout)
                })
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

mod deadline {
    //! A TCP stream that fails its reads if the peer has not sent the first
    //! [`HANDSHAKE_BYTES`] bytes (HTTP/2's client preface; a TLS ClientHello is longer) within a
    //! deadline of the accept: a client that connects and stalls (slowloris), or sends a few
    //! bytes and stalls, is closed then; the handshakes of HTTP/2 and TLS would wait for it
    //! forever. After them, HTTP/2 keepalive pings close a peer that stops answering.

    use std::io;
    use std::pin::Pin;
    use std::task::{Context, Poll};
    use std::time::Duration;

    use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
    use tokio::net::TcpStream;
    use tokio::time::Sleep;
    use tonic::transport::server::{Connected, TcpConnectInfo};

    /// Bytes the peer must send before the deadline: the length of HTTP/2's client preface.
    pub const HANDSHAKE_BYTES: usize = 24;

    /// `TcpStream` with a deadline for the peer's first bytes.
    pub struct HandshakeDeadline {
        inner: TcpStream,
        /// Until [`HANDSHAKE_BYTES`] have arrived.
        deadline: Option<Pin<Box<Sleep>>>,
        received: usize,
    }

    impl HandshakeDeadline {
        /// `inner`, closed unless its peer sends a byte within `timeout`.
        pub fn new(inner: TcpStream, timeout: Duration) -> HandshakeDeadline {
            HandshakeDeadline {
                inner,
                deadline: Some(Box::pin(tokio::time::sleep(timeout))),
                received: 0,
            }
        }
    }

    impl AsyncRead for HandshakeDeadline {
        fn poll_read(
            mut self: Pin<&mut Self>,
            cx: &mut Context<'_>,
            buf: &mut ReadBuf<'_>,
        ) -> Poll<io::Result<()>> {
            let before = buf.filled().len();
            let poll = Pin::new(&mut self.inner).poll_read(cx, buf);
            if let Poll::Ready(Ok(())) = &poll {
                self.received += buf.filled().len() - before;
                if self.received >= HANDSHAKE_BYTES {
                    self.deadline = None;
                }
            }
            if !matches!(poll, Poll::Ready(Err(_)))
                && let Some(deadline) = &mut self.deadline
                && deadline.as_mut().poll(cx).is_ready()
            {
                return Poll::Ready(Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    "the peer did not start its handshake before the timeout",
                )));
            }
            poll
        }
    }

    impl AsyncWrite for HandshakeDeadline {
        fn poll_write(
            mut self: Pin<&mut Self>,
            cx: &mut Context<'_>,
            buf: &[u8],
        ) -> Poll<io::Result<usize>> {
            Pin::new(&mut self.inner).poll_write(cx, buf)
        }

        fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
            Pin::new(&mut self.inner).poll_flush(cx)
        }

        fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
            Pin::new(&mut self.inner).poll_shutdown(cx)
        }

        fn poll_write_vectored(
            mut self: Pin<&mut Self>,
            cx: &mut Context<'_>,
            bufs: &[io::IoSlice<'_>],
        ) -> Poll<io::Result<usize>> {
            Pin::new(&mut self.inner).poll_write_vectored(cx, bufs)
        }

        fn is_write_vectored(&self) -> bool {
            self.inner.is_write_vectored()
        }
    }

    impl Connected for HandshakeDeadline {
        type ConnectInfo = TcpConnectInfo;

        fn connect_info(&self) -> Self::ConnectInfo {
            self.inner.connect_info()
        }
    }
}
