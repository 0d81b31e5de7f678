//! The image files of a render: the EXR (RGBA and the AOV channels asked for) and the PNG
//! preview, written from a film at the end, and, with `--preview-every N`, after every N
//! passes while the render refines the image (each write atomic: a reader never sees a
//! half-written file).

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::Result;

use clustrace_common::film::{self, Aov, Film};

use crate::render::{Observer, PassDone, Position};

/// Where the images of a render go.
#[derive(Clone, Debug)]
pub struct Outputs {
    /// The EXR.
    pub exr: PathBuf,
    /// The PNG preview, if asked for.
    pub png: Option<PathBuf>,
    /// AOV channels the EXR carries besides RGBA, in this order.
    pub aovs: Vec<Aov>,
}

impl Outputs {
    /// Writes the images of `film`.
    pub fn write(&self, film: &Film) -> Result<()> {
        let pixels = film.pixels();
        let (w, h) = (film.width, film.height);
        match film.aov_image().filter(|_| !self.aovs.is_empty()) {
            Some(image) => {
                let extra: Vec<_> = self.aovs.iter().flat_map(|a| a.channels(&image)).collect();
                film::write_exr_channels(&self.exr, w, h, &pixels, &extra)?;
            }
            None => film::write_exr(&self.exr, w, h, &pixels)?,
        }
        if let Some(png) = &self.png {
            film::write_png(png, w, h, &pixels)?;
        }
        Ok(())
    }
}

/// Writes the image so far after every `every` passes (`--preview-every`).
pub struct Preview {
    /// Where.
    pub outputs: Outputs,
    /// Passes between writes.
    pub every: u64,
    /// Previews written.
    pub written: AtomicU64,
}

impl Observer for Preview {
    fn pass_done(&self, report: &PassDone, film: &Film, _position: &Position) {
        if !(report.pass + 1).is_multiple_of(self.every) || report.done >= report.total {
            return;
        }
        match self.outputs.write(film) {
            Ok(()) => {
                self.written.fetch_add(1, Ordering::Relaxed);
                tracing::info!(
                    "preview after pass {}: {} written",
                    report.pass + 1,
                    self.outputs.exr.display()
                );
            }
            Err(e) => tracing::warn!("preview after pass {} not written: {e:#}", report.pass + 1),
        }
    }
}
