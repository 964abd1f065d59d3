//! Image readers and writers, and atomic files.
//!
//! Every file is written through [`atomic_write`] (temporary file, fsync, rename, directory
//! fsync), so a crash leaves either the old or the new file, never a torn one. Formats
//! (details in `docs/formats.md`):
//! - OpenEXR, linear float32: [`write_exr`], [`write_exr_layers`], [`read_exr`],
//!   [`read_exr_layers`];
//! - 16-bit PNG/TIFF (linear counts), RGB float32 TIFF, 8-bit gray PNG: [`write_png16`],
//!   [`write_tiff16`], [`write_tiff_f32`], [`write_png8_gray`];
//! - any of them back: [`read_image`] / [`read_image_with`] (8-bit transfer: [`Transfer8`]);
//! - viewing copies: [`write_preview_png16`];
//! - the session's raw frames: [`write_frame`] (PNG16 when lossless, else EXR);
//! - per-pixel fit maps: [`write_map_sets`] (one EXR, a status channel, reason counts JSON);
//! - JSON and text: [`write_json`], [`write_text`]; text read back with a size limit:
//!   [`read_text_limited`];
//! - output folders: [`claim_output_dir`] takes a new or empty folder and refuses one holding
//!   files, so results never replace or mix with others;
//! - what a file may cost: every image header is checked against [`max_image_pixels`] before
//!   any sample is allocated.
//!
//! All samples in memory are the linear `f32` of [`crate::image::Image`]; conversions happen here.

mod atomic;
mod error;
mod exr_file;
mod frame;
mod limits;
mod maps;
mod outdir;
mod preview;
mod raster;
mod tiff_header;

pub use atomic::{atomic_write, write_json, write_text, WriteSeek};
pub use error::IoLayerError;
pub use exr_file::{
    read_exr, read_exr_layers, write_exr, write_exr_layers, write_exr_planes, ExrCompression,
};
pub use frame::{fits_png16, write_frame};
pub use limits::{
    max_image_pixels, read_bytes_limited, read_text_limited, set_max_image_pixels,
    DEFAULT_MAX_IMAGE_PIXELS, MAX_IMAGE_PIXELS_ENV, MAX_TABLE_BYTES, MAX_TEXT_BYTES,
};
pub use maps::{read_map_plane, write_map_sets, MAPS_EXR, MAPS_STATUS_JSON};
pub use outdir::{check_output_dir, claim_output_dir, same_dir};
pub use preview::{write_preview_png16, PreviewScale, PreviewSettings, PreviewTransfer};
pub use raster::{
    read_image, read_image_kind, read_image_with, write_png16, write_png8_gray, write_tiff16,
    write_tiff_f32, SampleKind, Transfer8,
};
