//! The farm as containers: deploy/docker-compose.yml with the images of
//! deploy/build-images.sh. Skipped, with a message, when no Docker engine answers or the
//! images are not built (.ci/run builds them when an engine answers). Every image must be
//! bit-identical to the same image's in-process render; every container and network a test
//! makes is removed at the end, also on failure; every wait is bounded.

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use clustrace_tests::repo_root;

const IMAGES: [&str; 2] = ["clustrace-coordinator:latest", "clustrace-worker:latest"];

/// Longest wait for one docker command.
const LIMIT: &str = "300";

fn run_ok(cmd: &mut Command) -> bool {
    cmd.stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// The compose command of this machine: `docker-compose` (v1) or `docker compose` (v2).
fn compose_program() -> Option<Vec<String>> {
    if run_ok(Command::new("docker-compose").arg("version")) {
        Some(vec!["docker-compose".into()])
    } else if run_ok(Command::new("docker").args(["compose", "version"])) {
        Some(vec!["docker".into(), "compose".into()])
    } else {
        None
    }
}

/// Why the deploy tests cannot run here, if they cannot.
fn unavailable() -> Option<String> {
    if !run_ok(Command::new("docker").arg("info")) {
        return Some("no Docker engine answers".into());
    }
    if compose_program().is_none() {
        return Some("neither docker-compose nor docker compose is installed".into());
    }
    for image in IMAGES {
        if !run_ok(Command::new("docker").args(["image", "inspect", image])) {
            return Some(format!(
                "image {image} is not built (run deploy/build-images.sh)"
            ));
        }
    }
    None
}

/// One compose project: its own name, network and containers, removed on drop.
struct Project {
    name: String,
    program: Vec<String>,
    out: PathBuf,
    env: Vec<(String, String)>,
}

impl Project {
    fn new(test: &str) -> Project {
        let name = format!("ct{test}{}", std::process::id());
        let out = std::env::temp_dir().join(format!("clustrace-deploy-{name}"));
        let _ = std::fs::remove_dir_all(&out);
        std::fs::create_dir_all(&out).expect("out dir");
        // The containers run as nobody: the output folder must be theirs to write.
        run_ok(Command::new("chmod").arg("0777").arg(&out));
        let env = vec![
            ("CLUSTRACE_TOKEN".to_string(), format!("token-{name}")),
            (
                "SCENES".to_string(),
                repo_root().join("scenes").display().to_string(),
            ),
            ("OUT".to_string(), out.display().to_string()),
        ];
        Project {
            name,
            program: compose_program().expect("compose"),
            out,
            env,
        }
    }

    fn set(&mut self, key: &str, value: &str) {
        self.env.retain(|(k, _)| k != key);
        self.env.push((key.into(), value.into()));
    }

    /// `timeout LIMIT <compose> -p NAME -f deploy/docker-compose.yml ARGS`.
    fn compose(&self, args: &[&str]) -> Command {
        let mut c = Command::new("timeout");
        c.arg(LIMIT)
            .args(&self.program)
            .args(["-p", &self.name, "-f"])
            .arg(repo_root().join("deploy/docker-compose.yml"))
            .args(args)
            .envs(self.env.iter().map(|(k, v)| (k.as_str(), v.as_str())));
        c
    }

    fn compose_ok(&self, args: &[&str]) {
        let out = self.compose(args).output().expect("compose");
        assert!(
            out.status.success(),
            "compose {args:?} failed:\n{}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }

    fn container(&self, service: &str, index: u32) -> String {
        format!("{}_{service}_{index}", self.name)
    }

    /// The bundled scene rendered in process by the coordinator image itself.
    fn reference(&self, image: &[(&str, &str)]) -> Vec<u8> {
        let get = |k: &str| {
            image
                .iter()
                .find(|(key, _)| *key == k)
                .map(|(_, v)| *v)
                .expect(k)
        };
        let status = Command::new("timeout")
            .arg(LIMIT)
            .args(["docker", "run", "--rm", "--network", "none", "-v"])
            .arg(format!(
                "{}:/scenes:ro",
                repo_root().join("scenes").display()
            ))
            .arg("-v")
            .arg(format!("{}:/out", self.out.display()))
            .arg(IMAGES[0])
            .args([
                "render",
                "/scenes/cornell-box.gltf",
                "-o",
                "/out/reference.exr",
            ])
            .args([
                "--width",
                get("WIDTH"),
                "--height",
                get("HEIGHT"),
                "--spp",
                get("SPP"),
            ])
            .args(["--paths-in-flight", get("PATHS_IN_FLIGHT")])
            .stdout(Stdio::null())
            .status()
            .expect("docker run");
        assert!(status.success(), "in-process render in the image failed");
        std::fs::read(self.out.join("reference.exr")).expect("reference")
    }

    fn read(&self, name: &str) -> Vec<u8> {
        std::fs::read(self.out.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
    }

    fn stats(&self, name: &str) -> serde_json::Value {
        serde_json::from_slice::<serde_json::Value>(&self.read(name)).expect("json")["farm"].clone()
    }
}

impl Drop for Project {
    fn drop(&mut self) {
        let _ = self
            .compose(&["down", "-v", "--remove-orphans", "-t", "1"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
        let _ = std::fs::remove_dir_all(&self.out);
    }
}

fn apply(p: &mut Project, image: &[(&str, &str)]) {
    for (k, v) in image {
        p.set(k, v);
    }
}

const SMALL: &[(&str, &str)] = &[
    ("WIDTH", "64"),
    ("HEIGHT", "64"),
    ("SPP", "4"),
    ("PATHS_IN_FLIGHT", "4096"),
];

#[test]
fn compose_renders_the_in_process_image_with_one_two_and_three_workers() {
    if let Some(why) = unavailable() {
        eprintln!("skipped: {why}");
        return;
    }
    let mut p = Project::new("scale");
    apply(&mut p, SMALL);
    let want = p.reference(SMALL);
    for n in 1..=3u32 {
        let (out, stats) = (format!("farm-{n}.exr"), format!("farm-{n}.json"));
        p.set("OUTPUT", &out);
        p.set("STATS", &stats);
        p.set("MIN_WORKERS", &n.to_string());
        let scale = format!("worker={n}");
        p.compose_ok(&[
            "up",
            "--scale",
            &scale,
            "--abort-on-container-exit",
            "--exit-code-from",
            "coordinator",
        ]);
        assert!(
            p.read(&out) == want,
            "{n} worker containers: the image differs"
        );
        let farm = p.stats(&stats);
        let workers = farm["workers"].as_array().expect("workers");
        // By container name: a worker whose connection broke under load and that dialled
        // again is listed twice, under the same name.
        let mut traced = std::collections::BTreeMap::new();
        for w in workers {
            let work = crate::farm::tasks_taken(w);
            *traced
                .entry(w["name"].as_str().unwrap_or("").to_string())
                .or_insert(0) += work;
        }
        assert_eq!(traced.len(), n as usize, "{farm}");
        // Every worker took tasks: an accepted result, one a backup had beaten, or one it
        // dropped on a cancel.
        assert!(traced.values().all(|&t| t > 0), "{farm}");
        p.compose_ok(&["down", "-v", "--remove-orphans", "-t", "1"]);
    }
}

/// Follows `docker logs -f` of a container until a line contains `needle` (bounded).
fn wait_for_log(container: &str, needle: &str) {
    use std::io::{BufRead, BufReader};
    let mut child = Command::new("timeout")
        .arg(LIMIT)
        .args(["docker", "logs", "-f", container])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("docker logs");
    let stderr = child.stderr.take().expect("stderr");
    let found = BufReader::new(stderr)
        .lines()
        .map_while(Result::ok)
        .any(|l| l.contains(needle));
    let _ = child.kill();
    let _ = child.wait();
    assert!(found, "{container} never logged '{needle}'");
}

fn inspect(container: &str, format: &str) -> String {
    let out = Command::new("docker")
        .args(["inspect", "-f", format, container])
        .output()
        .expect("docker inspect");
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

#[test]
fn a_killed_worker_and_a_worker_scaled_up_mid_render_leave_the_image_unchanged() {
    if let Some(why) = unavailable() {
        eprintln!("skipped: {why}");
        return;
    }
    // Long enough (hundreds of passes) for containers to come and go during it.
    const LONG: &[(&str, &str)] = &[
        ("WIDTH", "96"),
        ("HEIGHT", "96"),
        ("SPP", "192"),
        ("PATHS_IN_FLIGHT", "9216"),
    ];
    let mut p = Project::new("chaos");
    apply(&mut p, LONG);
    let want = p.reference(LONG);
    p.set("MIN_WORKERS", "2");
    p.compose_ok(&["up", "-d", "--scale", "worker=2"]);
    let coordinator = p.container("coordinator", 1);
    wait_for_log(&coordinator, "pass 3/");
    let victim = p.container("worker", 1);
    assert!(
        run_ok(Command::new("docker").args(["kill", &victim])),
        "docker kill"
    );
    p.compose_ok(&["up", "-d", "--no-recreate", "--scale", "worker=3"]);
    let newcomer = p.container("worker", 3);
    let newcomer_host = inspect(&newcomer, "{{.Config.Hostname}}");
    let start = Instant::now();
    let out = Command::new("timeout")
        .arg(LIMIT)
        .args(["docker", "wait", &coordinator])
        .output()
        .expect("docker wait");
    assert_eq!(
        String::from_utf8_lossy(&out.stdout).trim(),
        "0",
        "coordinator exit code"
    );
    assert!(start.elapsed() < Duration::from_secs(300));
    assert!(
        p.read("image.exr") == want,
        "the image differs after the kill and the scale-up"
    );
    let farm = p.stats("stats.json");
    let newcomer_stats = farm["workers"]
        .as_array()
        .expect("workers")
        .iter()
        .find(|w| w["name"] == newcomer_host.as_str())
        .unwrap_or_else(|| panic!("no worker {newcomer_host} in {farm}"))
        .clone();
    assert!(newcomer_stats["tasks"].as_u64() > Some(0), "{farm}");
    assert!(
        farm["workers"]
            .as_array()
            .expect("workers")
            .iter()
            .any(|w| w["state"] == "disconnected"),
        "the killed worker's stream broke mid-render: {farm}"
    );
}

/// `--flags` in `args` that `help` (a binary's --help text) does not list.
fn unknown_flags<'a>(args: &'a [String], help: &str) -> Vec<&'a str> {
    args.iter()
        .map(String::as_str)
        .filter(|a| a.starts_with("--"))
        .filter(|a| !help.contains(&format!("{a} ")) && !help.contains(&format!("{a}\n")))
        .collect()
}

fn help(bin: &str, sub: &[&str]) -> String {
    let out = Command::new(clustrace_tests::binary(bin))
        .args(sub)
        .arg("--help")
        .output()
        .expect("help");
    assert!(out.status.success());
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn strings(v: &serde_yaml::Value) -> Vec<String> {
    v.as_sequence()
        .map(|s| {
            s.iter()
                .filter_map(|x| x.as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn the_manifests_use_the_flags_ports_and_secrets_the_binaries_have() {
    let render_help = help("clustrace", &["render"]);
    let worker_help = help("clustrace-worker", &[]);
    let probe_help = help("clustrace", &["probe"]);
    assert!(probe_help.contains("<URL>"));

    // Kubernetes.
    let text = std::fs::read_to_string(repo_root().join("deploy/k8s/farm.yaml")).expect("k8s");
    let docs: Vec<serde_yaml::Value> = serde_yaml::Deserializer::from_str(&text)
        .map(|d| serde::Deserialize::deserialize(d).expect("yaml"))
        .collect();
    let kind = |k: &str| {
        docs.iter()
            .find(|d| d["kind"] == k)
            .unwrap_or_else(|| panic!("no {k}"))
            .clone()
    };
    let (job, deployment, service, secret) = (
        kind("Job"),
        kind("Deployment"),
        kind("Service"),
        kind("Secret"),
    );
    let coord = &job["spec"]["template"]["spec"]["containers"][0];
    let args = strings(&coord["args"]);
    assert_eq!(args[0], "render");
    assert!(
        unknown_flags(&args, &render_help).is_empty(),
        "{:?}",
        unknown_flags(&args, &render_help)
    );
    let listen = &args[args.iter().position(|a| a == "--listen").expect("--listen") + 1];
    let port: u64 = listen
        .rsplit(':')
        .next()
        .and_then(|p| p.parse().ok())
        .expect("port");
    assert_eq!(coord["ports"][0]["containerPort"].as_u64(), Some(port));
    assert_eq!(
        service["spec"]["ports"][0]["targetPort"].as_u64(),
        Some(port)
    );
    assert_eq!(
        service["spec"]["selector"]["app"],
        job["spec"]["template"]["metadata"]["labels"]["app"]
    );
    let worker = &deployment["spec"]["template"]["spec"]["containers"][0];
    let wargs = strings(&worker["args"]);
    assert!(
        unknown_flags(&wargs, &worker_help).is_empty(),
        "{:?}",
        unknown_flags(&wargs, &worker_help)
    );
    let url = &wargs[wargs
        .iter()
        .position(|a| a == "--coordinator")
        .expect("--coordinator")
        + 1];
    assert_eq!(
        url,
        &format!(
            "http://{}:{}",
            service["metadata"]["name"].as_str().expect("name"),
            service["spec"]["ports"][0]["port"].as_u64().expect("port")
        )
    );
    for c in [coord, worker] {
        let env = &c["env"][0];
        assert_eq!(env["name"], "CLUSTRACE_TOKEN");
        let key = &env["valueFrom"]["secretKeyRef"];
        assert_eq!(key["name"], secret["metadata"]["name"]);
        assert!(!secret["stringData"][key["key"].as_str().expect("key")].is_null());
    }
    assert!(render_help.contains("CLUSTRACE_TOKEN") && worker_help.contains("CLUSTRACE_TOKEN"));
    let probe = strings(&coord["readinessProbe"]["exec"]["command"]);
    assert_eq!(probe[..2], ["/clustrace".to_string(), "probe".to_string()]);
    let wprobe = strings(&worker["readinessProbe"]["exec"]["command"]);
    assert!(unknown_flags(&wprobe, &worker_help).is_empty());

    // Compose.
    let text =
        std::fs::read_to_string(repo_root().join("deploy/docker-compose.yml")).expect("compose");
    let mut compose: serde_yaml::Value = serde_yaml::from_str(&text).expect("yaml");
    compose.apply_merge().expect("merge keys");
    let services = &compose["services"];
    let cargs = strings(&services["coordinator"]["command"]);
    assert!(
        unknown_flags(&cargs, &render_help).is_empty(),
        "{:?}",
        unknown_flags(&cargs, &render_help)
    );
    for name in ["worker", "worker-full", "worker-half", "worker-quarter"] {
        let s = &services[name];
        let wargs = strings(&s["command"]);
        assert!(unknown_flags(&wargs, &worker_help).is_empty(), "{name}");
        assert!(
            wargs.contains(&"http://coordinator:7878".to_string()),
            "{name}"
        );
        assert!(!s["environment"]["CLUSTRACE_TOKEN"].is_null(), "{name}");
        assert!(unknown_flags(&strings(&s["healthcheck"]["test"]), &worker_help).is_empty());
    }
    // CPU quotas as `${VAR:-DEFAULT}us` microseconds: 1.0, 0.5 and 0.25 of the period.
    let micros = |v: &serde_yaml::Value| -> f64 {
        let text = v.as_str().expect("a ${VAR:-N}us string");
        let n = text
            .split(":-")
            .nth(1)
            .and_then(|t| t.strip_suffix("}us"))
            .expect("a default in microseconds");
        n.parse().expect("a number")
    };
    let cpus: Vec<f64> = ["worker-full", "worker-half", "worker-quarter"]
        .iter()
        .map(|n| micros(&services[*n]["cpu_quota"]) / micros(&services[*n]["cpu_period"]))
        .collect();
    assert_eq!(cpus, vec![1.0, 0.5, 0.25]);
    assert!(cargs.contains(&"0.0.0.0:7878".to_string()));
}
