//! The film: per-pixel sums of radiance samples, added in a fixed order by the caller (and,
//! when asked for, sums of what each sample's camera ray hit first: the AOVs), its exact
//! byte encoding for checkpoints, and the image files: linear float EXR (RGBA, plus AOV
//! channels) and an sRGB PNG preview, all written to a temporary file beside the target and
//! renamed, so no half-written file is ever visible.

use std::path::{Path, PathBuf};

use glam::Vec3;

use crate::error::{Error, Result};
use crate::light::luminance;
use crate::texture::linear_to_srgb;

/// What the camera ray of one sample hit first: the arbitrary output variables (AOVs) that
/// denoisers and compositors read. All zero where the camera ray missed.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FirstHit {
    /// The surface's base colour (texture included).
    pub albedo: Vec3,
    /// The unit shading normal in world space, facing the camera.
    pub normal: Vec3,
    /// Distance from the camera along the ray.
    pub depth: f32,
}

/// Values per pixel of the AOV sums: albedo (3), normal (3), depth (1).
const AOV_SUMS: usize = 7;

/// Accumulated radiance and coverage per pixel.
#[derive(Clone, Debug, PartialEq)]
pub struct Film {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    sum: Vec<[f64; 4]>,
    /// Per pixel, the sum of the squared luminance of its samples (for error estimates).
    sum_sq: Vec<f64>,
    samples: Vec<u32>,
    /// Per pixel, the sums of the samples' first hits, when AOVs are kept.
    aovs: Option<Vec<[f64; AOV_SUMS]>>,
}

/// The AOVs of an image, per pixel row by row: the mean albedo and normal over all samples
/// (zero where a sample missed, as colour and alpha are), and the mean depth over the
/// samples that hit (infinite where none did).
#[derive(Clone, Debug, PartialEq)]
pub struct AovImage {
    /// Mean albedo.
    pub albedo: Vec<Vec3>,
    /// Mean shading normal (not renormalised).
    pub normal: Vec<Vec3>,
    /// Mean depth of the hits.
    pub depth: Vec<f32>,
}

