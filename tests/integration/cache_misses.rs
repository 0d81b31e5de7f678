//! `clustrace bench cache-misses`: the cache simulator's counts of each traversal order.

use std::path::Path;
use std::process::{Command, Output};

use clustrace_tests::{binary, temp_dir};

/// `clustrace bench cache-misses ARGS --out OUT`.
fn cache_misses(args: &[&str], out: &Path) -> Output {
    Command::new(binary("clustrace"))
        .args(["bench", "cache-misses"])
        .args(args)
        .arg("--out")
        .arg(out)
        .output()
        .expect("run clustrace")
}

/// Runs `args` and checks that they are refused with an error containing `error`, and that
/// no report was written.
fn refused(args: &[&str], error: &str, out: &Path) {
    let output = cache_misses(args, out);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains(error), "{stderr}");
    assert!(!out.join("cache-misses.json").exists());
}

fn valgrind_answers() -> bool {
    let ok = Command::new("valgrind")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        eprintln!("skipped: valgrind is not installed (.ci/run installs Debian's package)");
    }
    ok
}

#[test]
fn cache_misses_counts_each_order_beyond_the_run_that_traces_nothing() {
    if !valgrind_answers() {
        return;
    }
    let out = temp_dir("cache-misses");
    let scene = [
        "--scenes",
        "cornell-box",
        "--rays",
        "3000",
        "--ll-kib",
        "1024",
    ];
    assert!(cache_misses(&scene, &out).status.success());
    let json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("cache-misses.json")).expect("cache-misses.json"),
    )
    .expect("json");
    let runs = json["runs"].as_array().expect("runs");
    let traces: Vec<&str> = runs
        .iter()
        .map(|r| r["trace"].as_str().expect("trace"))
        .collect();
    assert_eq!(traces, ["none", "unsorted", "pixel", "streams"]);
    let event = |r: &serde_json::Value, e: &str| r["events"][e].as_u64().expect("event");
    let count = |r: &serde_json::Value, c: &str| r["counts"][c].as_u64().expect("count");
    let none = &runs[0];
    for run in &runs[1..] {
        // Each trace runs instructions and touches data beyond the preparation alone.
        assert!(event(run, "Ir") > event(none, "Ir"), "{run}");
        assert!(event(run, "Dr") > event(none, "Dr"), "{run}");
        assert_eq!(count(run, "rays"), count(none, "rays"));
        assert!(count(run, "node_tests") > 0);
    }
    assert_eq!(count(none, "node_tests"), 0);
    assert_eq!(count(&runs[1], "node_tests"), count(&runs[2], "node_tests"));
    let md = std::fs::read_to_string(out.join("cache-misses.md")).expect("cache-misses.md");
    assert_eq!(md.matches("| cornell-box | 1024 |").count(), 3, "{md}");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn cache_misses_refuses_a_cache_size_or_depth_it_cannot_simulate_and_writes_nothing() {
    let out = temp_dir("cache-misses-bad");
    // Each refused with an error naming the option.
    refused(
        &["--scenes", "cornell-box", "--ll-kib", "3"],
        "--ll-kib 3",
        &out,
    );
    refused(
        &["--scenes", "cornell-box", "--ray-depth", "0"],
        "--ray-depth",
        &out,
    );
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn cache_misses_refuses_a_scene_name_that_names_no_scene() {
    if !valgrind_answers() {
        return;
    }
    let out = temp_dir("cache-misses-nosuch");
    refused(
        &["--scenes", "no-such-scene"],
        "no-such-scene names 0 scenes",
        &out,
    );
    let _ = std::fs::remove_dir_all(&out);
}
