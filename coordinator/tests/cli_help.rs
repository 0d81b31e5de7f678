//! The binary's own test target; besides checking `--help`, it makes `cargo test
//! --workspace` build the `clustrace` binary that the workspace integration tests run.

#[test]
fn help_lists_the_subcommands() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_clustrace"))
        .arg("--help")
        .output()
        .expect("run clustrace");
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for sub in ["render", "scene", "bench"] {
        assert!(text.contains(sub), "--help lacks {sub}: {text}");
    }
}