/// Leading bytes of an encoded film.
const FILM_MAGIC: &[u8; 8] = b"CTFILM01";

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
            aovs: None,
        }
    }

    /// An empty film that also sums each sample's first hit ([`Film::add_first_hit`]).
    pub fn with_aovs(width: u32, height: u32) -> Film {
        Film {
            aovs: Some(vec![[0.0; AOV_SUMS]; width as usize * height as usize]),
            ..Film::new(width, height)
        }
    }

    /// Whether the film sums first hits.
    pub fn has_aovs(&self) -> bool {
        self.aovs.is_some()
    }

    /// Adds the first hit of a sample of `pixel` (nothing if the film keeps no AOVs).
    /// Callers add them in the order of the samples, as with [`Film::add`].
    pub fn add_first_hit(&mut self, pixel: u32, first: &FirstHit) {
        if let Some(aovs) = &mut self.aovs {
            let s = &mut aovs[pixel as usize];
            let values = [
                first.albedo.x,
                first.albedo.y,
                first.albedo.z,
                first.normal.x,
                first.normal.y,
                first.normal.z,
                first.depth,
            ];
            for (s, v) in s.iter_mut().zip(values) {
                *s += f64::from(v);
            }
        }
    }

    /// The AOVs so far, if the film keeps them.
    pub fn aov_image(&self) -> Option<AovImage> {
        let aovs = self.aovs.as_ref()?;
        let mut image = AovImage {
            albedo: Vec::with_capacity(aovs.len()),
            normal: Vec::with_capacity(aovs.len()),
            depth: Vec::with_capacity(aovs.len()),
        };
        for ((a, &n), s) in aovs.iter().zip(&self.samples).zip(&self.sum) {
            let inv = if n == 0 { 0.0 } else { 1.0 / f64::from(n) };
            let v = |i: usize| (a[i] * inv) as f32;
            image.albedo.push(Vec3::new(v(0), v(1), v(2)));
            image.normal.push(Vec3::new(v(3), v(4), v(5)));
            // s[3] sums alpha: the number of samples whose camera ray hit.
            image.depth.push(if s[3] > 0.0 {
                (a[6] / s[3]) as f32
            } else {
                f32::INFINITY
            });
        }
        Some(image)
    }

    /// The film's exact state as bytes (little-endian): what a checkpoint stores, so that a
    /// resumed render continues from the same sums to the bit.
    pub fn encode(&self) -> Vec<u8> {
        let n = self.sum.len();
        let per_pixel = 8 * 5 + 4 + if self.aovs.is_some() { 8 * AOV_SUMS } else { 0 };
        let mut out = Vec::with_capacity(17 + n * per_pixel);
        out.extend_from_slice(FILM_MAGIC);
        out.extend_from_slice(&self.width.to_le_bytes());
        out.extend_from_slice(&self.height.to_le_bytes());
        out.push(u8::from(self.aovs.is_some()));
        for i in 0..n {
            for v in self.sum[i].iter().chain([&self.sum_sq[i]]) {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.extend_from_slice(&self.samples[i].to_le_bytes());
            if let Some(aovs) = &self.aovs {
                for v in &aovs[i] {
                    out.extend_from_slice(&v.to_le_bytes());
                }
            }
        }
        out
    }

    /// The film [`Film::encode`] wrote; `Err` names what is wrong with `bytes`.
    pub fn decode(bytes: &[u8]) -> std::result::Result<Film, String> {
        if bytes.len() < 17 || &bytes[..8] != FILM_MAGIC {
            return Err("not an encoded film".into());
        }
        let u32_at = |i: usize| u32::from_le_bytes(bytes[i..i + 4].try_into().unwrap_or([0; 4]));
        let (width, height) = (u32_at(8), u32_at(12));
        let with_aovs = match bytes[16] {
            0 => false,
            1 => true,
            b => return Err(format!("bad AOV flag {b}")),
        };
        let n = width as usize * height as usize;
        let per_pixel = 8 * 5 + 4 + if with_aovs { 8 * AOV_SUMS } else { 0 };
        if Some(bytes.len() - 17) != n.checked_mul(per_pixel) {
            return Err(format!(
                "{} bytes for a {width}x{height} film, {} expected",
                bytes.len(),
                17 + n * per_pixel
            ));
        }
        let mut film = if with_aovs {
            Film::with_aovs(width, height)
        } else {
            Film::new(width, height)
        };
        let f64_at =
            |px: &[u8], i: usize| f64::from_le_bytes(px[i..i + 8].try_into().unwrap_or([0; 8]));
        for (i, px) in bytes[17..].chunks_exact(per_pixel).enumerate() {
            for c in 0..4 {
                film.sum[i][c] = f64_at(px, 8 * c);
            }
            film.sum_sq[i] = f64_at(px, 32);
            film.samples[i] = u32::from_le_bytes(px[40..44].try_into().unwrap_or([0; 4]));
            if let Some(aovs) = &mut film.aovs {
                for (k, v) in aovs[i].iter_mut().enumerate() {
                    *v = f64_at(px, 44 + 8 * k);
                }
            }
        }
        Ok(film)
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

/// The encoding of every EXR written: RLE-compressed 64×64 tiles in increasing order.
fn exr_encoding() -> exr::prelude::Encoding {
    use exr::prelude::*;
    Encoding {
        compression: Compression::RLE,
        blocks: Blocks::Tiles(Vec2(64, 64)),
        line_order: LineOrder::Increasing,
    }
}

/// Writes `pixels` (linear RGBA) as a 32-bit float OpenEXR file, atomically: RLE-compressed
/// 64×64 tiles in increasing order, so the same pixels always give the same bytes (the exr
/// crate's default order is "unspecified": tiles compressed in parallel are written as they
/// finish, and the file's bytes then depend on timing).
pub fn write_exr(path: &Path, width: u32, height: u32, pixels: &[[f32; 4]]) -> Result<()> {
    use exr::prelude::*;
    let encoding = exr_encoding();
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

/// An AOV the EXR can carry besides RGBA.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Aov {
    /// Base colour of the first hit: channels `albedo.R`, `albedo.G`, `albedo.B`.
    Albedo,
    /// World-space shading normal of the first hit, facing the camera: `N.X`, `N.Y`, `N.Z`.
    Normal,
    /// Distance from the camera to the first hit, infinite where nothing was hit: `Z`, the
    /// OpenEXR standard depth channel.
    Depth,
}

impl Aov {
    /// The name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Aov::Albedo => "albedo",
            Aov::Normal => "normal",
            Aov::Depth => "depth",
        }
    }

    /// The AOV called `name` on the command line.
    pub fn parse(name: &str) -> Option<Aov> {
        [Aov::Albedo, Aov::Normal, Aov::Depth]
            .into_iter()
            .find(|a| a.name() == name)
    }

    /// Its EXR channels of `image`: (name, value per pixel).
    pub fn channels(self, image: &AovImage) -> Vec<(&'static str, Vec<f32>)> {
        let split = |v: &[Vec3], names: [&'static str; 3]| {
            (0..3)
                .map(|c| (names[c], v.iter().map(|x| x[c]).collect()))
                .collect()
        };
        match self {
            Aov::Albedo => split(&image.albedo, ["albedo.R", "albedo.G", "albedo.B"]),
            Aov::Normal => split(&image.normal, ["N.X", "N.Y", "N.Z"]),
            Aov::Depth => vec![("Z", image.depth.clone())],
        }
    }
}

