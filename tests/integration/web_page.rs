//! The coordinator's web page (`--http`) during a farm render: loaded in headless Chromium
//! (Debian's package, installed by .ci/run; the test skips with a message without it), which
//! must show the image and the worker table; the PNG and the Prometheus metrics fetched
//! directly. The screenshot is kept as a test artefact: `target/test-artefacts/web-page.png`.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use clustrace_tests::{binary, repo_root};

/// GETs `path` from `addr`; (status code, body).
fn get(addr: &str, path: &str) -> (u32, Vec<u8>) {
    let mut s = TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(10)))
        .expect("timeout");
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .expect("send");
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).expect("read");
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("end of headers");
    let head = String::from_utf8_lossy(&raw[..split]).into_owned();
    let code = head
        .split(' ')
        .nth(1)
        .and_then(|c| c.parse().ok())
        .expect("status");
    let mut body = raw[split + 4..].to_vec();
    if head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        body = dechunk(&body);
    }
    (code, body)
}

fn dechunk(mut b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let line_end = b.windows(2).position(|w| w == b"\r\n").expect("chunk size");
        let size = usize::from_str_radix(std::str::from_utf8(&b[..line_end]).expect("hex"), 16)
            .expect("size");
        if size == 0 {
            return out;
        }
        out.extend_from_slice(&b[line_end + 2..line_end + 2 + size]);
        b = &b[line_end + 4 + size..];
    }
}

fn chromium() -> Option<PathBuf> {
    ["chromium", "chromium-browser", "google-chrome"]
        .into_iter()
        .find_map(|name| {
            let out = Command::new("which").arg(name).output().ok()?;
            out.status
                .success()
                .then(|| PathBuf::from(String::from_utf8_lossy(&out.stdout).trim()))
        })
}

/// The render, stopped with SIGTERM (a clean farm shutdown) when dropped.
struct Render(Child);

impl Drop for Render {
    fn drop(&mut self) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.0.id().to_string()])
            .status();
        let deadline = Instant::now() + Duration::from_secs(20);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn the_web_page_shows_the_image_and_the_workers_during_a_render() {
    let Some(chromium) = chromium() else {
        eprintln!("skipped: no chromium (apt-get install chromium; .ci/run does)");
        return;
    };
    let dir = std::env::temp_dir().join(format!("clustrace-web-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    // Long enough (minutes) to be running whatever the machine; stopped by SIGTERM at the end.
    let mut child = Command::new(binary("clustrace"))
        .arg("render")
        .arg(repo_root().join("scenes/cornell-box.gltf"))
        .arg("-o")
        .arg(dir.join("web.exr"))
        .args(["--width", "128", "--height", "96", "--spp", "65536"])
        .args([
            "--paths-in-flight",
            "12288",
            "--workers",
            "1",
            "--worker-threads",
            "1",
        ])
        .args(["--threads", "1", "--http", "127.0.0.1:0"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start clustrace");
    let stderr = child.stderr.take().expect("stderr");
    let render = Render(child);
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if let Some(rest) = line.split("web page on http://").nth(1) {
                let _ = tx.send(rest.trim_end_matches('/').to_string());
            }
        }
    });
    let addr = rx
        .recv_timeout(Duration::from_secs(60))
        .expect("the coordinator names its web page");

    // Wait for the first pass and a worker that has returned results.
    let deadline = Instant::now() + Duration::from_secs(120);
    let status = loop {
        let (code, body) = get(&addr, "/status.json");
        assert_eq!(code, 200);
        let s: serde_json::Value = serde_json::from_slice(&body).expect("json");
        let worked = s["workers"]
            .as_array()
            .is_some_and(|w| w.iter().any(|w| w["rays"].as_u64() > Some(0)));
        if s["passes"].as_u64() >= Some(1) && worked {
            break s;
        }
        assert!(Instant::now() < deadline, "no pass within two minutes: {s}");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(status["state"], "rendering");
    assert_eq!(status["width"], 128);
    assert!(status["depths"].as_array().is_some_and(|d| d.len() >= 2));

    let (code, png) = get(&addr, "/image.png");
    assert_eq!(code, 200);
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "a PNG");
    let be32 = |i: usize| u32::from_be_bytes(png[i..i + 4].try_into().expect("4 bytes"));
    assert_eq!((be32(16), be32(20)), (128, 96), "IHDR size");

    let (code, metrics) = get(&addr, "/metrics");
    assert_eq!(code, 200);
    let metrics = String::from_utf8(metrics).expect("utf-8");
    for line in metrics.lines().filter(|l| !l.starts_with('#')) {
        let (name, value) = line.rsplit_once(' ').expect("name value");
        assert!(name.starts_with("clustrace_"), "{line}");
        value.parse::<f64>().expect("a number");
    }
    let worker_rays = metrics
        .lines()
        .find(|l| l.starts_with("clustrace_worker_rays_total{worker=\"0\",name=\"local-0\"}"))
        .and_then(|l| l.rsplit_once(' '))
        .and_then(|(_, v)| v.parse::<f64>().ok())
        .expect("the worker's rays");
    assert!(worker_rays > 0.0, "{metrics}");
    for name in [
        "clustrace_rays_traced_total",
        "clustrace_farm_tasks_total",
        "clustrace_farm_lease_expiries_total",
        "clustrace_farm_bytes_sent_total",
        "clustrace_worker_rays_per_second",
    ] {
        assert!(metrics.contains(&format!("\n{name}")), "{name} missing");
    }

    // The page in a real browser: its DOM after load, and a screenshot.
    let url = format!("http://{addr}/");
    let browser = |extra: &[&str]| {
        let out = Command::new(&chromium)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--hide-scrollbars",
            ])
            .arg(format!("--user-data-dir={}", dir.join("profile").display()))
            .args(["--window-size=1000,1000", "--virtual-time-budget=3000"])
            .args(extra)
            .arg(&url)
            .output()
            .expect("run chromium");
        assert!(
            out.status.success(),
            "chromium: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        out
    };
    let dom = String::from_utf8_lossy(&browser(&["--dump-dom"]).stdout).into_owned();
    assert!(dom.contains("<table id=\"workers\">"), "{dom}");
    assert!(
        dom.contains("<td>local-0</td>"),
        "the worker is listed: {dom}"
    );
    assert!(
        dom.contains("data-loaded=\"128\""),
        "the image loaded in the browser: {dom}"
    );
    assert!(dom.contains("<table id=\"depths\">"));
    let artefacts = repo_root().join("target/test-artefacts");
    std::fs::create_dir_all(&artefacts).expect("artefacts dir");
    let shot = artefacts.join("web-page.png");
    let _ = std::fs::remove_file(&shot);
    browser(&[&format!("--screenshot={}", shot.display())]);
    let bytes = std::fs::read(&shot).expect("screenshot");
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "the screenshot is a PNG");
    eprintln!("screenshot: {}", shot.display());
    drop(render);
    let _ = std::fs::remove_dir_all(&dir);
}
