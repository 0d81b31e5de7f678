//! Checkpoint and resume: a render continued from the checkpoint of any pass gives the image
//! of the uninterrupted render, to the bit, in any mode, adaptive sampling and AOVs
//! included; a coordinator killed mid-render resumes to the same bytes, also on the farm; a
//! checkpoint of another render is refused, naming what differs.

use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use clustrace_common::film::Film;
use clustrace_common::procedural;
use clustrace_coordinator::backend::LocalBackend;
use clustrace_coordinator::render::adaptive::Adaptive;
use clustrace_coordinator::render::{
    self, Mode, Observer, PassDone, Position, Prepared, RenderSettings, Resume,
};
use clustrace_tests::{binary, render_film, repo_root, temp_dir};

/// Keeps a copy of the film and position after every pass.
#[derive(Default)]
struct Snapshots(Mutex<Vec<(Film, Position)>>);

impl Observer for Snapshots {
    fn pass_done(&self, _report: &PassDone, film: &Film, position: &Position) {
        let mut v = self.0.lock().expect("lock");
        v.push((film.clone(), position.clone()));
    }
}

fn resume_from_every_pass(prepared: &Prepared, settings: &RenderSettings, other_mode: Mode) {
    let snapshots = Snapshots::default();
    let backend = LocalBackend::new(prepared.bvh.clone());
    let whole = render::render(prepared, settings, &backend, &snapshots).expect("render");
    let snapshots = snapshots.0.into_inner().expect("lock");
    assert!(snapshots.len() >= 4, "{} passes", snapshots.len());
    for (k, (film, position)) in snapshots.into_iter().enumerate() {
        let resumed_settings = RenderSettings {
            mode: if k % 2 == 0 {
                settings.mode
            } else {
                other_mode
            },
            max_paths_in_flight: settings.max_paths_in_flight + 37 * (k % 3),
            ..settings.clone()
        };
        let done = position.done;
        let out = render::render_from(
            prepared,
            &resumed_settings,
            &backend,
            &render::Silent,
            Some(Resume { film, position }),
        )
        .expect("resumed render");
        assert!(
            out.film == whole.film,
            "resumed after pass {k} ({done} paths) in {:?}: the film differs",
            resumed_settings.mode
        );
        assert_eq!(out.stats.totals.resumed_at_paths, done);
    }
}

#[test]
fn a_render_resumed_from_any_pass_is_the_uninterrupted_one() {
    let prepared = Prepared::new(procedural::cornell_box().to_scene());
    let settings = RenderSettings {
        width: 16,
        height: 12,
        spp: 6,
        max_paths_in_flight: 250,
        aovs: true,
        ..RenderSettings::default()
    };
    resume_from_every_pass(&prepared, &settings, Mode::Classic);
}

#[test]
fn an_adaptive_render_resumed_from_any_pass_is_the_uninterrupted_one() {
    let prepared = Prepared::new(procedural::cornell_box().to_scene());
    let settings = RenderSettings {
        width: 16,
        height: 12,
        spp: 64,
        max_paths_in_flight: 700,
        adaptive: Some(Adaptive {
            target_error: 0.2,
            min_spp: 4,
        }),
        ..RenderSettings::default()
    };
    // The adaptive rounds must have stopped some pixels, or this proves no more than above.
    let (film, stats) = render_film(&prepared, &settings, 2);
    let a = stats.totals.adaptive.expect("adaptive stats");
    assert!(a.rounds >= 3 && a.pixels_stopped_early > 0, "{a:?}");
    assert!((0..16 * 12).any(|p| film.samples(p) < 64));
    resume_from_every_pass(&prepared, &settings, Mode::Wavefront);
}

