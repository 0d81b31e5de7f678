//! What a glTF file may make the loader read and allocate, checked before it does either.
//!
//! **URIs.** Only `data:` URIs and relative paths that stay inside the scene's folder are
//! read. Refused, with an error naming the URI: any other scheme (`file:`, `http:`, …),
//! absolute paths, `..` that leaves the folder, symlinks (or anything else) whose real path
//! lies outside it, and files that are not regular files (a FIFO, `/dev/zero` through a
//! link). The `gltf` crate on its own would read `/etc/passwd` for the URI `/etc/passwd`.
//!
//! **Limits** ([`LoadLimits`], defaults sized for 24 GiB): the scene file's size, every
//! buffer's declared and actual size, every image's width, height and texel total (from its
//! header, before it is decoded), and the triangle total (from accessor counts, before any
//! vertex is read, instancing included). A file that claims 10¹² vertices or a
//! 100 000 × 100 000 texture is refused in milliseconds.

use std::path::{Component, Path, PathBuf};

use base64::Engine;

use crate::error::{Error, Result};

/// Bounds on what one scene may make the loader read and allocate.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LoadLimits {
    /// Largest scene file (`.gltf` or `.glb`), in bytes.
    pub max_file_bytes: u64,
    /// Largest buffer, declared or on disk, in bytes.
    pub max_buffer_bytes: u64,
    /// Most triangles in the scene, all instances counted.
    pub max_triangles: u64,
    /// Largest texture width or height, in texels.
    pub max_texture_side: u32,
    /// Most texels over all images (each is 16 bytes once decoded).
    pub max_texels: u64,
}

impl Default for LoadLimits {
    /// Sized for a 24 GiB machine: 50 M triangles (the 20 M benchmark scene peaks at 8.1 GB),
    /// 4 GiB per buffer and file, 16384² per texture and 2²⁹ texels (8 GiB decoded) in all.
    fn default() -> Self {
        LoadLimits {
            max_file_bytes: 4 << 30,
            max_buffer_bytes: 4 << 30,
            max_triangles: 50_000_000,
            max_texture_side: 16384,
            max_texels: 1 << 29,
        }
    }
}

/// Where a URI's bytes come from, once allowed.
pub enum Allowed {
    /// A `data:` URI: the bytes are in the file.
    Data,
    /// A file inside the scene's folder, its real path.
    File(PathBuf),
}

/// Percent-decodes `s` (`%20` → space), as the `gltf` crate does before it reads a path.
fn percent_decode(s: &str) -> Option<String> {
    let bytes = s.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'%' {
            let hex = std::str::from_utf8(bytes.get(i + 1..i + 3)?).ok()?;
            out.push(u8::from_str_radix(hex, 16).ok()?);
            i += 3;
        } else {
            out.push(bytes[i]);
            i += 1;
        }
    }
    String::from_utf8(out).ok()
}

/// Checks the URI `uri` of `what` (e.g. "buffer 0") in the scene `scene` whose folder is
/// `base`: which bytes it may read, or an error naming it.
pub fn check_uri(scene: &Path, base: &Path, what: &str, uri: &str) -> Result<Allowed> {
    let refuse = |why: &str| Error::Gltf {
        path: scene.to_path_buf(),
        message: format!(
            "{what} URI '{uri}': {why}; only data: URIs and relative paths inside the scene's folder are read"
        ),
    };
    if uri.starts_with("data:") {
        return Ok(Allowed::Data);
    }
    if let Some((scheme, _)) = uri.split_once(':') {
        return Err(refuse(&format!("the URL scheme '{scheme}:' is not read")));
    }
    let decoded = percent_decode(uri).ok_or_else(|| refuse("bad percent-encoding"))?;
    let relative = Path::new(&decoded);
    if decoded.starts_with('/') || decoded.starts_with('\\') || relative.is_absolute() {
        return Err(refuse("absolute paths are not read"));
    }
    // Lexically: `..` may not climb above the folder.
    let mut depth = 0i32;
    for c in relative.components() {
        match c {
            Component::ParentDir => depth -= 1,
            Component::Normal(_) => depth += 1,
            Component::CurDir => {}
            Component::RootDir | Component::Prefix(_) => {
                return Err(refuse("absolute paths are not read"));
            }
        }
        if depth < 0 {
            return Err(refuse("'..' leads out of the scene's folder"));
        }
    }
    // Really: after symlinks, the file must lie inside the folder, and be a regular file.
    let folder = base.canonicalize().map_err(|source| Error::Io {
        path: base.to_path_buf(),
        source,
    })?;
    let file = base.join(relative);
    let Ok(real) = file.canonicalize() else {
        // Missing: the loader's own error names it.
        return Ok(Allowed::File(file));
    };
    if !real.starts_with(&folder) {
        return Err(refuse(&format!(
            "it leads out of the scene's folder (to {}) through a symlink",
            real.display()
        )));
    }
    if !real.is_file() {
        return Err(refuse("not a regular file"));
    }
    Ok(Allowed::File(real))
}

