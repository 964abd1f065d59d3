//! The error type of the I/O layer.

use std::io;
use std::path::{Path, PathBuf};

use thiserror::Error;

use crate::image::ImageError;

/// Everything that can go wrong reading or writing a file in [`crate::io`].
///
/// Every variant names the file, so a message read in a log says which frame or export failed.
#[derive(Debug, Error)]
pub enum IoLayerError {
    /// The file to read does not exist.
    #[error("{}: file not found", path.display())]
    NotFound { path: PathBuf },

    /// An operating-system call on the file failed (open, write, fsync, rename, ...).
    #[error("{}: cannot {action}: {source}", path.display())]
    Io {
        path: PathBuf,
        action: &'static str,
        #[source]
        source: io::Error,
    },

    /// The extension is not one of the image formats this layer reads or writes.
    #[error(
        "{}: unknown image extension {extension:?} (supported: .exr, .png, .tif, .tiff)",
        path.display()
    )]
    UnknownExtension { path: PathBuf, extension: String },

    /// The file's first bytes are not the signature of the format its extension names.
    #[error(
        "{}: not a valid {expected} file: it starts with bytes [{magic}], not the {expected} signature",
        path.display()
    )]
    BadSignature {
        path: PathBuf,
        expected: &'static str,
        magic: String,
    },

    /// The decoder rejected the file: truncated, corrupt, or malformed.
    #[error("{}: cannot decode {format} file: {message}", path.display())]
    Decode {
        path: PathBuf,
        format: &'static str,
        message: String,
    },

    /// The encoder failed while producing the file.
    #[error("{}: cannot encode {format} file: {message}", path.display())]
    Encode {
        path: PathBuf,
        format: &'static str,
        message: String,
    },

    /// The file is valid but holds a layout this layer does not turn into an [`crate::image::Image`]
    /// (channel count, bit depth, channel names, sub-sampling, ...).
    #[error("{}: unsupported {format} content: {detail}", path.display())]
    Unsupported {
        path: PathBuf,
        format: &'static str,
        detail: String,
    },

    /// The file declares, or holds, more than this process reads: an image over the pixel
    /// budget (checked on the header, before any allocation), a text file over its limit.
    #[error("{}: too large to read: {detail}", path.display())]
    TooLarge {
        path: PathBuf,
        format: &'static str,
        detail: String,
    },

    /// The caller asked for something impossible (bad scale, wrong buffer length, bad layer name).
    #[error("{}: invalid request: {detail}", path.display())]
    InvalidArgument { path: PathBuf, detail: String },

    /// The decoded samples did not form a valid image.
    #[error("{}: decoded samples do not form an image: {source}", path.display())]
    Shape {
        path: PathBuf,
        #[source]
        source: ImageError,
    },

    /// A value could not be serialised to JSON.
    #[error("{}: cannot serialise JSON: {source}", path.display())]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },

    /// A command's output folder already holds files: results go only into a folder of their
    /// own ([`crate::io::claim_output_dir`]).
    #[error(
        "{} already holds files ({listed}): results are written only into a new or empty \
         folder, so that they never replace or mix with others (choose another folder, or \
         empty it)",
        path.display()
    )]
    FolderNotEmpty { path: PathBuf, listed: String },

    /// Preview settings out of range.
    #[error("invalid preview settings: {detail}")]
    InvalidSettings { detail: String },
}

impl IoLayerError {
    /// An [`IoLayerError::Io`] for `path`, or [`IoLayerError::NotFound`] when the OS says so.
    pub(crate) fn io(path: &Path, action: &'static str, source: io::Error) -> Self {
        if source.kind() == io::ErrorKind::NotFound && action == "open" {
            Self::NotFound {
                path: path.to_path_buf(),
            }
        } else {
            Self::Io {
                path: path.to_path_buf(),
                action,
                source,
            }
        }
    }

    pub(crate) fn invalid(path: &Path, detail: impl Into<String>) -> Self {
        Self::InvalidArgument {
            path: path.to_path_buf(),
            detail: detail.into(),
        }
    }

    pub(crate) fn unsupported(
        path: &Path,
        format: &'static str,
        detail: impl Into<String>,
    ) -> Self {
        Self::Unsupported {
            path: path.to_path_buf(),
            format,
            detail: detail.into(),
        }
    }

    pub(crate) fn decode(path: &Path, format: &'static str, message: impl Into<String>) -> Self {
        Self::Decode {
            path: path.to_path_buf(),
            format,
            message: message.into(),
        }
    }

    pub(crate) fn encode(path: &Path, format: &'static str, message: impl Into<String>) -> Self {
        Self::Encode {
            path: path.to_path_buf(),
            format,
            message: message.into(),
        }
    }

    pub(crate) fn shape(path: &Path, source: ImageError) -> Self {
        Self::Shape {
            path: path.to_path_buf(),
            source,
        }
    }
}
