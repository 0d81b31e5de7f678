//! `clustrace bench cache-misses`: the cache simulator's counts of each traversal order.

use std::process::Command;

use clustrace_tests::{binary, temp_dir};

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
    let status = Command::new(binary("clustrace"))
        .args(["bench", "cache-misses", "--scenes", "cornell-box"])
        .args(["--rays", "3000", "--ll-kib", "1024", "--out"])
        .arg(&out)
        .status()
        .expect("run clustrace");
    assert!(status.success());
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
    // Each refused with an error naming the option, and no report written.
    for (option, value, named) in [
        ("--ll-kib", "3", "--ll-kib 3"),
        ("--ray-depth", "0", "--ray-depth"),
    ] {
        let output = Command::new(binary("clustrace"))
            .args([
                "bench",
                "cache-misses",
                "--scenes",
                "cornell-box",
                option,
                value,
                "--out",
            ])
            .arg(&out)
            .output()
            .expect("run clustrace");
        assert!(!output.status.success());
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(stderr.contains(named), "{stderr}");
        assert!(!out.join("cache-misses.json").exists());
    }
    let _ = std::fs::remove_dir_all(&out);
}
