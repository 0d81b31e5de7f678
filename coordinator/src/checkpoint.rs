//! Checkpoints: `render --checkpoint DIR` saves the film and the render's position after
//! every pass; `render --resume DIR` continues from them to the image an uninterrupted
//! render gives, to the bit (the film's sums are stored exactly, and every later sample is a
//! pure function of its pixel and sample index).
//!
//! One file, `DIR/checkpoint.bin`, replaced atomically (written beside and renamed, so a
//! crash leaves the previous checkpoint whole):
//!
//! ```text
//! "CLUSTRACE-CHECKPOINT 1\n"   magic
//! u64 LE  n, then n bytes      JSON: {"fingerprint": {...}, "position": {...}}
//! u64 LE  m, then m bytes      the film (Film::encode)
//! 32 bytes                     BLAKE3 of everything above
//! ```
//!
//! The fingerprint is what determines the image: a digest of the scene as loaded, the
//! resolution, spp, depth, seed, camera, background, light sampling, adaptive sampling and
//! AOVs. A resume with another fingerprint is refused, naming what differs. The mode, the
//! traversal, the thread count, the pass size and the farm may all change on resume: they
//! never change a sample.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde_json::{Value, json};

use clustrace_common::film::{self, Film};
use clustrace_common::scene::Scene;

use crate::render::{Observer, PassDone, Position, RenderSettings, Resume};

/// Leading bytes of a checkpoint file.
const MAGIC: &[u8] = b"CLUSTRACE-CHECKPOINT 1\n";

/// The checkpoint file in `dir`.
pub fn file_in(dir: &Path) -> PathBuf {
    dir.join("checkpoint.bin")
}

/// A digest of everything in `scene` that shading reads.
pub fn scene_digest(scene: &Scene) -> String {
    let mut h = blake3::Hasher::new();
    let mut floats = |values: &mut dyn Iterator<Item = f32>| {
        for v in values {
            h.update(&v.to_bits().to_le_bytes());
        }
    };
    floats(&mut scene.positions.iter().flatten().flat_map(|v| v.to_array()));
    floats(&mut scene.normals.iter().flatten().flat_map(|v| v.to_array()));
    floats(&mut scene.uvs.iter().flatten().flat_map(|v| v.to_array()));
    for t in &scene.textures {
        floats(&mut t.texels.iter().flat_map(|v| v.to_array()));
    }
    for m in &scene.material_of {
        h.update(&m.to_le_bytes());
    }
    // Materials, cameras, lights and the textures' sizes and wrap modes, by their Debug text
    // (exact: f32's Debug prints the shortest text that reads back to the same bits).
    let textures: Vec<_> = scene
        .textures
        .iter()
        .map(|t| (t.width, t.height, t.wrap_s, t.wrap_t))
        .collect();
    h.update(
        format!(
            "{:?}{:?}{:?}{textures:?}",
            scene.materials, scene.cameras, scene.punctual_lights
        )
        .as_bytes(),
    );
    h.finalize().to_hex().to_string()
}

/// What determines the image of `settings` on a scene of digest `scene`.
pub fn fingerprint(scene: &str, settings: &RenderSettings) -> Value {
    json!({
        "scene": scene,
        "width": settings.width,
        "height": settings.height,
        "spp": settings.spp,
        "max_depth": settings.max_depth,
        "seed": settings.seed,
        "camera": settings.camera,
        "background": settings.background.to_array(),
        "rr_depth": settings.rr_depth,
        "light_sampling": settings.light_sampling,
        "adaptive": settings.adaptive,
        "aovs": settings.aovs,
    })
}

/// Saves checkpoints into a directory after every pass.
pub struct Checkpointer {
    file: PathBuf,
    fingerprint: Value,
}

impl Checkpointer {
    /// A checkpointer writing into `dir` (created if missing; refused if not writable, before
    /// any work).
    pub fn new(dir: &Path, fingerprint: Value) -> Result<Checkpointer> {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create the checkpoint directory {}", dir.display()))?;
        let file = file_in(dir);
        film::check_writable(&file)
            .with_context(|| format!("cannot write checkpoints to {}", dir.display()))?;
        Ok(Checkpointer { file, fingerprint })
    }

    /// Writes `film` and `position` as the current checkpoint, atomically.
    pub fn save(&self, film: &Film, position: &Position) -> Result<()> {
        let bytes = encode(&self.fingerprint, film, position)?;
        film::write_atomically(&self.file, |tmp| {
            std::fs::write(tmp, &bytes).map_err(|source| clustrace_common::Error::Io {
                path: self.file.clone(),
                source,
            })
        })
        .with_context(|| format!("cannot write the checkpoint {}", self.file.display()))
    }
}

impl Observer for Checkpointer {
    fn pass_done(&self, report: &PassDone, film: &Film, position: &Position) {
        // A checkpoint that cannot be written must not cost the render itself.
        if let Err(e) = self.save(film, position) {
            tracing::error!("checkpoint after pass {} not saved: {e:#}", report.pass + 1);
        }
    }
}

