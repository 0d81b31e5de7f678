//! Scenes from people you don't trust: URIs that reach outside the scene's folder are refused
//! by name before anything is read (each case points at a valid buffer or image outside, which
//! the `gltf` crate alone would read and render), and sizes that would exhaust memory are
//! refused from their counts and headers, before anything is allocated (a process that tried
//! to allocate 10¹² vertices would abort, not print an error). Nothing is written.

use std::path::Path;

use base64::Engine;
use serde_json::{Value, json};

use crate::bad_input::Case;

/// The bundled scene with its buffer in `buffer.bin` beside a copy of the JSON, so that URIs
/// can point at it from anywhere.
fn external(c: &Case) -> (Value, Vec<u8>) {
    let (json, data) = Case::cornell();
    std::fs::write(c.dir.join("buffer.bin"), &data).expect("buffer");
    (json, data)
}

fn write(c: &Case, name: &str, json: &Value) -> std::path::PathBuf {
    let path = c.dir.join(name);
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).expect("dir");
    }
    std::fs::write(&path, serde_json::to_string(json).expect("json")).expect("write");
    path
}

#[test]
fn a_buffer_uri_outside_the_scene_folder_is_refused_by_name() {
    let c = Case::new("uri-buffer");
    let (mut json, _) = external(&c);
    // The control: the same file, inside the folder, renders.
    json["buffers"][0]["uri"] = json!("buffer.bin");
    let fine = write(&c, "fine.gltf", &json);
    let out = crate::bad_input::render(&fine, &c.dir.join("fine.exr"), &["--spp", "1"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::remove_file(c.dir.join("fine.exr")).expect("control output");

    let absolute = c.dir.join("buffer.bin").display().to_string();
    let cases = [
        (
            "absolute.gltf",
            absolute.clone(),
            "absolute paths are not read",
        ),
        (
            "scenes/up.gltf",
            "../buffer.bin".to_string(),
            "'..' leads out",
        ),
        (
            "scenes/encoded.gltf",
            "%2E%2E/buffer.bin".to_string(),
            "'..' leads out",
        ),
        (
            "file-url.gltf",
            format!("file://{absolute}"),
            "scheme 'file:'",
        ),
        (
            "http.gltf",
            "http://127.0.0.1:9/buffer.bin".to_string(),
            "scheme 'http:'",
        ),
    ];
    for (name, uri, why) in cases {
        json["buffers"][0]["uri"] = json!(uri);
        let scene = write(&c, name, &json);
        let expected = [&format!("buffer 0 URI '{uri}'")[..], why];
        c.assert_refused(&scene, &c.dir.join("out.exr"), &expected);
    }
    // A symlink inside a scene folder that leads out of it.
    std::fs::create_dir_all(c.dir.join("linked")).expect("dir");
    std::os::unix::fs::symlink(c.dir.join("buffer.bin"), c.dir.join("linked/buffer.bin"))
        .expect("symlink");
    json["buffers"][0]["uri"] = json!("buffer.bin");
    let scene = write(&c, "linked/scene.gltf", &json);
    c.assert_refused(
        &scene,
        &c.dir.join("out.exr"),
        &["buffer 0 URI 'buffer.bin'", "through a symlink"],
    );
}

/// A PNG that claims `width` × `height` RGB texels: its signature, header, a scrap of
/// image data and its end (a decoder reads the size before any image data).
fn png_header(width: u32, height: u32) -> Vec<u8> {
    fn crc32(bytes: &[u8]) -> u32 {
        let mut crc = !0u32;
        for &b in bytes {
            crc ^= u32::from(b);
            for _ in 0..8 {
                crc = if crc & 1 != 0 {
                    (crc >> 1) ^ 0xEDB8_8320
                } else {
                    crc >> 1
                };
            }
        }
        !crc
    }
    let mut header = width.to_be_bytes().to_vec();
    header.extend(height.to_be_bytes());
    header.extend([8, 2, 0, 0, 0]); // 8-bit RGB, deflate, no filter, no interlace
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    for (kind, body) in [
        (&b"IHDR"[..], &header[..]),
        (b"IDAT", &[0x78, 0x9c, 0x03, 0x00][..]),
        (b"IEND", &[]),
    ] {
        let chunk = [kind, body].concat();
        png.extend((body.len() as u32).to_be_bytes());
        png.extend(&chunk);
        png.extend(crc32(&chunk).to_be_bytes());
    }
    png
}

fn with_image(json: &mut Value, uri: &str) {
    json["images"] = json!([{ "uri": uri }]);
    json["textures"] = json!([{ "source": 0 }]);
    json["materials"][0]["pbrMetallicRoughness"]["baseColorTexture"] = json!({ "index": 0 });
}

#[test]
fn an_image_uri_outside_the_scene_folder_is_refused_by_name() {
    let c = Case::new("uri-image");
    let (mut json, data) = Case::cornell();
    // A real image outside: rendered here.
    let out = crate::bad_input::render(
        &crate::bad_input::repo_root_scene(),
        &c.dir.join("outside.exr"),
        &[
            "--spp",
            "1",
            "--png",
            &c.dir.join("outside.png").display().to_string(),
        ],
    );
    assert!(out.status.success());
    std::fs::remove_file(c.dir.join("outside.exr")).expect("exr");
    with_image(&mut json, "../outside.png");
    std::fs::create_dir_all(c.dir.join("scenes")).expect("dir");
    let scene = c.write_embedded("scenes/scene.gltf", json, &data);
    c.assert_refused(
        &scene,
        &c.dir.join("out.exr"),
        &["image 0 URI '../outside.png'", "'..' leads out"],
    );
}

#[test]
fn a_100k_by_100k_texture_is_refused_from_its_header() {
    let c = Case::new("texture-size");
    let (mut json, data) = Case::cornell();
    let png = png_header(100_000, 100_000);
    let uri = format!(
        "data:image/png;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(&png)
    );
    with_image(&mut json, &uri);
    let scene = c.write_embedded("huge-texture.gltf", json.clone(), &data);
    c.assert_refused(
        &scene,
        &c.dir.join("out.exr"),
        &[
            "image 0: 100000×100000 texels",
            "limit of 16384 (--max-texture-size)",
        ],
    );
    // The limit is the user's: a 64×64 texture under --max-texture-size 32.
    with_image(
        &mut json,
        &format!(
            "data:image/png;base64,{}",
            base64::engine::general_purpose::STANDARD.encode(png_header(64, 64))
        ),
    );
    let scene = c.write_embedded("small-texture.gltf", json, &data);
    c.assert_refused_with(
        &scene,
        &c.dir.join("out.exr"),
        &["--max-texture-size", "32"],
        &["image 0: 64×64 texels", "limit of 32"],
    );
}

#[test]
fn an_accessor_claiming_10_to_the_12_vertices_is_refused_before_allocation() {
    let c = Case::new("vertices");
    let (mut json, mut data) = Case::cornell();
    // A sparse accessor needs no buffer data for its count: one replaced vertex of 10¹².
    let at = data.len();
    data.extend(0u32.to_le_bytes());
    data.extend([0u8; 12]);
    json["buffers"][0]["byteLength"] = json!(data.len());
    let views = json["bufferViews"].as_array_mut().expect("views");
    views.push(json!({ "buffer": 0, "byteOffset": at, "byteLength": 4 }));
    views.push(json!({ "buffer": 0, "byteOffset": at + 4, "byteLength": 12 }));
    let (vi, vv) = (views.len() - 2, views.len() - 1);
    let accessors = json["accessors"].as_array_mut().expect("accessors");
    accessors.push(json!({
        "count": 1_000_000_000_000u64, "componentType": 5126, "type": "VEC3",
        "min": [0, 0, 0], "max": [1, 1, 1],
        "sparse": { "count": 1,
                    "indices": { "bufferView": vi, "componentType": 5125 },
                    "values": { "bufferView": vv } }
    }));
    let huge = accessors.len() - 1;
    json["meshes"][0]["primitives"][0]["attributes"]["POSITION"] = json!(huge);
    let scene = c.write_embedded("huge-accessor.gltf", json, &data);
    c.assert_refused(
        &scene,
        &c.dir.join("out.exr"),
        &[
            "1000000000000 vertices",
            "over the limit of 50000000 (--max-triangles)",
        ],
    );
}

#[test]
fn the_triangle_and_byte_limits_are_the_users() {
    let c = Case::new("limits");
    let scene = crate::bad_input::repo_root_scene();
    c.assert_refused_with(
        &scene,
        &c.dir.join("out.exr"),
        &["--max-triangles", "10"],
        &["over the limit of 10 (--max-triangles)"],
    );
    c.assert_refused_with(
        &scene,
        &c.dir.join("out.exr"),
        &["--max-buffer-bytes", "1000"],
        &[
            "cornell-box.gltf",
            "over the limit of 1000 (--max-buffer-bytes)",
        ],
    );
    // A buffer that declares more than the limit, before it is read.
    let (mut json, data) = Case::cornell();
    json["buffers"][0]["byteLength"] = json!(5u64 << 30);
    let big = c.write_embedded("declares.gltf", json, &data);
    c.assert_refused(
        &big,
        &c.dir.join("out.exr"),
        &[
            "buffer 0 declares: 5368709120 bytes",
            "(--max-buffer-bytes)",
        ],
    );
}

#[test]
fn a_node_cycle_or_a_hierarchy_too_deep_is_refused() {
    let c = Case::new("nodes");
    let (mut json, data) = Case::cornell();
    // A chain of 300 nodes below the scene's first.
    let nodes = json["nodes"].as_array_mut().expect("nodes");
    let first = nodes.len();
    for k in 0..300 {
        nodes.push(json!({ "children": [first + k + 1] }));
    }
    nodes.push(json!({}));
    json["scenes"][0]["nodes"] = json!([first]);
    let deep = c.write_embedded("deep.gltf", json.clone(), &data);
    c.assert_refused(&deep, &c.dir.join("out.exr"), &["deeper than 256"]);
    // A cycle: the last node's child is the first.
    let last = json["nodes"].as_array().expect("nodes").len() - 1;
    json["nodes"][last]["children"] = json!([first]);
    let cycle = c.write_embedded("cycle.gltf", json, &data);
    let out = crate::bad_input::render(&cycle, &c.dir.join("out.exr"), &["--spp", "1"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && !err.contains("panicked"), "{err}");
    assert!(!Path::new(&c.dir.join("out.exr")).exists());
}
