//! The bundled scene is the project's own output: regenerating it gives the same bytes.

use clustrace_tests::{binary, repo_root};

#[test]
fn bundled_cornell_box_is_what_the_generator_writes() {
    let dir = std::env::temp_dir().join(format!("clustrace-bundled-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let out = dir.join("cornell.gltf");
    let status = std::process::Command::new(binary("clustrace"))
        .args(["scene", "cornell", "-o"])
        .arg(&out)
        .status()
        .expect("run clustrace scene");
    assert!(status.success());
    let generated = std::fs::read_to_string(&out).expect("generated scene");
    let bundled = std::fs::read_to_string(repo_root().join("scenes/cornell-box.gltf"))
        .expect("bundled scene");
    assert_eq!(
        generated, bundled,
        "scenes/cornell-box.gltf is stale: run `clustrace scene cornell -o scenes/cornell-box.gltf`"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn render_command_writes_exr_png_and_stats() {
    let dir = std::env::temp_dir().join(format!("clustrace-render-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let (exr, png, json) = (dir.join("c.exr"), dir.join("c.png"), dir.join("c.json"));
    let out = std::process::Command::new(binary("clustrace"))
        .arg("render")
        .arg(repo_root().join("scenes/cornell-box.gltf"))
        .arg("-o")
        .arg(&exr)
        .arg("--png")
        .arg(&png)
        .arg("--stats-json")
        .arg(&json)
        .args([
            "--spp",
            "2",
            "--width",
            "40",
            "--height",
            "30",
            "--threads",
            "2",
        ])
        .output()
        .expect("run clustrace render");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (w, h, pixels) = clustrace_common::film::read_exr(&exr).expect("read exr");
    assert_eq!((w, h), (40, 30));
    assert!(pixels.iter().all(|p| p.iter().all(|c| c.is_finite())));
    assert!(pixels.iter().any(|p| p[0] > 0.0));
    assert!(std::fs::metadata(&png).expect("png").len() > 100);
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("stats")).expect("json");
    assert_eq!(stats["mode"], "clustered");
    assert_eq!(stats["scene"]["triangles"], 36);
    let depths = stats["depths"].as_array().expect("depths");
    assert!(depths.len() >= 2);
    for key in [
        "rays",
        "clusters",
        "cluster_sizes",
        "node_tests",
        "tri_tests",
        "cluster_s",
        "traverse_s",
    ] {
        assert!(
            !depths[1]["closest"][key].is_null(),
            "missing depths[1].closest.{key}"
        );
    }
    assert!(depths[0]["closest"]["rays"].as_u64() == Some(40 * 30 * 2));
    assert!(
        stats["totals"]["bytes_per_path_in_flight"]
            .as_f64()
            .unwrap_or(0.0)
            > 0.0
    );
    // No temporary file is left beside the outputs.
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .expect("dir")
        .filter_map(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}

/// `render --config FILE` reads the options from TOML and flags on the command line override
/// them; an unknown key is refused by name before anything is written.
#[test]
fn a_toml_config_gives_the_options_and_flags_override_it() {
    let dir = std::env::temp_dir().join(format!("clustrace-config-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let config = dir.join("render.toml");
    std::fs::write(
        &config,
        "spp = 2\nwidth = 16\nheight = 12\nmode = \"classic\"\nno_skip = true\nbackground = \"0.1,0.2,0.3\"\n",
    )
    .expect("config");
    let (out, stats) = (dir.join("c.exr"), dir.join("c.json"));
    let status = std::process::Command::new(binary("clustrace"))
        .arg("render")
        .arg(repo_root().join("scenes/cornell-box.gltf"))
        .arg("-o")
        .arg(&out)
        .arg("--config")
        .arg(&config)
        .args(["--width", "8", "--quiet", "--stats-json"])
        .arg(&stats)
        .status()
        .expect("run");
    assert!(status.success());
    let (w, h, _) = clustrace_common::film::read_exr(&out).expect("exr");
    assert_eq!(
        (w, h),
        (8, 12),
        "width from the command line, height from the file"
    );
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats")).expect("json");
    assert_eq!(s["mode"], "classic");
    assert_eq!(s["depths"][0]["closest"]["rays"], 8 * 12 * 2);

    std::fs::write(&config, "sppp = 2\n").expect("config");
    let bad = dir.join("bad.exr");
    let output = std::process::Command::new(binary("clustrace"))
        .arg("render")
        .arg(repo_root().join("scenes/cornell-box.gltf"))
        .arg("-o")
        .arg(&bad)
        .arg("--config")
        .arg(&config)
        .output()
        .expect("run");
    assert!(!output.status.success());
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(err.contains("unknown option 'sppp'"), "{err}");
    assert!(!bad.exists());
    let _ = std::fs::remove_dir_all(&dir);
}
