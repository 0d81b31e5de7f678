//! The errors of the core library, one enum with a [`Result`] alias.

use std::path::PathBuf;

/// Everything that can go wrong while loading a scene or writing an image.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file concerned.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// The glTF crate refused the file (JSON syntax, validation, buffers, images).
    #[error("{path}: invalid glTF: {message}")]
    Gltf {
        /// The scene file.
        path: PathBuf,
        /// What the glTF reader said.
        message: String,
    },
    /// The file parsed but its content is unusable (indices out of range, NaN positions, ...).
    #[error("{path}: {what}")]
    InvalidScene {
        /// The scene file.
        path: PathBuf,
        /// The field and what is wrong with it.
        what: String,
    },
    /// An image could not be encoded.
    #[error("{path}: cannot encode image: {message}")]
    Encode {
        /// The output file.
        path: PathBuf,
        /// What the encoder said.
        message: String,
    },
    /// A setting is out of its range.
    #[error("invalid setting {name}: {what}")]
    InvalidSetting {
        /// The setting's name as the user sees it.
        name: &'static str,
        /// What is wrong.
        what: String,
    },
}

/// The result type of this crate.
pub type Result<T> = std::result::Result<T, Error>;
