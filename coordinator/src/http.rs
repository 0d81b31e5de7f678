//! The render's web page (`render --http ADDR`), served by the coordinator while it renders:
//!
//! | path           | what                                                                |
//! |----------------|---------------------------------------------------------------------|
//! | `/`            | the page: the image so far, progress, the workers, the cluster-size  |
//! |                | histogram per depth; complete as served, refreshed by script         |
//! | `/image.png`   | the image so far, 8-bit sRGB                                        |
//! | `/status.json` | everything the page shows, as JSON                                  |
//! | `/metrics`     | Prometheus text metrics: paths, passes, rays, tasks, lease expiries, |
//! |                | bytes, and per worker rays, tasks, failures and rays/s              |
//!
//! The server runs on its own thread and runtime, apart from the render and the farm; what
//! it shows is a snapshot the render's observer leaves after every pass and depth. It only
//! reads: nothing it serves can change a sample.

use std::fmt::Write as _;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Instant;

use anyhow::{Context, Result};
use axum::Router;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use serde_json::{Value, json};

use clustrace_common::film::{self, Film};

use crate::farm::{Farm, FarmStats};
use crate::render::{DepthDone, Observer, PassDone, Position};

/// What the page says about the job, fixed at its start.
#[derive(Clone, Debug)]
pub struct JobInfo {
    /// The scene file.
    pub scene: String,
    /// Resolution.
    pub width: u32,
    /// Resolution.
    pub height: u32,
    /// Samples per pixel.
    pub spp: u32,
    /// The render loop.
    pub mode: String,
    /// Paths in all.
    pub total: u64,
}

/// The state of the render as the page shows it: updated by the observer, read by the
/// server.
pub struct Live {
    job: JobInfo,
    start: Instant,
    farm: Arc<OnceLock<Arc<Farm>>>,
    state: Mutex<Snapshot>,
}

#[derive(Default)]
struct Snapshot {
    done: u64,
    passes: u64,
    rays: u64,
    elapsed_s: f64,
    resumed_at: u64,
    current: Option<DepthDone>,
    /// Per depth: closest rays, shadow rays, clusters, cluster-size histogram.
    depths: Vec<(u64, u64, u64, Vec<u64>)>,
    finished: bool,
    /// The image after the last pass, and its PNG once encoded.
    pixels: Option<Arc<Vec<[f32; 4]>>>,
    png: Option<Arc<Vec<u8>>>,
}

impl Live {
    /// The live state of a job; `farm` is filled once the job's farm exists (if it has one).
    pub fn new(job: JobInfo, farm: Arc<OnceLock<Arc<Farm>>>) -> Arc<Live> {
        Arc::new(Live {
            job,
            start: Instant::now(),
            farm,
            state: Mutex::new(Snapshot::default()),
        })
    }

