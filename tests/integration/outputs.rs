//! What a render writes besides its final RGBA: the AOV channels (albedo, normal, depth)
//! against a scene whose answers are known, read back by the exr crate and by OpenImageIO;
//! previews while rendering; the progress lines of a render whose stderr is not a terminal.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Mutex};

use glam::{Mat4, Vec3};

use clustrace_common::camera::CameraDesc;
use clustrace_common::film::{self, Aov, Film};
use clustrace_common::material::Material;
use clustrace_common::procedural::SceneBuilder;
use clustrace_coordinator::backend::LocalBackend;
use clustrace_coordinator::output::{Outputs, Preview};
use clustrace_coordinator::render::observer::Fanout;
use clustrace_coordinator::render::{self, Observer, PassDone, Position, Prepared, RenderSettings};
use clustrace_tests::{binary, render_film, repo_root, temp_dir};

const WALL_COLOR: Vec3 = Vec3::new(0.2, 0.5, 0.8);
const WALL_DISTANCE: f32 = 2.0;
const YFOV_DEG: f32 = 60.0;

/// A camera at the origin looking down −Z at a wall at z = −2 that fills the view, lit by a
/// white sky; its lower half-plane (y < 0) is turned 90° about X so it faces up (+Y), giving
/// a second normal.
fn wall_scene() -> Prepared {
    let mut b = SceneBuilder::default();
    let m = b.material(Material {
        name: "wall".into(),
        base_color: WALL_COLOR.extend(1.0),
        metallic: 0.0,
        roughness: 1.0,
        ..Material::default()
    });
    let z = -WALL_DISTANCE;
    b.mesh(m).quad(
        Vec3::new(-50.0, 0.0, z),
        Vec3::new(50.0, 0.0, z),
        Vec3::new(50.0, 50.0, z),
        Vec3::new(-50.0, 50.0, z),
    );
    // The floor y = −1 in front of the wall, facing up.
    b.mesh(m).quad(
        Vec3::new(-50.0, -1.0, z),
        Vec3::new(-50.0, -1.0, 0.5),
        Vec3::new(50.0, -1.0, 0.5),
        Vec3::new(50.0, -1.0, z),
    );
    b.mesh(m).quad(
        Vec3::new(-50.0, 0.0, z),
        Vec3::new(50.0, 0.0, z),
        Vec3::new(50.0, -1.0, z),
        Vec3::new(-50.0, -1.0, z),
    );
    b.camera = Some(CameraDesc {
        world: Mat4::IDENTITY,
        yfov: YFOV_DEG.to_radians(),
    });
    Prepared::new(b.to_scene())
}

#[test]
fn aovs_hold_the_first_hits_albedo_normal_and_depth() {
    let prepared = wall_scene();
    let (w, h) = (32u32, 32u32);
    let settings = RenderSettings {
        width: w,
        height: h,
        spp: 8,
        background: Vec3::ONE,
        aovs: true,
        ..RenderSettings::default()
    };
    let (film, _) = render_film(&prepared, &settings, 2);
    let aov = film.aov_image().expect("the film keeps AOVs");
    let tan = (YFOV_DEG.to_radians() * 0.5).tan();
    let mut checked = 0;
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as usize;
            // Every sample hits the same colour: the mean is that colour, exactly.
            assert_eq!(aov.albedo[i], WALL_COLOR, "albedo at ({x}, {y})");
            // Pixel rows wholly above the horizon (y = 0 on the wall) see only the wall.
            let top = 1.0 - 2.0 * y as f32 / h as f32; // NDC of the row's top edge
            let bottom = 1.0 - 2.0 * (y + 1) as f32 / h as f32;
            if bottom > 0.0 {
                assert_eq!(aov.normal[i], Vec3::Z, "wall normal at ({x}, {y})");
                // Depth of the wall along the ray through the pixel, within the pixel's
                // spread of directions.
                let (sx, sy) = (
                    (2.0 * (x as f32 + 0.5) / w as f32 - 1.0) * tan,
                    0.5 * (top + bottom) * tan,
                );
                let centre = WALL_DISTANCE * Vec3::new(sx, sy, 1.0).length();
                assert!(
                    (aov.depth[i] - centre).abs() < 0.02 * centre,
                    "depth at ({x}, {y}): {} against {centre}",
                    aov.depth[i]
                );
                checked += 1;
            }
        }
    }
    assert!(checked >= 15 * 32, "{checked} wall pixels checked");
    // The floor (bottom row, centre) faces up.
    let i = ((h - 1) * w + w / 2) as usize;
    assert!(
        aov.normal[i].abs_diff_eq(Vec3::Y, 1e-6),
        "floor normal {}",
        aov.normal[i]
    );
    // The sky: where nothing is hit the depth is infinite and albedo and normal zero.
    let mut sky = SceneBuilder {
        camera: Some(CameraDesc {
            world: Mat4::IDENTITY,
            yfov: 1.0,
        }),
        ..SceneBuilder::default()
    };
    let m = sky.material(Material::default());
    sky.mesh(m).quad(
        Vec3::new(0.0, 0.0, 5.0),
        Vec3::new(1.0, 0.0, 5.0),
        Vec3::new(1.0, 1.0, 5.0),
        Vec3::new(0.0, 1.0, 5.0),
    );
    let (film, _) = render_film(&Prepared::new(sky.to_scene()), &settings, 1);
    let aov = film.aov_image().expect("AOVs");
    assert!(aov.depth.iter().all(|d| d.is_infinite()));
    assert!(
        aov.albedo
            .iter()
            .chain(&aov.normal)
            .all(|v| *v == Vec3::ZERO)
    );
}