/// The bytes of a checkpoint.
fn encode(fingerprint: &Value, film: &Film, position: &Position) -> Result<Vec<u8>> {
    let meta = serde_json::to_vec(&json!({
        "fingerprint": fingerprint,
        "position": position,
    }))
    .context("cannot serialize the checkpoint")?;
    let film = film.encode();
    let mut out = Vec::with_capacity(MAGIC.len() + 16 + meta.len() + film.len() + 32);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(meta.len() as u64).to_le_bytes());
    out.extend_from_slice(&meta);
    out.extend_from_slice(&(film.len() as u64).to_le_bytes());
    out.extend_from_slice(&film);
    let hash = blake3::hash(&out);
    out.extend_from_slice(hash.as_bytes());
    Ok(out)
}

/// Reads the checkpoint in `dir` and checks that it was saved for `fingerprint`.
pub fn load(dir: &Path, fingerprint: &Value) -> Result<Resume> {
    let file = file_in(dir);
    let bytes = std::fs::read(&file)
        .with_context(|| format!("cannot read the checkpoint {}", file.display()))?;
    decode(&bytes, fingerprint).with_context(|| format!("checkpoint {}", file.display()))
}

fn decode(bytes: &[u8], fingerprint: &Value) -> Result<Resume> {
    if bytes.len() < MAGIC.len() + 16 + 32 || !bytes.starts_with(MAGIC) {
        bail!("not a clustrace checkpoint");
    }
    let (body, hash) = bytes.split_at(bytes.len() - 32);
    if blake3::hash(body).as_bytes() != hash {
        bail!("damaged: its checksum does not match its contents");
    }
    let mut at = MAGIC.len();
    let mut section = || -> Result<&[u8]> {
        let len = body
            .get(at..at + 8)
            .map(|b| u64::from_le_bytes(b.try_into().unwrap_or([0; 8])))
            .context("truncated")?;
        let start = at + 8;
        let end = usize::try_from(len)
            .ok()
            .and_then(|l| start.checked_add(l))
            .filter(|&e| e <= body.len())
            .context("truncated")?;
        at = end;
        Ok(&body[start..end])
    };
    let meta: Value = serde_json::from_slice(section()?).context("bad header")?;
    let film = Film::decode(section()?).map_err(anyhow::Error::msg)?;
    let saved = &meta["fingerprint"];
    if saved != fingerprint {
        let differs: Vec<String> = fingerprint
            .as_object()
            .into_iter()
            .flatten()
            .filter(|(k, v)| saved.get(k.as_str()) != Some(v))
            .map(|(k, v)| {
                let was = saved.get(k.as_str()).cloned().unwrap_or(Value::Null);
                format!("{k} (saved {was}, now {v})")
            })
            .collect();
        bail!(
            "saved for another render: {}; resume with the settings it was saved with",
            differs.join(", ")
        );
    }
    let position: Position =
        serde_json::from_value(meta["position"].clone()).context("bad position")?;
    Ok(Resume { film, position })
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    fn sample() -> (Value, Film, Position) {
        let mut film = Film::with_aovs(3, 2);
        film.add(4, Vec3::new(0.1, 0.2, 0.3), 1.0);
        let position = Position {
            active: Some(vec![4, 1]),
            sample_base: 2,
            count: 2,
            first: 1,
            done: 13,
            passes: 5,
            rounds: 1,
        };
        (json!({"scene": "abc", "spp": 8}), film, position)
    }

    #[test]
    fn a_checkpoint_reads_back_exactly() {
        let (fp, film, position) = sample();
        let bytes = encode(&fp, &film, &position).expect("encode");
        let back = decode(&bytes, &fp).expect("decode");
        assert_eq!(back.film, film);
        assert_eq!(back.position, position);
    }

    #[test]
    fn a_damaged_or_foreign_checkpoint_is_refused_with_the_reason() {
        let (fp, film, position) = sample();
        let bytes = encode(&fp, &film, &position).expect("encode");
        let mut flipped = bytes.clone();
        flipped[MAGIC.len() + 20] ^= 1;
        let e = decode(&flipped, &fp).err().expect("refused");
        assert!(format!("{e:#}").contains("checksum"), "{e:#}");
        let e = decode(&bytes[..bytes.len() - 1], &fp)
            .err()
            .expect("refused");
        assert!(format!("{e:#}").contains("checksum"), "{e:#}");
        let e = decode(b"hello", &fp).err().expect("refused");
        assert!(
            format!("{e:#}").contains("not a clustrace checkpoint"),
            "{e:#}"
        );
        let other = json!({"scene": "abc", "spp": 16});
        let e = decode(&bytes, &other).err().expect("refused");
        assert!(format!("{e:#}").contains("spp (saved 8, now 16)"), "{e:#}");
    }
}
