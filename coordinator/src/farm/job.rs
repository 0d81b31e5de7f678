//! One render on the farm: serve the job, optionally start local workers, wait for enough
//! workers, render with the remote backend on a blocking thread, then say goodbye, stop the
//! server and the local workers. Ctrl-C and SIGTERM abort the job cleanly.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use tokio::signal::unix::{SignalKind, signal};

use super::backend::RemoteBackend;
use super::local::{LocalWorkers, worker_binary};
use super::service::{self, TlsFiles};
use super::{Farm, FarmConfig, FarmStats, SceneBlob};
use crate::render::{self, Mode, Observer, Prepared, RenderOutput, RenderSettings, Resume};

/// How the farm of one render is set up.
pub struct FarmJob {
    /// Address to serve on (`None`: an ephemeral loopback port).
    pub listen: Option<String>,
    /// Local worker processes to start.
    pub local_workers: Option<usize>,
    /// Tracing threads of each local worker.
    pub local_threads: usize,
    /// The worker binary for local workers.
    pub worker_bin: Option<PathBuf>,
    /// Workers that must be ready before the render starts.
    pub min_workers: usize,
    /// Scheduling and checks.
    pub config: FarmConfig,
    /// TLS identity, when the server speaks TLS.
    pub tls: Option<TlsFiles>,
    /// Filled with the farm once it exists, for whoever shows its workers (the web page).
    pub farm_slot: Option<Arc<std::sync::OnceLock<Arc<Farm>>>>,
}

/// Renders `prepared` on the farm `job` describes.
pub fn render_on_farm(
    prepared: Arc<Prepared>,
    settings: RenderSettings,
    job: FarmJob,
    pool: Arc<rayon::ThreadPool>,
    observer: Arc<dyn Observer>,
    resume: Option<Resume>,
) -> Result<(RenderOutput, FarmStats)> {
    if settings.mode == Mode::Classic {
        bail!(
            "--mode classic traces in process, path by path; the farm needs --mode wavefront or clustered"
        );
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        // One I/O thread: the tracing happens elsewhere, and on a small machine every
        // extra busy thread here takes CPU from the workers.
        .worker_threads(1)
        .thread_name("farm-io")
        .enable_all()
        .build()
        .context("cannot start the farm's runtime")?;
    let result = rt.block_on(run(prepared, settings, job, pool, observer, resume));
    rt.shutdown_timeout(Duration::from_secs(2));
    result
}

fn fresh_token() -> String {
    let seed = format!(
        "{:?} {} clustrace",
        std::time::SystemTime::now(),
        std::process::id()
    );
    blake3::hash(seed.as_bytes()).to_hex().to_string()
}

async fn run(
    prepared: Arc<Prepared>,
    settings: RenderSettings,
    mut job: FarmJob,
    pool: Arc<rayon::ThreadPool>,
    observer: Arc<dyn Observer>,
    resume: Option<Resume>,
) -> Result<(RenderOutput, FarmStats)> {
    if job.local_workers.is_some() && job.config.token.is_none() {
        job.config.token = Some(fresh_token());
    }
    let scene = SceneBlob::new(&prepared.scene.positions);
    let farm = Arc::new(Farm::new(job.config.clone(), scene, prepared.bvh.clone()));
    if let Some(slot) = &job.farm_slot {
        let _ = slot.set(farm.clone());
    }
    let addr = job.listen.clone().unwrap_or_else(|| "127.0.0.1:0".into());
    let (listener, local) = service::bind(&addr)
        .await
        .with_context(|| format!("cannot listen on {addr}"))?;
    eprintln!("clustrace: coordinator listening on {local}");
    tracing::info!(
        "scene {} ({} bytes) served to workers",
        super::hex(&farm.scene().hash),
        farm.scene().bytes.len()
    );
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let mut server = tokio::spawn(service::serve(farm.clone(), listener, job.tls, async {
        let _ = stop_rx.await;
    }));
    let workers = match job.local_workers {
        Some(n) => {
            let bin = worker_binary(job.worker_bin.as_deref())?;
            let token = job.config.token.clone().unwrap_or_default();
            Some(LocalWorkers::spawn(
                &bin,
                n,
                &format!("http://{local}"),
                &token,
                job.local_threads,
            )?)
        }
        None => None,
    };
    let min = job.local_workers.unwrap_or(job.min_workers).max(1);
    let render = {
        let farm = farm.clone();
        tokio::task::spawn_blocking(move || -> Result<RenderOutput> {
            farm.wait_for_workers(min)?;
            tracing::info!("{min} worker(s) ready: rendering");
            let backend = RemoteBackend::new(farm);
            let out = pool.install(|| {
                render::render_from(&prepared, &settings, &backend, &*observer, resume)
            })?;
            Ok(out)
        })
    };
    let mut term = signal(SignalKind::terminate()).context("cannot watch SIGTERM")?;
    let outcome = tokio::select! {
        r = render => r.context("the render thread panicked").and_then(|r| r),
        _ = tokio::signal::ctrl_c() => Err(anyhow!("interrupted")),
        _ = term.recv() => Err(anyhow!("terminated")),
        r = &mut server => Err(match r {
            Ok(Ok(())) => anyhow!("the server stopped before the render finished"),
            Ok(Err(e)) => anyhow::Error::new(e).context("the server failed"),
            Err(e) => anyhow::Error::new(e).context("the server task failed"),
        }),
    };
    if let Err(e) = &outcome {
        farm.abort(&format!("{e:#}"));
    }
    farm.finish(if outcome.is_ok() {
        "job done"
    } else {
        "job failed"
    });
    if let Some(w) = workers {
        w.stop(Duration::from_secs(5)).await;
    }
    farm.wait_for_departures(Duration::from_secs(2));
    let stats = farm.stats();
    let _ = stop_tx.send(());
    let _ = tokio::time::timeout(Duration::from_secs(3), server).await;
    outcome.map(|o| (o, stats))
}
