//! Bad input is refused at the boundary: an error naming the file and the problem, a
//! non-zero exit, and no output file.

use std::path::{Path, PathBuf};
use std::process::Command;

use base64::Engine;
use clustrace_tests::{binary, repo_root};

/// Runs `clustrace render SCENE -o OUTPUT` at 8×8 pixels with `extra` arguments.
pub(crate) fn render(scene: &Path, output: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(binary("clustrace"))
        .arg("render")
        .arg(scene)
        .arg("-o")
        .arg(output)
        .args(["--width", "8", "--height", "8"])
        .args(extra)
        .output()
        .expect("run clustrace")
}

pub(crate) struct Case {
    pub(crate) dir: PathBuf,
}

impl Case {
    pub(crate) fn new(name: &str) -> Case {
        let dir = std::env::temp_dir().join(format!("clustrace-bad-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("temp dir");
        Case { dir }
    }

    /// Renders `scene` to `output`; asserts failure, the words of the message, no output.
    pub(crate) fn assert_refused(&self, scene: &Path, output: &Path, expected: &[&str]) {
        self.assert_refused_with(scene, output, &[], expected);
    }

    /// [`Case::assert_refused`] with `extra` options.
    pub(crate) fn assert_refused_with(
        &self,
        scene: &Path,
        output: &Path,
        extra: &[&str],
        expected: &[&str],
    ) {
        let out = render(scene, output, &[&["--spp", "1"][..], extra].concat());
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success(),
            "accepted {}: {stderr}",
            scene.display()
        );
        assert!(!stderr.contains("panicked"), "panicked: {stderr}");
        for word in expected {
            assert!(stderr.contains(word), "message lacks '{word}': {stderr}");
        }
        assert!(!output.exists(), "an output file was written");
        let leftovers: Vec<_> = std::fs::read_dir(&self.dir)
            .expect("dir")
            .filter_map(Result::ok)
            .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
            .collect();
        assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
    }

    /// The bundled scene as JSON with its buffer decoded.
    pub(crate) fn cornell() -> (serde_json::Value, Vec<u8>) {
        let text = std::fs::read_to_string(repo_root().join("scenes/cornell-box.gltf"))
            .expect("bundled scene");
        let json: serde_json::Value = serde_json::from_str(&text).expect("json");
        let uri = json["buffers"][0]["uri"].as_str().expect("uri");
        let data = base64::engine::general_purpose::STANDARD
            .decode(uri.split(',').nth(1).expect("data"))
            .expect("base64");
        (json, data)
    }

    pub(crate) fn write_embedded(
        &self,
        name: &str,
        mut json: serde_json::Value,
        data: &[u8],
    ) -> PathBuf {
        let uri = format!(
            "data:application/octet-stream;base64,{}",
            base64::engine::general_purpose::STANDARD.encode(data)
        );
        json["buffers"][0]["uri"] = serde_json::Value::String(uri);
        let path = self.dir.join(name);
        std::fs::write(&path, serde_json::to_string(&json).expect("json")).expect("write");
        path
    }
}

impl Drop for Case {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

#[test]
fn missing_scene_file() {
    let c = Case::new("missing");
    let scene = c.dir.join("nowhere.gltf");
    c.assert_refused(
        &scene,
        &c.dir.join("out.exr"),
        &["nowhere.gltf", "No such file"],
    );
}

#[test]
fn malformed_json() {
    let c = Case::new("json");
    let scene = c.dir.join("broken.gltf");
    std::fs::write(
        &scene,
        "{ \"asset\": { \"version\": \"2.0\" }, \"nodes\": [ ",
    )
    .expect("write");
    c.assert_refused(
        &scene,
        &c.dir.join("out.exr"),
        &["broken.gltf", "invalid glTF"],
    );
}

#[test]
fn missing_and_truncated_buffers() {
    let c = Case::new("buffer");
    let (mut json, data) = Case::cornell();
    json["buffers"][0]["uri"] = serde_json::Value::String("gone.bin".into());
    let scene = c.dir.join("missing-buffer.gltf");
    std::fs::write(&scene, serde_json::to_string(&json).expect("json")).expect("write");
    c.assert_refused(
        &scene,
        &c.dir.join("out.exr"),
        &["missing-buffer.gltf", "gone.bin"],
    );

    // A buffer shorter than its declared length.
    std::fs::write(c.dir.join("short.bin"), &data[..data.len() / 2]).expect("write");
    json["buffers"][0]["uri"] = serde_json::Value::String("short.bin".into());
    let scene = c.dir.join("truncated.gltf");
    std::fs::write(&scene, serde_json::to_string(&json).expect("json")).expect("write");
    c.assert_refused(
        &scene,
        &c.dir.join("out.exr"),
        &["truncated.gltf", "buffer"],
    );

    // Declared length honest but a view reaching past the data.
    let mut json2 = Case::cornell().0;
    json2["bufferViews"][0]["byteLength"] = serde_json::json!(data.len() * 4);
    let scene = c.write_embedded("view-past-end.gltf", json2, &data);
    c.assert_refused(&scene, &c.dir.join("out.exr"), &["view-past-end.gltf"]);
}

#[test]
fn out_of_range_indices() {
    let c = Case::new("indices");
    let (json, mut data) = Case::cornell();
    // The first mesh's indices: accessor 2, its view's offset.
    let view = json["accessors"][2]["bufferView"].as_u64().expect("view") as usize;
    let offset = json["bufferViews"][view]["byteOffset"]
        .as_u64()
        .expect("offset") as usize;
    data[offset..offset + 4].copy_from_slice(&9999u32.to_le_bytes());
    let scene = c.write_embedded("bad-index.gltf", json, &data);
    c.assert_refused(
        &scene,
        &c.dir.join("out.exr"),
        &["bad-index.gltf", "index 9999 is out of range"],
    );
}

#[test]
fn nan_and_infinite_positions() {
    let c = Case::new("nan");
    for (name, value) in [("nan.gltf", f32::NAN), ("inf.gltf", f32::INFINITY)] {
        let (json, mut data) = Case::cornell();
        let view = json["accessors"][0]["bufferView"].as_u64().expect("view") as usize;
        let offset = json["bufferViews"][view]["byteOffset"]
            .as_u64()
            .expect("offset") as usize;
        data[offset + 4..offset + 8].copy_from_slice(&value.to_le_bytes());
        let scene = c.write_embedded(name, json, &data);
        c.assert_refused(&scene, &c.dir.join("out.exr"), &[name, "not finite"]);
    }
}

#[test]
fn unwritable_output_path() {
    let c = Case::new("output");
    let scene = repo_root().join("scenes/cornell-box.gltf");
    let output = c.dir.join("no-such-dir").join("out.exr");
    c.assert_refused(&scene, &output, &["out.exr", "cannot write output"]);
    // A directory in place of the output file.
    let dir_output = c.dir.join("a-dir.exr");
    std::fs::create_dir_all(&dir_output).expect("dir");
    let out = render(&scene, &dir_output, &["--spp", "1"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("a-dir.exr"));
}

#[test]
fn bad_settings_are_refused_before_rendering() {
    let c = Case::new("settings");
    let scene = repo_root().join("scenes/cornell-box.gltf");
    let output = c.dir.join("out.exr");
    for (args, named) in [
        (vec!["--background", "1,2"], "background"),
        (vec!["--spp", "0"], "spp"),
        (vec!["--camera", "5"], "camera"),
        (vec!["--threads", "0"], "threads"),
        (vec!["--cluster-eps=-1"], "cluster-eps"),
        (vec!["--cluster-eps", "nan"], "cluster-eps"),
        (vec!["--cluster-eps", "0"], "cluster-eps"),
        (vec!["--cluster-cell", "11"], "cluster-cell 11"),
        (vec!["--cluster-max", "0"], "cluster-max 0"),
        (
            vec!["--cluster-min", "512", "--cluster-max", "256"],
            "cluster-min 512",
        ),
    ] {
        let out = render(&scene, &output, &args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} accepted");
        assert!(stderr.contains(named), "{args:?}: {stderr}");
        assert!(!output.exists());
    }
}

#[test]
fn float_indices() {
    let c = Case::new("float-indices");
    let (mut json, data) = Case::cornell();
    json["accessors"][2]["componentType"] = serde_json::json!(5126);
    let scene = c.write_embedded("float-indices.gltf", json, &data);
    c.assert_refused(&scene, &c.dir.join("out.exr"), &["float-indices.gltf"]);
}

/// The bundled scene's path.
pub(crate) fn repo_root_scene() -> PathBuf {
    repo_root().join("scenes/cornell-box.gltf")
}
