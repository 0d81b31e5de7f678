//! The farm as real processes on 127.0.0.1: a coordinator (`clustrace render --listen` or
//! `--workers N`) and `clustrace-worker` processes. Every image must be the in-process one,
//! bit for bit, whatever the workers do: join late, get killed, leave, lie, stall. Waits are
//! bounded and driven by the processes' log lines, never by sleeps.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

use clustrace_tests::{binary, repo_root};

/// Longest wait for any one log line.
const WAIT: Duration = Duration::from_secs(120);

/// A child process whose stderr lines are collected; killed on drop.
struct Proc {
    child: Child,
    lines: Receiver<String>,
    seen: Vec<String>,
}

impl Proc {
    fn spawn(cmd: &mut Command) -> Proc {
        let mut child = cmd
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn");
        let stderr = child.stderr.take().expect("stderr");
        let (tx, lines) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Proc {
            child,
            lines,
            seen: Vec::new(),
        }
    }

    /// Waits for a line containing `needle`; returns it.
    fn wait_for(&mut self, needle: &str) -> String {
        let deadline = Instant::now() + WAIT;
        while let Some(left) = deadline.checked_duration_since(Instant::now()) {
            match self.lines.recv_timeout(left) {
                Ok(line) => {
                    self.seen.push(line.clone());
                    if line.contains(needle) {
                        return line;
                    }
                }
                Err(_) => break,
            }
        }
        panic!(
            "no line with '{needle}' within {WAIT:?}; seen:\n{}",
            self.seen.join("\n")
        );
    }

    /// Waits for the exit (bounded); returns the status and every stderr line.
    fn finish(&mut self) -> (std::process::ExitStatus, String) {
        let deadline = Instant::now() + WAIT;
        let status = loop {
            if let Some(s) = self.child.try_wait().expect("wait") {
                break s;
            }
            match self.lines.recv_timeout(Duration::from_millis(50)) {
                Ok(line) => self.seen.push(line),
                Err(_) => {
                    assert!(
                        Instant::now() < deadline,
                        "process did not exit:\n{}",
                        self.seen.join("\n")
                    );
                }
            }
        };
        // The reader thread ends at EOF.
        while let Ok(line) = self.lines.recv_timeout(Duration::from_secs(5)) {
            self.seen.push(line);
        }
        (status, self.seen.join("\n"))
    }

    fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .arg(format!("-{sig}"))
            .arg(self.child.id().to_string())
            .status()
            .expect("kill")
            .success();
        assert!(ok, "kill -{sig} failed");
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A folder for one test's outputs.
struct Dir(PathBuf);

impl Dir {
    fn new(name: &str) -> Dir {
        let d = std::env::temp_dir().join(format!("clustrace-farm-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("dir");
        Dir(d)
    }

    fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn scene() -> PathBuf {
    repo_root().join("scenes/cornell-box.gltf")
}

/// `clustrace render` of the bundled scene to `out` with `image` settings and `extra`.
fn render_cmd(out: &Path, image: &[&str], extra: &[&str]) -> Command {
    let mut c = Command::new(binary("clustrace"));
    c.arg("render")
        .arg(scene())
        .arg("-o")
        .arg(out)
        .args(image)
        .args(extra)
        .env_remove("CLUSTRACE_TOKEN")
        .env("RUST_LOG", "info");
    c
}

/// Renders in process (the reference), its statistics in `reference.json` beside it.
fn reference(dir: &Dir, image: &[&str]) -> Vec<u8> {
    let out = dir.path("reference.exr");
    let stats = dir.path("reference.json");
    let stats = stats.to_str().expect("utf-8 path");
    let status = render_cmd(&out, image, &["--threads", "2", "--stats-json", stats])
        .stderr(Stdio::null())
        .status()
        .expect("render");
    assert!(status.success());
    std::fs::read(out).expect("reference image")
}

/// A coordinator serving on an ephemeral port; returns it and its URL.
fn coordinator(out: &Path, stats: &Path, image: &[&str], extra: &[&str]) -> (Proc, String) {
    let mut args = vec!["--listen", "127.0.0.1:0", "--stats-json"];
    let stats = stats.to_str().expect("utf-8 path");
    args.push(stats);
    args.extend_from_slice(extra);
    let mut p = Proc::spawn(&mut render_cmd(out, image, &args));
    let line = p.wait_for("listening on ");
    let addr = line.rsplit(' ').next().expect("address").to_string();
    (p, format!("http://{addr}"))
}

fn worker(url: &str, name: &str, extra: &[&str]) -> Proc {
    Proc::spawn(
        Command::new(binary("clustrace-worker"))
            .args([
                "--coordinator",
                url,
                "--threads",
                "1",
                "--name",
                name,
                "--once",
            ])
            .args(extra)
            .args(if extra.contains(&"--connect-timeout") {
                &[][..]
            } else {
                &["--connect-timeout", "60"][..]
            })
            .env_remove("CLUSTRACE_TOKEN")
            .env("RUST_LOG", "info"),
    )
}

/// A render of the bundled scene by a local farm (`extra` names the workers) to
/// `name`.exr in `dir`, its statistics in `name`.json; the process and the two paths.
fn local_farm(dir: &Dir, name: &str, image: &[&str], extra: &[&str]) -> (Proc, PathBuf, PathBuf) {
    let (out, stats) = (
        dir.path(&format!("{name}.exr")),
        dir.path(&format!("{name}.json")),
    );
    let mut args = extra.to_vec();
    args.extend(["--stats-json", stats.to_str().expect("utf-8 path")]);
    let p = Proc::spawn(&mut render_cmd(&out, image, &args));
    (p, out, stats)
}

/// The whole `--stats-json` document.
fn all_stats(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).expect("stats");
    serde_json::from_str(&text).expect("json")
}

fn farm_stats(path: &Path) -> serde_json::Value {
    all_stats(path)["farm"].clone()
}

/// Tasks a worker's statistics show it took: accepted results, results a backup had beaten,
/// and tasks it dropped on a cancel.
pub(crate) fn tasks_taken(worker: &serde_json::Value) -> u64 {
    ["tasks", "late_or_duplicate", "cancelled"]
        .iter()
        .map(|k| worker[k].as_u64().unwrap_or(0))
        .sum()
}

fn worker_named<'a>(farm: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    farm["workers"]
        .as_array()
        .expect("workers")
        .iter()
        .find(|w| w["name"] == name)
        .unwrap_or_else(|| panic!("no worker {name} in {farm}"))
}

/// Asserts the coordinator succeeded and wrote the reference image.
fn assert_same_image(coord: &mut Proc, out: &Path, want: &[u8]) {
    let (status, log) = coord.finish();
    assert!(status.success(), "coordinator failed:\n{log}");
    assert!(!log.contains("panicked"), "{log}");
    let got = std::fs::read(out).expect("farm image");
    assert!(
        got == want,
        "the farm's image differs from the in-process one:\n{log}"
    );
}

const SMALL: &[&str] = &[
    "--width",
    "40",
    "--height",
    "32",
    "--spp",
    "4",
    "--max-depth",
    "5",
];
/// Many small passes, so a render lasts long enough for workers to come and go in it.
const LONG: &[&str] = &[
    "--width",
    "48",
    "--height",
    "48",
    "--spp",
    "48",
    "--max-depth",
    "5",
    "--paths-in-flight",
    "2304",
];

/// A render that would take hours: it only ends by a signal.
const ENDLESS: &[&str] = &[
    "--width",
    "48",
    "--height",
    "48",
    "--spp",
    "100000",
    "--max-depth",
    "5",
    "--paths-in-flight",
    "2304",
];

/// Per depth: (closest rays that hit, shadow rays found occluded), from `--stats-json`.
fn found_per_depth(all: &serde_json::Value) -> Vec<(u64, u64)> {
    let found = |d: &serde_json::Value, kind: &str| d[kind]["found"].as_u64().expect("found");
    let depths = all["depths"].as_array().expect("depths");
    depths
        .iter()
        .map(|d| (found(d, "closest"), found(d, "shadow")))
        .collect()
}

#[test]
fn one_two_and_three_local_workers_render_the_in_process_image() {
    let dir = Dir::new("local");
    let want = reference(&dir, SMALL);
    let want_found = found_per_depth(&all_stats(&dir.path("reference.json")));
    assert!(
        want_found.iter().any(|&(_, occluded)| occluded > 0),
        "{want_found:?}"
    );
    for n in ["1", "2", "3"] {
        let (mut p, out, stats) = local_farm(
            &dir,
            &format!("farm-{n}"),
            SMALL,
            &["--workers", n, "--worker-threads", "1"],
        );
        assert_same_image(&mut p, &out, &want);
        assert_eq!(
            found_per_depth(&all_stats(&stats)),
            want_found,
            "{n} workers: other hits or occlusions per depth than in process"
        );
        let farm = farm_stats(&stats);
        let workers = farm["workers"].as_array().expect("workers");
        assert_eq!(workers.len().to_string(), n, "{farm}");
        for w in workers {
            // Every worker took tasks: an accepted result, one a backup had beaten, or one it
            // dropped on a cancel.
            assert!(tasks_taken(w) > 0, "an idle worker: {farm}");
            assert_eq!(w["state"], "left", "{farm}");
        }
        assert_eq!(farm["totals"]["rejected"], 0);
    }
}

#[test]
fn a_depths_rays_and_the_previous_depths_shadow_rays_share_one_batch() {
    let dir = Dir::new("batches");
    let want = reference(&dir, SMALL);
    let (mut p, out, stats) = local_farm(&dir, "farm", SMALL, &["--workers", "1"]);
    assert_same_image(&mut p, &out, &want);
    let all = all_stats(&stats);
    // One pass: a batch per depth with rays, and one more for the last depth's shadow rays.
    assert_eq!(all["totals"]["passes"], 1, "{all}");
    let depths = all["depths"].as_array().expect("depths");
    let rays = |d: &serde_json::Value, kind: &str| d[kind]["rays"].as_u64().unwrap_or(0);
    let closest_stages = depths.iter().filter(|d| rays(d, "closest") > 0).count();
    let shadow_stages = depths.iter().filter(|d| rays(d, "shadow") > 0).count();
    let last_shadows = depths.last().is_some_and(|d| rays(d, "shadow") > 0);
    assert!(shadow_stages >= 2, "{all}");
    assert_eq!(
        all["farm"]["totals"]["batches"].as_u64(),
        Some((closest_stages + usize::from(last_shadows)) as u64),
        "{} closest and {shadow_stages} shadow stages: {all}",
        closest_stages
    );
}

#[test]
fn passes_in_flight_share_the_farm_and_change_no_pixel() {
    let dir = Dir::new("passes");
    let want = reference(&dir, LONG);
    for passes in ["1", "2", "3"] {
        let (mut p, out, stats) = local_farm(
            &dir,
            &format!("farm-{passes}"),
            LONG,
            &[
                "--workers",
                "2",
                "--worker-threads",
                "1",
                "--passes-in-flight",
                passes,
            ],
        );
        assert_same_image(&mut p, &out, &want);
        let farm = farm_stats(&stats);
        // Each pass in flight has a batch waiting at once with the others'.
        assert_eq!(
            farm["totals"]["max_batches_in_flight"].as_u64(),
            passes.parse().ok(),
            "{farm}"
        );
    }
}

#[test]
fn remote_workers_render_the_in_process_image_and_a_wrong_token_gets_no_work() {
    let dir = Dir::new("remote");
    let want = reference(&dir, SMALL);
    let (out, stats) = (dir.path("farm.exr"), dir.path("farm.json"));
    let (mut coord, url) = coordinator(
        &out,
        &stats,
        SMALL,
        &["--min-workers", "2", "--token", "s3cret"],
    );
    let mut intruder = worker(&url, "intruder", &["--token", "guess"]);
    let (status, log) = intruder.finish();
    assert_eq!(
        status.code(),
        Some(2),
        "a wrong token must be refused for good:\n{log}"
    );
    assert!(log.contains("Unauthenticated"), "{log}");
    coord.wait_for("refused a call from 127.0.0.1");
    let mut a = worker(&url, "a", &["--token", "s3cret"]);
    let mut b = worker(&url, "b", &["--token", "s3cret"]);
    assert_same_image(&mut coord, &out, &want);
    for w in [&mut a, &mut b] {
        let (status, log) = w.finish();
        assert!(status.success(), "{log}");
        assert!(log.contains("left cleanly"), "{log}");
    }
    let farm = farm_stats(&stats);
    let names: Vec<&str> = farm["workers"]
        .as_array()
        .expect("workers")
        .iter()
        .filter_map(|w| w["name"].as_str())
        .collect();
    assert_eq!(names.len(), 2, "only the two good workers joined: {farm}");
    assert!(!names.contains(&"intruder"));
    // Round trip on the wire: 28-byte rays out, at most 16-byte results back, plus framing,
    // per ray sent (backups and retries count: they are scheduling's cost, not the format's).
    let t = &farm["totals"];
    let per_ray = (t["bytes_out"].as_f64().expect("out") + t["bytes_in"].as_f64().expect("in"))
        / t["dispatched_rays"].as_f64().expect("rays");
    assert!(per_ray <= 48.0, "{per_ray} wire bytes per ray");
    // Each depth's traverse stage says where its time went.
    let all = all_stats(&stats);
    let remote = &all["depths"][1]["closest"]["remote"];
    for key in ["send_s", "worker_trace_s", "receive_s", "wait_s"] {
        assert!(remote[key].as_f64() > Some(0.0), "{key} in {remote}");
    }
}

#[test]
fn a_worker_killed_mid_render_loses_no_work() {
    let dir = Dir::new("kill");
    let want = reference(&dir, LONG);
    let (out, stats) = (dir.path("farm.exr"), dir.path("farm.json"));
    let (mut coord, url) = coordinator(&out, &stats, LONG, &["--min-workers", "2"]);
    let mut victim = worker(&url, "victim", &[]);
    let _survivor = worker(&url, "survivor", &[]);
    coord.wait_for("pass 2/");
    victim.child.kill().expect("SIGKILL");
    coord.wait_for(" disconnected;");
    assert_same_image(&mut coord, &out, &want);
    let farm = farm_stats(&stats);
    // Killed while it was part of the job, not after the goodbye.
    assert_eq!(
        worker_named(&farm, "victim")["state"],
        "disconnected",
        "{farm}"
    );
    assert!(worker_named(&farm, "survivor")["tasks"].as_u64() > Some(0));
}

#[test]
fn a_late_worker_gets_tasks_and_a_stopped_worker_leaves_cleanly() {
    let dir = Dir::new("late");
    let want = reference(&dir, LONG);
    let (out, stats) = (dir.path("farm.exr"), dir.path("farm.json"));
    let (mut coord, url) = coordinator(&out, &stats, LONG, &["--min-workers", "1"]);
    let mut first = worker(&url, "first", &[]);
    coord.wait_for("pass 2/");
    let mut late = worker(&url, "late", &[]);
    coord.wait_for("worker 1 ready");
    first.signal("TERM");
    let (status, log) = first.finish();
    assert!(status.success(), "SIGTERM must drain and exit 0:\n{log}");
    assert!(log.contains("left cleanly"), "{log}");
    assert_same_image(&mut coord, &out, &want);
    let (status, log) = late.finish();
    assert!(status.success(), "{log}");
    let farm = farm_stats(&stats);
    assert_eq!(worker_named(&farm, "first")["state"], "left", "{farm}");
    assert!(
        worker_named(&farm, "late")["tasks"].as_u64() > Some(0),
        "{farm}"
    );
    assert!(
        worker_named(&farm, "late")["ready_at_s"].as_f64()
            > worker_named(&farm, "first")["ready_at_s"].as_f64()
    );
}

#[test]
fn corrupt_results_are_rejected_and_the_liar_is_blocklisted() {
    let dir = Dir::new("corrupt");
    let want = reference(&dir, SMALL);
    let (out, stats) = (dir.path("farm.exr"), dir.path("farm.json"));
    // Backups off: with them the honest worker's backup lease may finish a liar's task
    // first, and the liar's late result is then discarded unchecked, so whether the liar
    // failed `max_failures` tasks before the image was done depended on timing (in one CI
    // run it was rejected twice, and four of its results came late).
    let (mut coord, url) = coordinator(
        &out,
        &stats,
        SMALL,
        &["--min-workers", "2", "--backups", "off"],
    );
    let _liar = worker(&url, "liar", &["--fault", "corrupt"]);
    let _honest = worker(&url, "honest", &[]);
    assert_same_image(&mut coord, &out, &want);
    let farm = farm_stats(&stats);
    let liar = worker_named(&farm, "liar");
    // Blocklisted at the third failed task (`FarmConfig::max_failures`).
    assert!(liar["rejected"].as_u64() >= Some(3), "{farm}");
    assert_eq!(liar["tasks"], 0, "no corrupt result accepted: {farm}");
    assert_eq!(liar["blocklisted"], true, "{farm}");
    // Each rejected task went back to the queue.
    let t = &farm["totals"];
    assert_eq!(t["backups"], 0, "{farm}");
    assert!(
        t["requeued"].as_u64() >= liar["rejected"].as_u64(),
        "{farm}"
    );
}

#[test]
fn a_stalled_worker_loses_its_tasks_to_backups_or_to_lease_expiry() {
    let dir = Dir::new("stall");
    let want = reference(&dir, SMALL);
    for (schedule, backups) in [("pull", "on"), ("static", "on"), ("pull", "off")] {
        let out = dir.path(&format!("{schedule}-{backups}.exr"));
        let stats = dir.path(&format!("{schedule}-{backups}.json"));
        let (mut coord, url) = coordinator(
            &out,
            &stats,
            SMALL,
            &[
                "--min-workers",
                "2",
                "--lease-timeout",
                "1",
                "--schedule",
                schedule,
                "--backups",
                backups,
            ],
        );
        let _staller = worker(&url, "staller", &["--fault", "stall", "--credits", "1"]);
        let _honest = worker(&url, "honest", &[]);
        assert_same_image(&mut coord, &out, &want);
        let farm = farm_stats(&stats);
        let staller = worker_named(&farm, "staller");
        assert_eq!(staller["tasks"], 0, "{farm}");
        if (schedule, backups) == ("pull", "on") {
            // The idle honest worker takes backup leases of the staller's tasks.
            assert!(farm["totals"]["backups"].as_u64() >= Some(1), "{farm}");
        } else {
            // No backups in the static baseline or with --backups off: the staller's lease
            // expires and its tasks go to the other worker.
            assert_eq!(farm["totals"]["backups"], 0, "{farm}");
            assert!(staller["lease_expiries"].as_u64() >= Some(1), "{farm}");
        }
    }
}

#[test]
fn no_worker_left_fails_cleanly_after_the_timeout() {
    let dir = Dir::new("timeout");
    let out = dir.path("farm.exr");
    let mut coord = Proc::spawn(&mut render_cmd(
        &out,
        SMALL,
        &["--listen", "127.0.0.1:0", "--worker-timeout", "0.5"],
    ));
    let (status, log) = coord.finish();
    assert!(!status.success());
    assert!(log.contains("workers needed were ready"), "{log}");
    assert!(!log.contains("panicked"), "{log}");
    assert!(!out.exists(), "no image from a failed render");
}

#[test]
fn tls_workers_render_the_in_process_image_and_plain_text_is_refused() {
    let dir = Dir::new("tls");
    let want = reference(&dir, SMALL);
    let key = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).expect("cert");
    let (cert, pem_key) = (dir.path("cert.pem"), dir.path("key.pem"));
    std::fs::write(&cert, key.cert.pem()).expect("write cert");
    std::fs::write(&pem_key, key.signing_key.serialize_pem()).expect("write key");
    let (out, stats) = (dir.path("farm.exr"), dir.path("farm.json"));
    let (cert_s, key_s) = (
        cert.to_str().expect("utf-8"),
        pem_key.to_str().expect("utf-8"),
    );
    let (mut coord, url) = coordinator(
        &out,
        &stats,
        SMALL,
        &[
            "--min-workers",
            "1",
            "--tls-cert",
            cert_s,
            "--tls-key",
            key_s,
        ],
    );
    // Plain HTTP/2 to a TLS port never becomes a worker.
    let mut plain = worker(&url, "plain", &["--connect-timeout", "1"]);
    let (status, log) = plain.finish();
    assert_eq!(status.code(), Some(1), "{log}");
    assert!(log.contains("no coordinator at"), "{log}");
    let https = url.replacen("http://", "https://", 1);
    let mut secure = worker(
        &https,
        "secure",
        &["--tls-ca", cert_s, "--tls-domain", "localhost"],
    );
    assert_same_image(&mut coord, &out, &want);
    let (status, log) = secure.finish();
    assert!(status.success(), "{log}");
    let farm = farm_stats(&stats);
    assert_eq!(farm["workers"].as_array().map(Vec::len), Some(1), "{farm}");
    assert!(worker_named(&farm, "secure")["tasks"].as_u64() > Some(0));
}

#[test]
fn losing_the_last_worker_mid_render_fails_cleanly_after_the_timeout() {
    let dir = Dir::new("orphaned");
    let (out, stats) = (dir.path("farm.exr"), dir.path("farm.json"));
    let (mut coord, url) = coordinator(&out, &stats, LONG, &["--worker-timeout", "0.5"]);
    let mut only = worker(&url, "only", &[]);
    coord.wait_for("pass 2/");
    only.child.kill().expect("SIGKILL");
    let (status, log) = coord.finish();
    assert!(!status.success(), "{log}");
    assert!(log.contains("no worker can take the"), "{log}");
    assert!(!log.contains("panicked"), "{log}");
    assert!(
        !out.exists() && !stats.exists(),
        "nothing written by a failed render"
    );
}

#[test]
fn a_worker_serves_successive_jobs_and_skips_the_upload_of_a_scene_it_holds() {
    let dir = Dir::new("jobs");
    let want = reference(&dir, SMALL);
    let (out1, stats1) = (dir.path("job1.exr"), dir.path("job1.json"));
    let (mut job1, url) = coordinator(&out1, &stats1, SMALL, &[]);
    let port = url.rsplit(':').next().expect("port").to_string();
    // Not --once: it serves job after job, reconnecting with backoff in between.
    let mut w = Proc::spawn(
        Command::new(binary("clustrace-worker"))
            .args(["--coordinator", &url, "--threads", "1", "--name", "steady"])
            .env_remove("CLUSTRACE_TOKEN")
            .env("RUST_LOG", "info"),
    );
    assert_same_image(&mut job1, &out1, &want);
    w.wait_for("coordinator says goodbye");
    let (out2, stats2) = (dir.path("job2.exr"), dir.path("job2.json"));
    let listen = format!("127.0.0.1:{port}");
    let mut args = vec!["--listen", listen.as_str(), "--stats-json"];
    args.push(stats2.to_str().expect("utf-8"));
    let mut job2 = Proc::spawn(&mut render_cmd(&out2, SMALL, &args));
    assert_same_image(&mut job2, &out2, &want);
    let first = farm_stats(&stats1);
    let second = farm_stats(&stats2);
    assert!(worker_named(&first, "steady")["scene_bytes_fetched"].as_u64() > Some(0));
    assert_eq!(
        worker_named(&second, "steady")["scene_bytes_fetched"],
        0,
        "{second}"
    );
    assert_eq!(second["totals"]["scene_bytes_sent"], 0, "{second}");
    w.signal("TERM");
    let (status, log) = w.finish();
    assert!(status.success(), "{log}");
}

/// Pids of processes whose command line contains `needle`.
fn processes_with(needle: &str) -> Vec<u32> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir("/proc").expect("/proc").flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        if let Ok(cmd) = std::fs::read(entry.path().join("cmdline"))
            && String::from_utf8_lossy(&cmd)
                .replace('\0', " ")
                .contains(needle)
        {
            found.push(pid);
        }
    }
    found
}

