//! The coordinator's server under abuse, on loopback: connections that stall before their
//! handshake or their hello are closed while the others are served; a full farm refuses
//! more workers by name; one connection cannot open more streams than its bound; wrong
//! tokens are rate-limited per address. Every wait is bounded.

use std::io::{ErrorKind, Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;

use clustrace_coordinator::farm::FarmConfig;
use clustrace_proto as pb;

use crate::farm_protocol::{TOKEN, client, hello, open, server};

fn addr(url: &str) -> String {
    url.trim_start_matches("http://").to_string()
}

/// Whether the server closed `s` within `within` (EOF or reset, not a read timeout).
fn closed_within(s: &mut TcpStream, within: Duration) -> bool {
    s.set_read_timeout(Some(within)).expect("timeout");
    let mut buf = [0u8; 256];
    loop {
        match s.read(&mut buf) {
            Ok(0) => return true,
            Ok(_) => continue, // the server's own preface or settings
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                return false;
            }
            Err(_) => return true,
        }
    }
}

#[test]
fn stalled_connections_are_closed_while_the_others_are_served() {
    let s = server(FarmConfig {
        handshake_timeout: Duration::from_secs(1),
        hello_timeout: Duration::from_secs(1),
        ..FarmConfig::default()
    });
    let a = addr(&s.url);
    // Twenty connections that say nothing, and five that send a few bytes of the HTTP/2
    // preface and stall.
    let mut silent: Vec<TcpStream> = (0..20)
        .map(|_| TcpStream::connect(&a).expect("connect"))
        .collect();
    let mut partial: Vec<TcpStream> = (0..5)
        .map(|_| {
            let mut c = TcpStream::connect(&a).expect("connect");
            c.write_all(b"PRI * HT").expect("write");
            c
        })
        .collect();
    s.rt.block_on(async {
        // Served meanwhile: the scene, whole.
        let mut c = client(&s.url, Some(TOKEN), 1 << 20).await;
        let req = pb::SceneRequest {
            scene_hash: s.farm.scene().hash.to_vec(),
        };
        let mut chunks = c.fetch_scene(req).await.expect("scene").into_inner();
        let mut bytes = Vec::new();
        while let Some(chunk) = chunks.message().await.expect("chunk") {
            bytes.extend_from_slice(&chunk.data);
        }
        assert_eq!(blake3::hash(&bytes).as_bytes(), &s.farm.scene().hash);
        // A work stream that never says hello is closed after the hello timeout.
        let (_tx, rx) = tokio::sync::mpsc::channel::<pb::WorkerMessage>(1);
        let e = tokio::time::timeout(Duration::from_secs(20), c.work(ReceiverStream::new(rx)))
            .await
            .expect("an answer within 20 s")
            .expect_err("closed");
        assert_eq!(e.code(), Code::DeadlineExceeded, "{e:?}");
        assert!(e.message().contains("no hello"), "{}", e.message());
        // Still served after it all.
        let e = c
            .fetch_scene(pb::SceneRequest {
                scene_hash: vec![1; 32],
            })
            .await
            .expect_err("unknown scene");
        assert_eq!(e.code(), Code::NotFound);
    });
    for (i, c) in silent.iter_mut().enumerate() {
        assert!(
            closed_within(c, Duration::from_secs(10)),
            "silent connection {i} still open"
        );
    }
    for (i, c) in partial.iter_mut().enumerate() {
        assert!(
            closed_within(c, Duration::from_secs(10)),
            "stalled connection {i} still open"
        );
    }
    assert!(
        s.farm.stats().workers.is_empty(),
        "no staller became a worker"
    );
}