    fn snapshot(&self) -> std::sync::MutexGuard<'_, Snapshot> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn farm_stats(&self) -> Option<FarmStats> {
        self.farm.get().map(|f| f.stats())
    }

    /// Everything the page shows.
    pub fn status(&self) -> Value {
        let farm = self.farm_stats();
        let s = self.snapshot();
        let job = &self.job;
        let fresh = s.done.saturating_sub(s.resumed_at);
        let eta = (fresh > 0 && !s.finished)
            .then(|| s.elapsed_s * job.total.saturating_sub(s.done) as f64 / fresh as f64);
        let since_start = self.start.elapsed().as_secs_f64();
        let workers: Vec<Value> = farm
            .iter()
            .flat_map(|f| &f.workers)
            .map(|w| {
                let up = (since_start - w.ready_at_s).max(1e-9);
                json!({
                    "id": w.id, "name": w.name, "peer": w.peer, "threads": w.threads,
                    "state": w.state, "tasks": w.tasks, "rays": w.rays,
                    "rays_per_s": w.rays as f64 / up,
                    "failures": w.rejected + w.failed, "lease_expiries": w.lease_expiries,
                    "blocklisted": w.blocklisted,
                })
            })
            .collect();
        let depths: Vec<Value> = s
            .depths
            .iter()
            .enumerate()
            .map(|(d, (rays, shadow, clusters, sizes))| {
                json!({"depth": d, "rays": rays, "shadow_rays": shadow, "clusters": clusters,
                       "cluster_sizes": sizes})
            })
            .collect();
        json!({
            "scene": job.scene, "width": job.width, "height": job.height, "spp": job.spp,
            "mode": job.mode,
            "state": if s.finished { "done" } else { "rendering" },
            "paths_done": s.done, "paths_total": job.total,
            "percent": 100.0 * s.done as f64 / job.total.max(1) as f64,
            "passes": s.passes, "rays": s.rays,
            "rays_per_s": s.rays as f64 / s.elapsed_s.max(1e-9),
            "elapsed_s": s.elapsed_s, "eta_s": eta,
            "current": s.current.map(|c| json!({"pass": c.pass, "depth": c.depth,
                                                "max_depth": c.max_depth})),
            "depths": depths,
            "farm": farm.is_some(),
            "workers": workers,
            "farm_totals": farm.map(|f| serde_json::to_value(f.totals).unwrap_or(Value::Null)),
        })
    }

    /// The image so far as PNG bytes (`None` before the first pass), encoded once per pass.
    fn png(&self) -> Result<Option<Arc<Vec<u8>>>> {
        let pixels = {
            let s = self.snapshot();
            if let Some(png) = &s.png {
                return Ok(Some(png.clone()));
            }
            let Some(pixels) = s.pixels.clone() else {
                return Ok(None);
            };
            pixels
        };
        let png = Arc::new(
            film::encode_png(self.job.width, self.job.height, &pixels)
                .map_err(anyhow::Error::msg)?,
        );
        let mut s = self.snapshot();
        if s.pixels.as_ref().is_some_and(|p| Arc::ptr_eq(p, &pixels)) {
            s.png = Some(png.clone());
        }
        Ok(Some(png))
    }

    /// Prometheus text exposition of the job's counters.
    pub fn metrics(&self) -> String {
        let farm = self.farm_stats();
        let s = self.snapshot();
        let mut out = String::new();
        let mut metric = |name: &str, kind: &str, help: &str, samples: &[(String, f64)]| {
            let _ = writeln!(out, "# HELP clustrace_{name} {help}");
            let _ = writeln!(out, "# TYPE clustrace_{name} {kind}");
            for (labels, v) in samples {
                let _ = writeln!(out, "clustrace_{name}{labels} {v}");
            }
        };
        let one = |v: f64| vec![(String::new(), v)];
        metric(
            "paths_done",
            "gauge",
            "Paths in the film.",
            &one(s.done as f64),
        );
        metric(
            "paths_total",
            "gauge",
            "Paths of the job.",
            &one(self.job.total as f64),
        );
        metric(
            "passes_total",
            "counter",
            "Passes added to the film.",
            &one(s.passes as f64),
        );
        metric(
            "rays_traced_total",
            "counter",
            "Closest-hit and shadow rays traced by this run.",
            &one(s.rays as f64),
        );
        metric(
            "rays_per_second",
            "gauge",
            "Rays traced per second of this run.",
            &one(s.rays as f64 / s.elapsed_s.max(1e-9)),
        );
        metric(
            "render_done",
            "gauge",
            "1 once the render is complete.",
            &one(f64::from(u8::from(s.finished))),
        );
        drop(s);
        let Some(farm) = farm else {
            return out;
        };
        let t = &farm.totals;
        for (name, help, v) in [
            ("farm_tasks_total", "Tasks created.", t.tasks),
            (
                "farm_dispatches_total",
                "Tasks sent, retries and backups included.",
                t.dispatches,
            ),
            (
                "farm_requeued_total",
                "Tasks put back in the queue.",
                t.requeued,
            ),
            (
                "farm_lease_expiries_total",
                "Leases that expired.",
                t.lease_expiries,
            ),
            (
                "farm_rejected_total",
                "Results rejected by the checks.",
                t.rejected,
            ),
            (
                "farm_late_or_duplicate_total",
                "Results a backup made useless.",
                t.late_or_duplicate,
            ),
            (
                "farm_backups_total",
                "Backup leases for straggling tasks.",
                t.backups,
            ),
            (
                "farm_cancels_total",
                "Cancels sent for leases made useless.",
                t.cancels,
            ),
            (
                "farm_cancelled_total",
                "Leases the workers dropped on a cancel.",
                t.cancelled,
            ),
            ("farm_rays_total", "Rays in accepted results.", t.rays),
            (
                "farm_bytes_sent_total",
                "Task message bytes sent.",
                t.bytes_out,
            ),
            (
                "farm_bytes_received_total",
                "Result message bytes received.",
                t.bytes_in,
            ),
            (
                "farm_scene_bytes_sent_total",
                "Scene bytes streamed to workers.",
                t.scene_bytes_sent,
            ),
        ] {
            metric(name, "counter", help, &one(v as f64));
        }
        let connected = farm
            .workers
            .iter()
            .filter(|w| w.state == "connected")
            .count();
        metric(
            "workers_connected",
            "gauge",
            "Workers connected now.",
            &one(connected as f64),
        );
        let since_start = self.start.elapsed().as_secs_f64();
        let per_worker = |f: &dyn Fn(&crate::farm::WorkerStats) -> f64| -> Vec<(String, f64)> {
            farm.workers
                .iter()
                .map(|w| {
                    let labels =
                        format!("{{worker=\"{}\",name=\"{}\"}}", w.id, escape_label(&w.name));
                    (labels, f(w))
                })
                .collect()
        };
        metric(
            "worker_rays_total",
            "counter",
            "Rays in the worker's accepted results.",
            &per_worker(&|w| w.rays as f64),
        );
        metric(
            "worker_rays_per_second",
            "gauge",
            "The worker's accepted rays per second since it was ready.",
            &per_worker(&|w| w.rays as f64 / (since_start - w.ready_at_s).max(1e-9)),
        );
        metric(
            "worker_tasks_total",
            "counter",
            "The worker's accepted tasks.",
            &per_worker(&|w| w.tasks as f64),
        );
        metric(
            "worker_failures_total",
            "counter",
            "The worker's rejected and failed tasks.",
            &per_worker(&|w| (w.rejected + w.failed) as f64),
        );
        metric(
            "worker_lease_expiries_total",
            "counter",
            "The worker's leases that expired.",
            &per_worker(&|w| w.lease_expiries as f64),
        );
        metric(
            "worker_bytes_sent_total",
            "counter",
            "Task message bytes sent to the worker.",
            &per_worker(&|w| w.bytes_out as f64),
        );
        out
    }
}