/// Waits (bounded) until no process's command line contains `needle`.
fn assert_all_gone(needle: &str) {
    let deadline = Instant::now() + Duration::from_secs(30);
    while !processes_with(needle).is_empty() {
        assert!(
            Instant::now() < deadline,
            "orphans: {:?}",
            processes_with(needle)
        );
        std::thread::yield_now();
    }
}

#[test]
fn a_local_farm_leaves_no_orphans_on_ctrl_c_or_when_killed() {
    let dir = Dir::new("orphans");
    for sig in ["INT", "KILL"] {
        let out = dir.path(&format!("{sig}.exr"));
        let mut coord = Proc::spawn(&mut render_cmd(
            &out,
            ENDLESS,
            &["--workers", "2", "--worker-threads", "1"],
        ));
        let line = coord.wait_for("listening on ");
        let addr = line.rsplit(' ').next().expect("address").to_string();
        coord.wait_for("pass 2/");
        let needle = format!("--coordinator http://{addr}");
        assert_eq!(processes_with(&needle).len(), 2, "two workers running");
        coord.signal(sig);
        let (status, log) = coord.finish();
        assert!(!status.success(), "{log}");
        assert_all_gone(&needle);
        assert!(!out.exists(), "no image from an interrupted render");
    }
}

#[test]
fn the_static_schedule_splits_each_batch_equally_and_renders_the_same_image() {
    let dir = Dir::new("static");
    let want = reference(&dir, SMALL);
    let (out, stats) = (dir.path("farm.exr"), dir.path("farm.json"));
    let (mut coord, url) = coordinator(
        &out,
        &stats,
        SMALL,
        &["--min-workers", "2", "--schedule", "static"],
    );
    let _a = worker(&url, "a", &[]);
    let _b = worker(&url, "b", &[]);
    assert_same_image(&mut coord, &out, &want);
    let farm = farm_stats(&stats);
    let (a, b) = (
        worker_named(&farm, "a")["rays"].as_f64().expect("rays"),
        worker_named(&farm, "b")["rays"].as_f64().expect("rays"),
    );
    // Equal shares to within the smallest task of each batch (256 rays or more).
    assert!((a - b).abs() / (a + b) < 0.2, "shares {a} and {b}: {farm}");
}