/// Checks what the `gltf` crate (1.4.1) unwraps without checking, found by the `gltf_load`
/// fuzz target: each primitive's POSITION accessor must exist (its validation indexes it to
/// look at its bounds), and each image must have a URI or a buffer view with a MIME type
/// (`Image::source` unwraps them).
pub fn check_before_validation(scene: &Path, document: &gltf::Document) -> Result<()> {
    let json = document.as_json();
    for (i, image) in json.images.iter().enumerate() {
        let why = match (&image.buffer_view, &image.uri, &image.mime_type) {
            (Some(_), _, None) => "a buffer view but no mimeType",
            (None, None, _) => "neither a uri nor a buffer view",
            _ => continue,
        };
        return Err(Error::Gltf {
            path: scene.to_path_buf(),
            message: format!("image {i}: has {why}"),
        });
    }
    for (m, mesh) in json.meshes.iter().enumerate() {
        for (p, primitive) in mesh.primitives.iter().enumerate() {
            let position = primitive
                .attributes
                .get(&gltf::json::validation::Checked::Valid(
                    gltf::Semantic::Positions,
                ));
            if let Some(index) = position
                && index.value() >= json.accessors.len()
            {
                return Err(Error::Gltf {
                    path: scene.to_path_buf(),
                    message: format!(
                        "mesh {m} primitive {p}: POSITION accessor {} does not exist ({} accessors)",
                        index.value(),
                        json.accessors.len()
                    ),
                });
            }
        }
    }
    Ok(())
}

