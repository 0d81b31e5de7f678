//! The worker binary's command line (and, as a side effect, the reason cargo builds the
//! binary for the workspace's integration tests).

use std::process::Command;
use std::time::Instant;

fn worker() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_clustrace-worker"));
    c.env_remove("CLUSTRACE_TOKEN").env("RUST_LOG", "warn");
    c
}

#[test]
fn help_names_the_coordinator_flag() {
    let out = worker().arg("--help").output().expect("run");
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("--coordinator"));
}

#[test]
fn an_unreachable_coordinator_gives_up_after_the_connect_timeout() {
    // Port 9 on loopback: nothing listens, connections are refused at once.
    let start = Instant::now();
    let out = worker()
        .args([
            "--coordinator",
            "http://127.0.0.1:9",
            "--connect-timeout",
            "0.5",
        ])
        .output()
        .expect("run");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("no coordinator at http://127.0.0.1:9"),
        "{stderr}"
    );
    assert!(start.elapsed().as_secs() < 30);
}

#[test]
fn bad_flags_are_refused() {
    let out = worker()
        .args(["--coordinator", "not a url", "--connect-timeout", "1"])
        .output()
        .expect("run");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--coordinator not a url"));
    let out = worker()
        .args(["--coordinator", "http://127.0.0.1:9", "--threads", "0"])
        .output()
        .expect("run");
    assert!(String::from_utf8_lossy(&out.stderr).contains("--threads must be at least 1"));
}