/// A Prometheus label value with `\`, `"` and newlines escaped.
fn escape_label(s: &str) -> String {
    s.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

impl Observer for Live {
    fn depth_done(&self, d: &DepthDone) {
        self.snapshot().current = Some(*d);
    }

    fn pass_done(&self, p: &PassDone, film: &Film, _position: &Position) {
        let pixels = Arc::new(film.pixels());
        let depths = p
            .stats
            .depths
            .iter()
            .map(|d| {
                (
                    d.closest.rays,
                    d.shadow.rays,
                    d.closest.clusters,
                    d.closest.cluster_sizes.counts.clone(),
                )
            })
            .collect();
        let mut s = self.snapshot();
        s.done = p.done;
        s.passes = p.pass + 1;
        s.rays = p.rays;
        s.elapsed_s = p.elapsed_s;
        s.resumed_at = p.resumed_at;
        s.depths = depths;
        s.pixels = Some(pixels);
        s.png = None;
    }

    fn finished(&self, film: &Film) {
        let pixels = Arc::new(film.pixels());
        let mut s = self.snapshot();
        s.finished = true;
        s.done = self.job.total.max(s.done);
        s.current = None;
        s.pixels = Some(pixels);
        s.png = None;
    }
}

/// Binds `addr` now (so a taken port fails before any work) and serves the page from a
/// thread of its own until the process exits; returns the bound address.
pub fn serve(addr: &str, live: Arc<Live>) -> Result<SocketAddr> {
    let listener = std::net::TcpListener::bind(addr)
        .with_context(|| format!("--http: cannot listen on {addr}"))?;
    listener
        .set_nonblocking(true)
        .context("--http: cannot set up the listener")?;
    let local = listener.local_addr().context("--http: no local address")?;
    let app = Router::new()
        .route("/", get(page))
        .route("/image.png", get(image))
        .route("/status.json", get(status))
        .route("/metrics", get(metrics))
        .with_state(live);
    std::thread::Builder::new()
        .name("http".into())
        .spawn(move || {
            let rt = match tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            {
                Ok(rt) => rt,
                Err(e) => return tracing::error!("--http: cannot start its runtime: {e}"),
            };
            rt.block_on(async move {
                match tokio::net::TcpListener::from_std(listener) {
                    Ok(l) => {
                        if let Err(e) = axum::serve(l, app).await {
                            tracing::error!("--http: the server stopped: {e}");
                        }
                    }
                    Err(e) => tracing::error!("--http: cannot use the listener: {e}"),
                }
            });
        })
        .context("--http: cannot start its thread")?;
    Ok(local)
}

async fn status(State(live): State<Arc<Live>>) -> impl IntoResponse {
    axum::Json(live.status())
}

async fn metrics(State(live): State<Arc<Live>>) -> impl IntoResponse {
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        live.metrics(),
    )
}