/// Checks the scene file's size before it is read.
pub fn check_file_size(path: &Path, limits: &LoadLimits) -> Result<()> {
    let meta = std::fs::metadata(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    if !meta.is_file() {
        return Err(Error::Gltf {
            path: path.to_path_buf(),
            message: "not a regular file".into(),
        });
    }
    if meta.len() > limits.max_file_bytes {
        return Err(Error::Gltf {
            path: path.to_path_buf(),
            message: format!(
                "{} bytes, over the limit of {} (--max-buffer-bytes)",
                meta.len(),
                limits.max_file_bytes
            ),
        });
    }
    Ok(())
}

/// Checks every buffer's URI and size before any is read.
pub fn check_buffers(
    scene: &Path,
    base: &Path,
    document: &gltf::Document,
    limits: &LoadLimits,
) -> Result<()> {
    let over = |what: String, bytes: u64| Error::Gltf {
        path: scene.to_path_buf(),
        message: format!(
            "{what}: {bytes} bytes, over the limit of {} (--max-buffer-bytes)",
            limits.max_buffer_bytes
        ),
    };
    for buffer in document.buffers() {
        let what = format!("buffer {}", buffer.index());
        if buffer.length() as u64 > limits.max_buffer_bytes {
            return Err(over(format!("{what} declares"), buffer.length() as u64));
        }
        if let gltf::buffer::Source::Uri(uri) = buffer.source()
            && let Allowed::File(file) = check_uri(scene, base, &what, uri)?
            && let Ok(meta) = std::fs::metadata(&file)
            && meta.len() > limits.max_buffer_bytes
        {
            return Err(over(format!("{what} ({uri}) holds"), meta.len()));
        }
    }
    Ok(())
}

/// The encoded bytes of `image`, read within the rules above.
fn encoded_image(
    scene: &Path,
    base: &Path,
    image: &gltf::Image,
    buffers: &[gltf::buffer::Data],
) -> Result<Option<Vec<u8>>> {
    let what = format!("image {}", image.index());
    Ok(match image.source() {
        gltf::image::Source::View { view, .. } => {
            // The gltf crate slices the view unchecked when it decodes the image (found by
            // the `gltf_load` fuzz target): a view past its buffer's end is refused here.
            let bytes = buffers.get(view.buffer().index()).and_then(|b| {
                b.0.get(view.offset()..view.offset().checked_add(view.length())?)
            });
            match bytes {
                Some(b) => Some(b.to_vec()),
                None => {
                    return Err(Error::Gltf {
                        path: scene.to_path_buf(),
                        message: format!(
                            "{what}: buffer view {} reads past the end of buffer {}",
                            view.index(),
                            view.buffer().index()
                        ),
                    });
                }
            }
        }
        gltf::image::Source::Uri { uri, .. } => match check_uri(scene, base, &what, uri)? {
            Allowed::Data => uri
                .split_once(";base64,")
                .and_then(|(_, b64)| base64::engine::general_purpose::STANDARD.decode(b64).ok()),
            Allowed::File(file) => std::fs::read(file).ok(),
        },
    })
}

/// Checks every image's URI, and its size from its header, before any is decoded.
pub fn check_images(
    scene: &Path,
    base: &Path,
    document: &gltf::Document,
    buffers: &[gltf::buffer::Data],
    limits: &LoadLimits,
) -> Result<()> {
    let mut texels = 0u64;
    for image in document.images() {
        let Some(bytes) = encoded_image(scene, base, &image, buffers)? else {
            continue; // unreadable: the import names it
        };
        let Ok((w, h)) = image::ImageReader::new(std::io::Cursor::new(&bytes))
            .with_guessed_format()
            .map_err(|_| ())
            .and_then(|r| r.into_dimensions().map_err(|_| ()))
        else {
            continue; // not an image the decoder knows: the import names it
        };
        let refuse = |why: String| Error::Gltf {
            path: scene.to_path_buf(),
            message: format!("image {}: {w}×{h} texels: {why}", image.index()),
        };
        if w.max(h) > limits.max_texture_side {
            return Err(refuse(format!(
                "wider or taller than the limit of {} (--max-texture-size)",
                limits.max_texture_side
            )));
        }
        texels += u64::from(w) * u64::from(h);
        if texels > limits.max_texels {
            return Err(refuse(format!(
                "the images hold more than the limit of {} texels in all",
                limits.max_texels
            )));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percent_decoding_is_the_one_the_gltf_crate_applies() {
        assert_eq!(percent_decode("a%20b.bin").as_deref(), Some("a b.bin"));
        assert_eq!(percent_decode("%2e%2e/x").as_deref(), Some("../x"));
        assert_eq!(percent_decode("bad%2"), None);
        assert_eq!(percent_decode("bad%zz"), None);
    }

    #[test]
    fn uris_that_leave_the_folder_are_refused_by_name() {
        let dir = std::env::temp_dir().join(format!("clustrace-guard-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("sub")).expect("dir");
        std::fs::write(dir.join("sub/in.bin"), b"x").expect("file");
        let scene = dir.join("s.gltf");
        let ok = |uri: &str| check_uri(&scene, &dir, "buffer 0", uri).is_ok();
        let why = |uri: &str| match check_uri(&scene, &dir, "buffer 0", uri) {
            Err(e) => e.to_string(),
            Ok(_) => String::new(),
        };
        assert!(ok("data:application/octet-stream;base64,AAAA"));
        assert!(ok("sub/in.bin"));
        assert!(ok("sub/../sub/in.bin"));
        assert!(ok("missing.bin"), "missing files are the loader's to name");
        assert!(why("/etc/passwd").contains("'/etc/passwd': absolute paths"));
        assert!(why("../x.bin").contains("'..' leads out"));
        assert!(why("sub/../../x.bin").contains("'..' leads out"));
        assert!(why("%2e%2e/x.bin").contains("'..' leads out"));
        assert!(why("file:///etc/passwd").contains("scheme 'file:'"));
        assert!(why("https://example.com/a.bin").contains("scheme 'https:'"));
        assert!(why("C:\\x.bin").contains("scheme 'C:'"));
        assert!(why("sub").contains("not a regular file"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
