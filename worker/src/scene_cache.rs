//! The worker's scene cache: BVHs by scene hash in memory (the last few jobs' scenes), and
//! optionally the verified scene bytes on disk (`--cache-dir`, one `<hash>.geom` file each,
//! written atomically), so a worker that restarts need not fetch the scene again. Bytes are
//! verified against their hash whenever they are read from the network or the disk.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;

use clustrace_common::bvh::Bvh;
use clustrace_common::wire;

/// Scenes kept in memory.
const IN_MEMORY: usize = 2;

/// Why scene bytes were refused.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// The bytes do not hash to the name they came under.
    #[error("scene bytes hash to {got}, not to the requested {want}: refused")]
    HashMismatch {
        /// The hash asked for.
        want: String,
        /// The hash of the bytes received.
        got: String,
    },
    /// The bytes are not an encoded geometry.
    #[error("scene {hash}: {source}")]
    Decode {
        /// The scene.
        hash: String,
        /// What is wrong.
        source: wire::WireError,
    },
}

pub use clustrace_common::wire::hex;

/// A built scene.
pub struct CachedScene {
    /// Its hash.
    pub hash: [u8; 32],
    /// Its BVH.
    pub bvh: Arc<Bvh>,
    /// Its triangle count.
    pub triangles: usize,
}

/// Scenes by hash.
#[derive(Default)]
pub struct SceneCache {
    scenes: VecDeque<Arc<CachedScene>>,
    dir: Option<PathBuf>,
}

impl SceneCache {
    /// An empty cache, persisting to `dir` when given.
    pub fn new(dir: Option<PathBuf>) -> SceneCache {
        SceneCache {
            scenes: VecDeque::new(),
            dir,
        }
    }

    /// The hashes held (memory and disk), for the hello.
    pub fn hashes(&self) -> Vec<Vec<u8>> {
        let mut out: Vec<Vec<u8>> = self.scenes.iter().map(|s| s.hash.to_vec()).collect();
        if let Some(dir) = &self.dir
            && let Ok(entries) = std::fs::read_dir(dir)
        {
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().to_string();
                if let Some(h) = name.strip_suffix(".geom").and_then(parse_hex)
                    && !out.contains(&h.to_vec())
                {
                    out.push(h.to_vec());
                }
            }
        }
        out
    }

    /// The scene `hash` from memory, or from disk (verified and built); `None` if neither
    /// holds it (or the disk copy is damaged, which is then removed).
    pub fn get(&mut self, hash: &[u8; 32]) -> Option<Arc<CachedScene>> {
        if let Some(s) = self.scenes.iter().find(|s| &s.hash == hash) {
            return Some(s.clone());
        }
        let path = self.dir.as_ref()?.join(format!("{}.geom", hex(hash)));
        let bytes = std::fs::read(&path).ok()?;
        match build(hash, &bytes) {
            Ok(scene) => Some(self.keep(scene)),
            Err(e) => {
                tracing::warn!("{}: {e}; removed", path.display());
                let _ = std::fs::remove_file(&path);
                None
            }
        }
    }

    /// Verifies and builds `bytes` received for `hash`, keeps it (and writes it to the
    /// disk cache).
    pub fn insert(
        &mut self,
        hash: &[u8; 32],
        bytes: &[u8],
    ) -> Result<Arc<CachedScene>, SceneError> {
        let scene = build(hash, bytes)?;
        if let Some(dir) = &self.dir {
            let path = dir.join(format!("{}.geom", hex(hash)));
            let tmp = dir.join(format!(".{}.geom.tmp{}", hex(hash), std::process::id()));
            let written = std::fs::create_dir_all(dir)
                .and_then(|()| std::fs::write(&tmp, bytes))
                .and_then(|()| std::fs::rename(&tmp, &path));
            if let Err(e) = written {
                let _ = std::fs::remove_file(&tmp);
                tracing::warn!("cannot cache the scene in {}: {e}", dir.display());
            }
        }
        Ok(self.keep(scene))
    }

    fn keep(&mut self, scene: CachedScene) -> Arc<CachedScene> {
        let scene = Arc::new(scene);
        self.scenes.push_front(scene.clone());
        self.scenes.truncate(IN_MEMORY);
        scene
    }
}

fn parse_hex(s: &str) -> Option<[u8; 32]> {
    if s.len() != 64 {
        return None;
    }
    let mut out = [0u8; 32];
    for (i, b) in out.iter_mut().enumerate() {
        *b = u8::from_str_radix(s.get(2 * i..2 * i + 2)?, 16).ok()?;
    }
    Some(out)
}

fn build(hash: &[u8; 32], bytes: &[u8]) -> Result<CachedScene, SceneError> {
    let got = blake3::hash(bytes);
    if got.as_bytes() != hash {
        return Err(SceneError::HashMismatch {
            want: hex(hash),
            got: got.to_hex().to_string(),
        });
    }
    let tris = wire::decode_geometry(bytes).map_err(|source| SceneError::Decode {
        hash: hex(hash),
        source,
    })?;
    Ok(CachedScene {
        hash: *hash,
        bvh: Arc::new(Bvh::build(&tris)),
        triangles: tris.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    #[test]
    fn bytes_that_do_not_match_their_hash_are_refused_and_good_ones_persist() {
        let bytes = wire::encode_geometry(&[[Vec3::ZERO, Vec3::X, Vec3::Y]]);
        let hash = *blake3::hash(&bytes).as_bytes();
        let dir = std::env::temp_dir().join(format!("clustrace-cache-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut cache = SceneCache::new(Some(dir.clone()));
        let mut tampered = bytes.clone();
        tampered[20] ^= 1;
        assert!(matches!(
            cache.insert(&hash, &tampered),
            Err(SceneError::HashMismatch { .. })
        ));
        assert!(
            cache.get(&hash).is_none(),
            "nothing kept from refused bytes"
        );
        assert_eq!(
            cache.insert(&hash, &bytes).expect("good bytes").triangles,
            1
        );
        // A fresh cache on the same folder finds it on disk.
        let mut again = SceneCache::new(Some(dir.clone()));
        assert_eq!(again.hashes(), vec![hash.to_vec()]);
        assert!(again.get(&hash).is_some());
        // A damaged disk copy is refused and removed.
        std::fs::write(dir.join(format!("{}.geom", hex(&hash))), &tampered).expect("write");
        assert!(SceneCache::new(Some(dir.clone())).get(&hash).is_none());
        assert!(!dir.join(format!("{}.geom", hex(&hash))).exists());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