async fn image(State(live): State<Arc<Live>>) -> Response {
    match live.png() {
        Ok(Some(png)) => (
            [
                (header::CONTENT_TYPE, "image/png"),
                (header::CACHE_CONTROL, "no-store"),
            ],
            png.as_ref().clone(),
        )
            .into_response(),
        Ok(None) => (StatusCode::SERVICE_UNAVAILABLE, "no pass finished yet").into_response(),
        Err(e) => (StatusCode::INTERNAL_SERVER_ERROR, format!("{e:#}")).into_response(),
    }
}

/// Text safe inside HTML.
fn escape_html(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

async fn page(State(live): State<Arc<Live>>) -> Html<String> {
    Html(render_page(&live.status()))
}

/// The page for `status`: complete as served (a reader without script sees it all), with a
/// script that refreshes it from `/status.json` every second.
fn render_page(status: &Value) -> String {
    let text = |v: &Value| escape_html(&v.as_str().map_or_else(|| v.to_string(), String::from));
    let mut workers = String::new();
    for w in status["workers"].as_array().into_iter().flatten() {
        let _ = write!(
            workers,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.3}</td><td>{}</td><td>{}</td></tr>",
            text(&w["id"]),
            text(&w["name"]),
            text(&w["peer"]),
            text(&w["state"]),
            text(&w["threads"]),
            text(&w["tasks"]),
            w["rays_per_s"].as_f64().unwrap_or(0.0) / 1e6,
            text(&w["failures"]),
            text(&w["lease_expiries"]),
        );
    }
    if workers.is_empty() {
        workers = "<tr><td colspan=\"9\">in process: no farm workers</td></tr>".into();
    }
    let mut depths = String::new();
    for d in status["depths"].as_array().into_iter().flatten() {
        let sizes: Vec<String> = d["cluster_sizes"]
            .as_array()
            .into_iter()
            .flatten()
            .enumerate()
            .filter(|(_, c)| c.as_u64() != Some(0))
            .map(|(i, c)| format!("{}: {}", 1u64 << i, text(c)))
            .collect();
        let _ = write!(
            depths,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            text(&d["depth"]),
            text(&d["rays"]),
            text(&d["shadow_rays"]),
            text(&d["clusters"]),
            escape_html(&sizes.join(", "))
        );
    }
    let eta = status["eta_s"]
        .as_f64()
        .map_or_else(|| "-".into(), crate::progress::human_duration);
    format!(
        r##"<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>clustrace: {scene}</title>
<style>
body {{ font: 14px system-ui, sans-serif; margin: 1.5em; background: #1e1e1e; color: #ddd; }}
table {{ border-collapse: collapse; margin: 0.5em 0 1.5em; }}
td, th {{ border: 1px solid #555; padding: 2px 8px; text-align: right; }}
img {{ image-rendering: pixelated; border: 1px solid #555; max-width: 100%; }}
progress {{ width: 30em; }}
a {{ color: #8cf; }}
</style></head>
<body>
<h1>clustrace: <span id="scene">{scene}</span></h1>
<p>{width}×{height}, {spp} spp, {mode} mode: <span id="state">{state}</span></p>
<p><progress id="progress" max="100" value="{percent:.1}"></progress>
<span id="summary">{done} of {total} paths ({percent:.1} %), pass {passes}, {mrays:.2} M rays/s, eta {eta}</span></p>
<img id="image" src="/image.png?pass={passes}" width="{width}" height="{height}" alt="the image so far"
     onload="this.dataset.loaded = this.naturalWidth">
<h2>Workers</h2>
<table id="workers"><thead><tr><th>id</th><th>name</th><th>peer</th><th>state</th><th>threads</th>
<th>tasks</th><th>M rays/s</th><th>failures</th><th>lease expiries</th></tr></thead>
<tbody>{workers}</tbody></table>
<h2>Depths and cluster sizes</h2>
<table id="depths"><thead><tr><th>depth</th><th>rays</th><th>shadow rays</th><th>clusters</th>
<th>clusters by size (≥ size: count)</th></tr></thead><tbody>{depths}</tbody></table>
<p><a href="/metrics">metrics</a> · <a href="/status.json">status.json</a></p>
<script>
let shownPass = {passes};
function duration(s) {{
  s = Math.round(s);
  if (s < 60) return s + "s";
  if (s < 3600) return Math.floor(s / 60) + "m" + String(s % 60).padStart(2, "0") + "s";
  return Math.floor(s / 3600) + "h" + String(Math.floor(s % 3600 / 60)).padStart(2, "0") + "m";
}}
async function refresh() {{
  try {{
    const s = await (await fetch("/status.json", {{cache: "no-store"}})).json();
    document.getElementById("state").textContent = s.state;
    document.getElementById("progress").value = s.percent;
    const eta = s.eta_s == null ? "-" : duration(s.eta_s);
    document.getElementById("summary").textContent =
      `${{s.paths_done}} of ${{s.paths_total}} paths (${{s.percent.toFixed(1)}} %), pass ${{s.passes}}, ` +
      `${{(s.rays_per_s / 1e6).toFixed(2)}} M rays/s, eta ${{eta}}`;
    if (s.passes !== shownPass) {{
      shownPass = s.passes;
      document.getElementById("image").src = "/image.png?pass=" + s.passes;
    }}
    const rows = s.workers.map(w => `<tr><td>${{w.id}}</td><td>${{w.name}}</td><td>${{w.peer}}</td>` +
      `<td>${{w.state}}</td><td>${{w.threads}}</td><td>${{w.tasks}}</td>` +
      `<td>${{(w.rays_per_s / 1e6).toFixed(3)}}</td><td>${{w.failures}}</td><td>${{w.lease_expiries}}</td></tr>`);
    if (rows.length) document.querySelector("#workers tbody").innerHTML = rows.join("");
  }} catch (e) {{ document.getElementById("state").textContent = "coordinator gone"; return; }}
  setTimeout(refresh, 1000);
}}
setTimeout(refresh, 1000);
</script>
</body></html>
"##,
        scene = text(&status["scene"]),
        width = text(&status["width"]),
        height = text(&status["height"]),
        spp = text(&status["spp"]),
        mode = text(&status["mode"]),
        state = text(&status["state"]),
        percent = status["percent"].as_f64().unwrap_or(0.0),
        done = text(&status["paths_done"]),
        total = text(&status["paths_total"]),
        passes = text(&status["passes"]),
        mrays = status["rays_per_s"].as_f64().unwrap_or(0.0) / 1e6,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_and_html_are_escaped() {
        assert_eq!(escape_label("a\"b\\c\nd"), "a\\\"b\\\\c\\nd");
        assert_eq!(
            escape_html("<b a=\"1\">&"),
            "&lt;b a=&quot;1&quot;&gt;&amp;"
        );
    }

    #[test]
    fn a_page_before_the_first_pass_is_whole() {
        let live = Live::new(
            JobInfo {
                scene: "<scene>".into(),
                width: 4,
                height: 2,
                spp: 1,
                mode: "clustered".into(),
                total: 8,
            },
            Arc::new(OnceLock::new()),
        );
        let page = render_page(&live.status());
        assert!(page.contains("clustrace: <span id=\"scene\">&lt;scene&gt;</span>"));
        assert!(page.contains("in process: no farm workers"));
        assert!(live.png().expect("png").is_none());
        let m = live.metrics();
        assert!(
            m.contains("# TYPE clustrace_paths_total gauge\nclustrace_paths_total 8\n"),
            "{m}"
        );
    }
}