/// Writes `pixels` (linear RGBA) and the `extra` channels (name, value per pixel) as one
/// 32-bit float OpenEXR part, atomically, with the encoding and tile order of [`write_exr`]:
/// the same values always give the same bytes.
pub fn write_exr_channels(
    path: &Path,
    width: u32,
    height: u32,
    pixels: &[[f32; 4]],
    extra: &[(&str, Vec<f32>)],
) -> Result<()> {
    use exr::prelude::*;
    let encoding = exr_encoding();
    let mut channels: SmallVec<[AnyChannel<FlatSamples>; 4]> = ["R", "G", "B", "A"]
        .iter()
        .enumerate()
        .map(|(c, name)| {
            AnyChannel::new(
                *name,
                FlatSamples::F32(pixels.iter().map(|p| p[c]).collect()),
            )
        })
        .collect();
    for (name, values) in extra {
        channels.push(AnyChannel::new(*name, FlatSamples::F32(values.clone())));
    }
    let layer = Layer::new(
        (width as usize, height as usize),
        LayerAttributes::default(),
        encoding,
        AnyChannels::sort(channels),
    );
    write_atomically(path, |tmp| {
        Image::from_layer(layer)
            .write()
            .to_file(tmp)
            .map_err(|e| crate::Error::Encode {
                path: path.to_path_buf(),
                message: e.to_string(),
            })
    })
}

/// Named channels of an image, each row by row.
pub type Channels = Vec<(String, Vec<f32>)>;

/// Reads every channel of the first part of an OpenEXR file: (width, height, channels by
/// name). Used by tests to read the AOVs back.
pub fn read_exr_channels(path: &Path) -> Result<(u32, u32, Channels)> {
    let image = exr::prelude::read_first_flat_layer_from_file(path).map_err(|e| Error::Encode {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let size = image.layer_data.size;
    let channels = image
        .layer_data
        .channel_data
        .list
        .iter()
        .map(|c| {
            let values = c.sample_data.values_as_f32().collect();
            (c.name.to_string(), values)
        })
        .collect();
    Ok((size.width() as u32, size.height() as u32, channels))
}

/// `pixels` as the bytes of an 8-bit sRGB PNG (clamped, alpha dropped).
pub fn encode_png(
    width: u32,
    height: u32,
    pixels: &[[f32; 4]],
) -> std::result::Result<Vec<u8>, String> {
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
    let mut out = std::io::Cursor::new(Vec::new());
    image::write_buffer_with_format(
        &mut out,
        &bytes,
        width,
        height,
        image::ColorType::Rgb8,
        image::ImageFormat::Png,
    )
    .map_err(|e| e.to_string())?;
    Ok(out.into_inner())
}

/// Writes `pixels` as an 8-bit sRGB PNG preview (clamped, alpha dropped), atomically.
pub fn write_png(path: &Path, width: u32, height: u32, pixels: &[[f32; 4]]) -> Result<()> {
    let encode_error = |message: String| Error::Encode {
        path: path.to_path_buf(),
        message,
    };
    let bytes = encode_png(width, height, pixels).map_err(encode_error)?;
    write_atomically(path, |tmp| {
        std::fs::write(tmp, &bytes).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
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
    fn an_encoded_film_decodes_to_the_same_sums() {
        for aovs in [false, true] {
            let mut film = if aovs {
                Film::with_aovs(5, 3)
            } else {
                Film::new(5, 3)
            };
            for k in 0..40u32 {
                let v = Vec3::new(k as f32 * 0.1, 1.0 / (k + 1) as f32, 3.0);
                film.add(k % 15, v, (k % 2) as f32);
                let first = FirstHit {
                    albedo: v,
                    normal: Vec3::Z,
                    depth: k as f32,
                };
                film.add_first_hit(k % 15, &first);
            }
            let bytes = film.encode();
            assert_eq!(Film::decode(&bytes).expect("decode"), film);
            assert!(Film::decode(&bytes[..bytes.len() - 1]).is_err());
            assert!(Film::decode(b"CTFILM01").is_err());
            let mut bad = bytes.clone();
            bad[16] = 7;
            assert!(Film::decode(&bad).expect_err("flag").contains("AOV flag"));
        }
    }

    #[test]
    fn aov_means_divide_depth_by_the_hits_only() {
        let mut film = Film::with_aovs(1, 1);
        let hit = FirstHit {
            albedo: Vec3::ONE,
            normal: Vec3::Y,
            depth: 4.0,
        };
        film.add(0, Vec3::ZERO, 1.0);
        film.add_first_hit(0, &hit);
        film.add(0, Vec3::ZERO, 0.0);
        film.add_first_hit(0, &FirstHit::default());
        let aov = film.aov_image().expect("aovs");
        assert_eq!(aov.albedo[0], Vec3::splat(0.5));
        assert_eq!(aov.normal[0], Vec3::new(0.0, 0.5, 0.0));
        assert_eq!(aov.depth[0], 4.0);
        assert!(Film::new(1, 1).aov_image().is_none());
    }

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