#[test]
fn a_full_farm_refuses_more_workers_by_name() {
    let s = server(FarmConfig {
        max_workers: 2,
        ..FarmConfig::default()
    });
    s.rt.block_on(async {
        let mut c = client(&s.url, Some(TOKEN), 1 << 20).await;
        let first = open(&mut c, hello(pb::PROTOCOL_VERSION, "w1"))
            .await
            .expect("w1");
        let _second = open(&mut c, hello(pb::PROTOCOL_VERSION, "w2"))
            .await
            .expect("w2");
        let e = open(&mut c, hello(pb::PROTOCOL_VERSION, "w3"))
            .await
            .expect_err("the third is refused");
        assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
        assert!(
            e.message().contains("2 workers are connected"),
            "{}",
            e.message()
        );
        // One leaves: there is room again.
        drop(first);
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            match open(&mut c, hello(pb::PROTOCOL_VERSION, "w3")).await {
                Ok(_) => break,
                Err(e) if e.code() == Code::ResourceExhausted => {
                    assert!(Instant::now() < deadline, "the leaver's slot never freed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                Err(e) => panic!("{e:?}"),
            }
        }
    });
}

#[test]
fn one_connection_cannot_open_more_streams_than_its_bound() {
    let hello_timeout = Duration::from_secs(2);
    let s = server(FarmConfig {
        max_streams_per_connection: 2,
        hello_timeout,
        ..FarmConfig::default()
    });
    s.rt.block_on(async {
        let c = client(&s.url, Some(TOKEN), 1 << 20).await;
        let hash = s.farm.scene().hash.to_vec();
        let req = move || pb::SceneRequest {
            scene_hash: hash.clone(),
        };
        // Two streams that hold their slots until the hello timeout closes them: no slot
        // frees before `opened + hello_timeout`.
        let opened = Instant::now();
        let mut holders = Vec::new();
        for _ in 0..2 {
            let mut c = c.clone();
            holders.push(tokio::spawn(async move {
                let (_tx, rx) = tokio::sync::mpsc::channel::<pb::WorkerMessage>(1);
                let r = c.work(ReceiverStream::new(rx)).await;
                r.err().map(|e| e.code())
            }));
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        // A third call on the same connection waits for a free stream...
        let mut same = c.clone();
        let third_req = req.clone();
        let third = tokio::spawn(async move {
            let r = same.fetch_scene(third_req()).await;
            (r.is_ok(), Instant::now())
        });
        // ...while a call on another connection is served at once.
        let mut other = client(&s.url, Some(TOKEN), 1 << 20).await;
        other
            .fetch_scene(req())
            .await
            .expect("another connection is served");
        let (ok, third_at) = tokio::time::timeout(Duration::from_secs(20), third)
            .await
            .expect("the third call ends")
            .expect("task");
        assert!(ok, "the third call is served once a stream frees");
        for h in holders {
            assert_eq!(h.await.expect("task"), Some(Code::DeadlineExceeded));
        }
        // Measured against the server's timeout, not against when the holders' tasks saw
        // their streams end: the client may poll the third call's task before theirs.
        assert!(
            third_at >= opened + hello_timeout,
            "the third stream started before a slot was free ({:?} after the holders opened)",
            third_at - opened
        );
    });
}

#[test]
fn wrong_tokens_are_rate_limited_per_address() {
    let s = server(FarmConfig {
        max_failed_auth: 5,
        auth_window: Duration::from_secs(2),
        ..FarmConfig::default()
    });
    s.rt.block_on(async {
        let req = || pb::SceneRequest {
            scene_hash: s.farm.scene().hash.to_vec(),
        };
        let mut wrong = client(&s.url, Some("guess"), 1 << 20).await;
        for k in 0..5 {
            let e = wrong.fetch_scene(req()).await.expect_err("wrong token");
            assert_eq!(e.code(), Code::Unauthenticated, "attempt {k}: {e:?}");
        }
        let e = wrong.fetch_scene(req()).await.expect_err("locked out");
        assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
        assert!(
            e.message()
                .contains("too many calls with a wrong token from 127.0.0.1")
        );
        // Locked out: even the right token, until the window ends.
        let mut right = client(&s.url, Some(TOKEN), 1 << 20).await;
        let e = right.fetch_scene(req()).await.expect_err("still locked");
        assert_eq!(e.code(), Code::ResourceExhausted);
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            tokio::time::sleep(Duration::from_millis(200)).await;
            match right.fetch_scene(req()).await {
                Ok(_) => break,
                Err(e) if e.code() == Code::ResourceExhausted => {
                    assert!(Instant::now() < deadline, "never let back in");
                }
                Err(e) => panic!("{e:?}"),
            }
        }
    });
}

#[test]
fn serving_the_network_without_a_token_is_refused() {
    let dir = std::env::temp_dir().join(format!("clustrace-notoken-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let out = dir.join("x.exr");
    for listen in ["0.0.0.0:0", "[::]:0", "192.0.2.1:7878"] {
        let o = std::process::Command::new(clustrace_tests::binary("clustrace"))
            .arg("render")
            .arg(clustrace_tests::repo_root().join("scenes/cornell-box.gltf"))
            .arg("-o")
            .arg(&out)
            .args(["--listen", listen])
            .env_remove("CLUSTRACE_TOKEN")
            .output()
            .expect("run");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{listen}: {err}");
        assert!(err.contains("set --token"), "{listen}: {err}");
        assert!(!out.exists());
    }
    let _ = std::fs::remove_dir_all(&dir);
}