/// Renders the bundled scene through the command line with `extra` options.
fn cli_render(exr: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(binary("clustrace"))
        .arg("render")
        .arg(repo_root().join("scenes/cornell-box.gltf"))
        .arg("-o")
        .arg(exr)
        .args(["--width", "24", "--height", "16", "--threads", "2"])
        .args(extra)
        .output()
        .expect("run clustrace")
}

fn stderr(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn the_exr_carries_the_aov_channels_and_an_oiio_reader_reads_them() {
    let dir = temp_dir("aov-exr");
    let exr = dir.join("aov.exr");
    let plain = dir.join("plain.exr");
    let out = cli_render(&exr, &["--spp", "4", "--aov", "albedo,normal,depth"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let out = cli_render(&plain, &["--spp", "4"]);
    assert!(out.status.success(), "{}", stderr(&out));

    let (w, h, channels) = film::read_exr_channels(&exr).expect("read back");
    assert_eq!((w, h), (24, 16));
    let names: Vec<&str> = channels.iter().map(|(n, _)| n.as_str()).collect();
    for want in [
        "R", "G", "B", "A", "albedo.R", "albedo.G", "albedo.B", "N.X", "N.Y", "N.Z", "Z",
    ] {
        assert!(names.contains(&want), "{want} missing from {names:?}");
    }
    let channel = |name: &str| &channels.iter().find(|(n, _)| n == name).expect(name).1;
    // The colour channels are the plain render's, bit for bit: AOVs change no sample.
    let (_, _, rgba) = film::read_exr(&plain).expect("plain");
    for (c, name) in ["R", "G", "B", "A"].iter().enumerate() {
        let got: Vec<u32> = channel(name).iter().map(|v| v.to_bits()).collect();
        let want: Vec<u32> = rgba.iter().map(|p| p[c].to_bits()).collect();
        assert_eq!(got, want, "channel {name}");
    }
    // Depth is finite and positive exactly where some sample hit (alpha > 0): the wide image
    // sees past the box's sides.
    let z = channel("Z");
    for (z, a) in z.iter().zip(channel("A")) {
        assert_eq!(z.is_finite(), *a > 0.0, "depth {z} with alpha {a}");
        assert!(*z > 0.0);
    }
    assert!(z.iter().filter(|z| z.is_finite()).count() > z.len() / 2);
    assert!(channel("albedo.R").iter().all(|a| (0.0..=1.0).contains(a)));
    let nz = channel("N.Z");
    assert!(
        nz.iter().any(|&z| z > 0.99),
        "the back wall faces the camera"
    );

    // An OpenImageIO reader (the Python module from PyPI, installed by .ci/run) sees the
    // same channels and values, and knows Z as the depth channel.
    let script = r#"
import sys, OpenImageIO as oiio
i = oiio.ImageInput.open(sys.argv[1])
s = i.spec()
px = i.read_image(format="float")
print(s.width, s.height, s.z_channel, s.alpha_channel)
print(",".join(s.channelnames))
print(repr(float(px[7, 5, list(s.channelnames).index("N.Z")])))
"#;
    match Command::new("python3")
        .args(["-c", script])
        .arg(&exr)
        .output()
    {
        Ok(o) if o.status.success() => {
            let text = String::from_utf8_lossy(&o.stdout);
            let lines: Vec<&str> = text.lines().collect();
            let head: Vec<&str> = lines[0].split(' ').collect();
            assert_eq!(head[..2], ["24", "16"]);
            let oiio_names: Vec<&str> = lines[1].split(',').collect();
            let z_index: usize = head[2].parse().expect("z channel");
            assert_eq!(oiio_names[z_index], "Z", "OpenImageIO's depth channel");
            assert_eq!(oiio_names[head[3].parse::<usize>().expect("alpha")], "A");
            let v: f32 = lines[2].parse().expect("value");
            assert_eq!(v, nz[7 * 24 + 5], "N.Z at (5, 7) as OpenImageIO reads it");
        }
        Ok(o) => eprintln!(
            "skipped the OpenImageIO read-back: {}",
            String::from_utf8_lossy(&o.stderr)
                .lines()
                .last()
                .unwrap_or("")
        ),
        Err(e) => eprintln!("skipped the OpenImageIO read-back: python3: {e}"),
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_unknown_aov_is_refused_by_name() {
    let dir = temp_dir("aov-bad");
    let exr = dir.join("x.exr");
    let out = cli_render(&exr, &["--aov", "albedo,motion"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("'motion'"), "{}", stderr(&out));
    assert!(!exr.exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// Reads the preview the moment it is written and compares it with the film.
struct PreviewChecker {
    exr: PathBuf,
    seen: Mutex<Vec<(u64, bool)>>,
}

impl Observer for PreviewChecker {
    fn pass_done(&self, report: &PassDone, film: &Film, _position: &Position) {
        let on_disk = film::read_exr(&self.exr).ok().map(|(_, _, p)| p);
        let same = on_disk.as_deref() == Some(&film.pixels()[..]);
        self.seen.lock().expect("lock").push((report.pass, same));
    }
}

#[test]
fn previews_are_the_image_so_far_after_every_n_passes() {
    let dir = temp_dir("preview");
    let prepared = Prepared::new(clustrace_common::procedural::cornell_box().to_scene());
    let settings = RenderSettings {
        width: 16,
        height: 16,
        spp: 8,
        max_paths_in_flight: 256, // one sample of every pixel per pass: 8 passes
        ..RenderSettings::default()
    };
    let exr = dir.join("preview.exr");
    let preview = Arc::new(Preview {
        outputs: Outputs {
            exr: exr.clone(),
            png: Some(dir.join("preview.png")),
            aovs: vec![Aov::Depth],
        },
        every: 3,
        written: Default::default(),
    });
    let checker = Arc::new(PreviewChecker {
        exr,
        seen: Mutex::new(Vec::new()),
    });
    let fanout = Fanout(vec![preview.clone(), checker.clone()]);
    let backend = LocalBackend::new(prepared.bvh.clone());
    let out = render::render(&prepared, &settings, &backend, &fanout).expect("render");
    let seen = checker.seen.lock().expect("lock").clone();
    assert_eq!(seen.len(), 8, "one report per pass");
    // After passes 3 and 6 the file on disk is the film of that moment; not after the last
    // pass (the final image is the caller's), and the film moves on after each preview.
    for (pass, same) in &seen {
        let written_now = (pass + 1) % 3 == 0 && *pass < 7;
        assert_eq!(*same, written_now, "pass {pass}: {seen:?}");
    }
    assert_eq!(
        preview.written.load(std::sync::atomic::Ordering::Relaxed),
        2
    );
    assert!(dir.join("preview.png").exists());
    assert!(out.film.pixels().iter().any(|p| p[0] > 0.0));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn without_a_terminal_progress_is_one_line_per_pass_and_quiet_prints_nothing() {
    let dir = temp_dir("progress");
    let exr = dir.join("p.exr");
    // 24×16 pixels × 4 spp = 1536 paths in passes of 512: three passes.
    let out = cli_render(&exr, &["--spp", "4", "--paths-in-flight", "512"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stderr(&out);
    let lines: Vec<&str> = text
        .lines()
        .filter(|l| l.starts_with("clustrace: pass "))
        .collect();
    assert_eq!(lines.len(), 3, "{text}");
    assert!(
        lines[0].starts_with("clustrace: pass 1/3: 512 of 1536 paths"),
        "{text}"
    );
    assert!(lines[2].contains("1536 of 1536 paths (100.0 %)"), "{text}");
    assert!(
        lines
            .iter()
            .all(|l| l.contains("M rays/s") && l.contains("eta"))
    );
    let out = cli_render(&exr, &["--spp", "4", "--paths-in-flight", "512", "--quiet"]);
    assert!(out.status.success());
    assert_eq!(stderr(&out), "", "--quiet prints nothing");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn on_a_terminal_progress_is_bars_for_the_render_and_the_pass_depths() {
    // `script` (util-linux) runs the render on a pseudo-terminal.
    if Command::new("script").arg("--version").output().is_err() {
        eprintln!("skipped: no `script` to give the render a terminal");
        return;
    }
    let dir = temp_dir("progress-tty");
    let command = format!(
        "{} render {} -o {} --width 24 --height 16 --spp 8 --paths-in-flight 384 --threads 2",
        binary("clustrace").display(),
        repo_root().join("scenes/cornell-box.gltf").display(),
        dir.join("t.exr").display()
    );
    let out = Command::new("script")
        .args(["-q", "-e", "-c", &command, "/dev/null"])
        .output()
        .expect("run script");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    // What a person sees, without the terminal's escape sequences.
    let raw = String::from_utf8_lossy(&out.stdout);
    let mut text = String::new();
    let mut chars = raw.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for e in chars.by_ref() {
                if e.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            text.push(c);
        }
    }
    assert!(text.contains("of 3,072 paths"), "the render's bar: {text}");
    assert!(text.contains("M rays/s, eta "), "{text}");
    assert!(
        text.contains("pass 1 depth 0/7: 384 rays + "),
        "the depth bar: {text}"
    );
    assert!(
        !text.contains("clustrace: pass "),
        "no log lines on a terminal"
    );
    assert!(dir.join("t.exr").exists());
    let _ = std::fs::remove_dir_all(&dir);
}
