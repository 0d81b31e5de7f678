//! The film: per-pixel sums of radiance samples, added in a fixed order by the caller, and
//! the image files: linear float EXR (RGBA) and an sRGB PNG preview, both written to a
//! temporary file beside the target and renamed, so no half-written image is ever visible.

use std::path::{Path, PathBuf};

use glam::Vec3;

use crate::error::{Error, Result};
use crate::light::luminance;
use crate::texture::linear_to_srgb;

/// Accumulated radiance and coverage per pixel.
#[derive(Clone, Debug)]
pub struct Film {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    sum: Vec<[f64; 4]>,
    /// Per pixel, the sum of the squared luminance of its samples (for error estimates).
    sum_sq: Vec<f64>,
    samples: Vec<u32>,
}

impl Film {
    /// An empty film of `width`×`height` pixels.
    pub fn new(width: u32, height: u32) -> Film {
        let n = width as usize * height as usize;
        Film {
            width,
            height,
            sum: vec![[0.0; 4]; n],
            sum_sq: vec![0.0; n],
            samples: vec![0; n],
        }
    }

    /// Adds one sample of radiance `l` and coverage `alpha` (1 if the camera ray hit) to
    /// pixel `pixel`. Callers add the samples of a pixel in increasing sample order.
    pub fn add(&mut self, pixel: u32, l: Vec3, alpha: f32) {
        let s = &mut self.sum[pixel as usize];
        s[0] += f64::from(l.x);
        s[1] += f64::from(l.y);
        s[2] += f64::from(l.z);
        s[3] += f64::from(alpha);
        let y = f64::from(luminance(l));
        self.sum_sq[pixel as usize] += y * y;
        self.samples[pixel as usize] += 1;
    }

    /// Samples added to `pixel`.
    pub fn samples(&self, pixel: u32) -> u32 {
        self.samples[pixel as usize]
    }

    /// The mean luminance of `pixel` and the estimated standard error of that mean (the
    /// sample standard deviation over √n); (0, ∞) with fewer than two samples.
    pub fn mean_and_error(&self, pixel: u32) -> (f64, f64) {
        let i = pixel as usize;
        let n = f64::from(self.samples[i]);
        if n < 2.0 {
            return (0.0, f64::INFINITY);
        }
        let s = &self.sum[i];
        let mean = (0.2126 * s[0] + 0.7152 * s[1] + 0.0722 * s[2]) / n;
        let var = ((self.sum_sq[i] - n * mean * mean) / (n - 1.0)).max(0.0);
        (mean, (var / n).sqrt())
    }

    /// The mean RGBA of every pixel, row by row from the top.
    pub fn pixels(&self) -> Vec<[f32; 4]> {
        self.sum
            .iter()
            .zip(&self.samples)
            .map(|(s, &n)| {
                let inv = if n == 0 { 0.0 } else { 1.0 / f64::from(n) };
                [
                    (s[0] * inv) as f32,
                    (s[1] * inv) as f32,
                    (s[2] * inv) as f32,
                    (s[3] * inv) as f32,
                ]
            })
            .collect()
    }
}

/// A temporary path beside `path`, in the same directory so that rename is atomic.
fn temporary_beside(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.{}.tmp", std::process::id()))
}