/// `clustrace render` of the bundled scene, sized to take a few seconds in a debug build.
fn render_command(exr: &Path, extra: &[&str]) -> Command {
    let mut c = Command::new(binary("clustrace"));
    c.arg("render")
        .arg(repo_root().join("scenes/cornell-box.gltf"))
        .arg("-o")
        .arg(exr)
        .args(["--width", "48", "--height", "32", "--spp", "256"])
        .args(["--paths-in-flight", "1536", "--threads", "2"])
        .args(extra);
    c
}

fn run(mut c: Command) -> String {
    let out = c.output().expect("run clustrace");
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{err}");
    err
}

#[test]
fn a_killed_coordinator_resumes_to_the_same_image() {
    let dir = temp_dir("resume-kill");
    let whole = dir.join("whole.exr");
    run(render_command(&whole, &["--aov", "depth"]));

    for (name, resume_args) in [
        ("local", &[][..]),
        ("farm", &["--workers", "1", "--mode", "wavefront"][..]),
    ] {
        let ckpt = dir.join(format!("ckpt-{name}"));
        let exr = dir.join(format!("{name}.exr"));
        let stats = dir.join(format!("{name}.json"));
        let mut child = render_command(&exr, &["--aov", "depth", "--checkpoint"])
            .arg(&ckpt)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start clustrace");
        // Kill it with SIGKILL once a checkpoint exists: no handler runs, nothing is tidied.
        let file = ckpt.join("checkpoint.bin");
        let deadline = Instant::now() + Duration::from_secs(120);
        while !file.exists() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        child.kill().expect("kill");
        let _ = child.wait();
        assert!(file.exists(), "no checkpoint within two minutes");
        assert!(
            !exr.exists(),
            "the render finished before it was killed: make it longer"
        );
        let err = run({
            let mut c = render_command(&exr, &["--aov", "depth", "--stats-json"]);
            c.arg(&stats).arg("--resume").arg(&ckpt).args(resume_args);
            c
        });
        assert!(err.contains("resuming"), "{err}");
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats")).expect("json");
        let resumed_at = json["totals"]["resumed_at_paths"]
            .as_u64()
            .expect("resumed_at");
        assert!(
            resumed_at > 0 && resumed_at < 48 * 32 * 256,
            "{name}: resumed at {resumed_at}"
        );
        assert!(
            std::fs::read(&exr).expect("resumed image") == std::fs::read(&whole).expect("whole"),
            "{name}: the resumed image differs from the uninterrupted one"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_checkpoint_of_another_render_is_refused_naming_the_difference() {
    let dir = temp_dir("resume-refused");
    let ckpt = dir.join("ckpt");
    let exr = dir.join("a.exr");
    let mut c = Command::new(binary("clustrace"));
    c.arg("render")
        .arg(repo_root().join("scenes/cornell-box.gltf"))
        .arg("-o")
        .arg(&exr)
        .args([
            "--width",
            "8",
            "--height",
            "8",
            "--spp",
            "2",
            "--checkpoint",
        ])
        .arg(&ckpt);
    run(c);
    let other = dir.join("b.exr");
    let out = Command::new(binary("clustrace"))
        .arg("render")
        .arg(repo_root().join("scenes/cornell-box.gltf"))
        .arg("-o")
        .arg(&other)
        .args(["--width", "8", "--height", "8", "--spp", "4", "--seed", "3"])
        .arg("--resume")
        .arg(&ckpt)
        .output()
        .expect("run");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("spp (saved 2, now 4)") && err.contains("seed (saved 0, now 3)"),
        "{err}"
    );
    assert!(!other.exists(), "nothing is written");
    // A missing checkpoint directory, the same way.
    let out = Command::new(binary("clustrace"))
        .arg("render")
        .arg(repo_root().join("scenes/cornell-box.gltf"))
        .arg("-o")
        .arg(&other)
        .arg("--resume")
        .arg(dir.join("nowhere"))
        .output()
        .expect("run");
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("cannot read the checkpoint"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!other.exists());
    let _ = std::fs::remove_dir_all(&dir);
}