/// Writes through `write` to a temporary file beside `path`, then renames it into place; on
/// any error the temporary file is removed and `path` is untouched.
pub fn write_atomically(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let tmp = temporary_beside(path);
    let result = write(&tmp).and_then(|()| {
        std::fs::rename(&tmp, path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Checks that `path` can be created (its directory exists and is writable) before hours of
/// rendering go into it: creates and removes the temporary file that writing would use.
pub fn check_writable(path: &Path) -> Result<()> {
    let tmp = temporary_beside(path);
    std::fs::File::create(&tmp).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let _ = std::fs::remove_file(&tmp);
    if path.is_dir() {
        return Err(Error::Io {
            path: path.to_path_buf(),
            source: std::io::Error::other("is a directory"),
        });
    }
    Ok(())
}

/// Writes `pixels` (linear RGBA) as a 32-bit float OpenEXR file, atomically: RLE-compressed
/// 64×64 tiles in increasing order, so the same pixels always give the same bytes (the exr
/// crate's default order is "unspecified": tiles compressed in parallel are written as they
/// finish, and the file's bytes then depend on timing).
pub fn write_exr(path: &Path, width: u32, height: u32, pixels: &[[f32; 4]]) -> Result<()> {
    use exr::prelude::*;
    let encoding = Encoding {
        compression: Compression::RLE,
        blocks: Blocks::Tiles(Vec2(64, 64)),
        line_order: LineOrder::Increasing,
    };
    let channels = SpecificChannels::rgba(|Vec2(x, y): Vec2<usize>| {
        let p = pixels[y * width as usize + x];
        (p[0], p[1], p[2], p[3])
    });
    write_atomically(path, |tmp| {
        Image::from_encoded_channels((width as usize, height as usize), encoding, channels)
            .write()
            .to_file(tmp)
            .map_err(|e| crate::Error::Encode {
                path: path.to_path_buf(),
                message: e.to_string(),
            })
    })
}

/// Writes `pixels` as an 8-bit sRGB PNG preview (clamped, alpha dropped), atomically.
pub fn write_png(path: &Path, width: u32, height: u32, pixels: &[[f32; 4]]) -> Result<()> {
    let bytes: Vec<u8> = pixels
        .iter()
        .flat_map(|p| [p[0], p[1], p[2]])
        .map(|c| {
            (linear_to_srgb(if c.is_finite() {
                c.clamp(0.0, 1.0)
            } else {
                0.0
            }) * 255.0
                + 0.5) as u8
        })
        .collect();
    write_atomically(path, |tmp| {
        image::save_buffer_with_format(
            tmp,
            &bytes,
            width,
            height,
            image::ColorType::Rgb8,
            image::ImageFormat::Png,
        )
        .map_err(|e| Error::Encode {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
    })
}

/// Reads an RGBA OpenEXR file back as (width, height, pixels); used by tests and by the
/// convergence benchmark.
pub fn read_exr(path: &Path) -> Result<(u32, u32, Vec<[f32; 4]>)> {
    use exr::prelude::*;
    let image = read_first_rgba_layer_from_file(
        path,
        |resolution, _| {
            (
                resolution.width(),
                vec![[0f32; 4]; resolution.width() * resolution.height()],
            )
        },
        |(w, px), position, (r, g, b, a): (f32, f32, f32, f32)| {
            px[position.y() * *w + position.x()] = [r, g, b, a]
        },
    )
    .map_err(|e| crate::error::Error::Encode {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let size = image.layer_data.size;
    Ok((
        size.width() as u32,
        size.height() as u32,
        image.layer_data.channel_data.pixels.1,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_pixels_always_give_the_same_exr_bytes() {
        // Many tiles with different content, so parallel compression finishes out of order.
        let (w, h) = (640u32, 320u32);
        let pixels: Vec<[f32; 4]> = (0..w * h)
            .map(|i| {
                let v = (i.wrapping_mul(2_654_435_761) >> 20) as f32 / 4096.0;
                [v, (i % 7) as f32, if i % 3 == 0 { v } else { 0.0 }, 1.0]
            })
            .collect();
        let dir = std::env::temp_dir().join(format!("clustrace-exr-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let first = dir.join("first.exr");
        write_exr(&first, w, h, &pixels).expect("write");
        let want = std::fs::read(&first).expect("read");
        for k in 0..12 {
            let p = dir.join(format!("again-{k}.exr"));
            write_exr(&p, w, h, &pixels).expect("write");
            assert!(
                std::fs::read(&p).expect("read") == want,
                "write {k} differs"
            );
        }
        let (rw, rh, back) = read_exr(&first).expect("read back");
        assert_eq!((rw, rh), (w, h));
        assert!(
            back.iter()
                .zip(&pixels)
                .all(|(a, b)| a.map(f32::to_bits) == b.map(f32::to_bits))
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
