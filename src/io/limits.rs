//! How much memory a file may make this process spend: an image's declared size is checked
//! against a pixel budget before any sample is allocated, and text files (configs, profiles,
//! pattern sets, manifests) are read up to a byte limit, so a hostile or corrupt header, or
//! `/dev/zero`, is a clear error instead of an aborted process.

use std::io::Read;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use super::IoLayerError;

/// Default largest image, pixels (width × height of one part): 100 MP, above any scientific
/// camera in use on these rigs; an RGB float image of that size is 1.2 GB.
pub const DEFAULT_MAX_IMAGE_PIXELS: u64 = 100_000_000;

/// The environment variable that sets the pixel budget for a whole process (the CLI's
/// `--max-image-pixels` sets it too).
pub const MAX_IMAGE_PIXELS_ENV: &str = "SKINRIG_MAX_IMAGE_PIXELS";

/// 0: not set yet (the environment, else the default, is read on first use).
static MAX_IMAGE_PIXELS: AtomicU64 = AtomicU64::new(0);

/// The largest image, in pixels, any reader in this process accepts.
pub fn max_image_pixels() -> u64 {
    match MAX_IMAGE_PIXELS.load(Ordering::Relaxed) {
        0 => {
            let v = std::env::var(MAX_IMAGE_PIXELS_ENV)
                .ok()
                .and_then(|s| s.trim().parse::<u64>().ok())
                .filter(|&v| v > 0)
                .unwrap_or(DEFAULT_MAX_IMAGE_PIXELS);
            MAX_IMAGE_PIXELS.store(v, Ordering::Relaxed);
            v
        }
        v => v,
    }
}

/// Sets the pixel budget of this process (a value of 0 is refused: it would mean "unset").
pub fn set_max_image_pixels(pixels: u64) -> Result<(), String> {
    if pixels == 0 {
        return Err("the image pixel budget must be > 0".into());
    }
    MAX_IMAGE_PIXELS.store(pixels, Ordering::Relaxed);
    Ok(())
}

/// Refuses a declared `width × height × channels` image over the budget, before any sample
/// is read. `channels` counts every channel the decoder would allocate.
pub(crate) fn check_image_size(
    path: &Path,
    format: &'static str,
    width: u64,
    height: u64,
    channels: u64,
) -> Result<(), IoLayerError> {
    let budget = max_image_pixels();
    let pixels = width.saturating_mul(height);
    // Up to 4 samples a pixel (RGBA) fit the budget's memory; more channels count as more
    // pixels.
    let weighted = pixels.saturating_mul(channels.max(4)) / 4;
    if weighted > budget {
        return Err(IoLayerError::TooLarge {
            path: path.to_path_buf(),
            format,
            detail: format!(
                "its header declares {width}x{height} with {channels} channel(s) \
                 ({:.1} MP), over the image budget of {:.1} MP \
                 (raise it with --max-image-pixels or {MAX_IMAGE_PIXELS_ENV})",
                weighted as f64 / 1e6,
                budget as f64 / 1e6
            ),
        });
    }
    Ok(())
}

/// Largest text file read whole: configs, pattern sets, manifests.
pub const MAX_TEXT_BYTES: u64 = 16 << 20;
/// Largest profile or LSF table (CSV): 10⁶ rows of a few numbers each.
pub const MAX_TABLE_BYTES: u64 = 256 << 20;

/// Reads a UTF-8 text file of at most `max_bytes` (a longer one, or an endless one such as
/// `/dev/zero`, is [`IoLayerError::TooLarge`] after `max_bytes + 1` bytes). A UTF-8 byte order
/// mark is dropped: spreadsheet tools write one, and it would otherwise sit, invisible, in the
/// first field.
pub fn read_text_limited(path: &Path, what: &str, max_bytes: u64) -> Result<String, IoLayerError> {
    let mut bytes = read_limited(path, what, max_bytes, "text")?;
    let start = if bytes.starts_with(&[0xEF, 0xBB, 0xBF]) {
        3
    } else {
        0
    };
    bytes.drain(..start);
    String::from_utf8(bytes).map_err(|e| {
        IoLayerError::decode(
            path,
            "text",
            format!(
                "the {what} is not UTF-8 text (invalid byte at offset {})",
                e.utf8_error().valid_up_to() + start
            ),
        )
    })
}

/// Reads a binary file of at most `max_bytes` whole (a longer or endless one is
/// [`IoLayerError::TooLarge`] after `max_bytes + 1` bytes).
pub fn read_bytes_limited(
    path: &Path,
    what: &str,
    max_bytes: u64,
) -> Result<Vec<u8>, IoLayerError> {
    read_limited(path, what, max_bytes, "binary")
}

fn read_limited(
    path: &Path,
    what: &str,
    max_bytes: u64,
    format: &'static str,
) -> Result<Vec<u8>, IoLayerError> {
    let file = std::fs::File::open(path).map_err(|e| IoLayerError::io(path, "open", e))?;
    let mut bytes = Vec::new();
    file.take(max_bytes.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(|e| IoLayerError::io(path, "read", e))?;
    if bytes.len() as u64 > max_bytes {
        return Err(IoLayerError::TooLarge {
            path: path.to_path_buf(),
            format,
            detail: format!(
                "the {what} is longer than {} MiB, the most read",
                max_bytes >> 20
            ),
        });
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_endless_file_is_refused_after_the_limit() {
        let err = read_text_limited(Path::new("/dev/zero"), "config", 1 << 20).unwrap_err();
        assert!(matches!(err, IoLayerError::TooLarge { .. }), "{err}");
        assert!(err.to_string().contains("longer than 1 MiB"), "{err}");
    }

    #[test]
    fn a_byte_order_mark_is_dropped_and_bad_utf8_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("p.csv");
        std::fs::write(&p, b"\xEF\xBB\xBFx_mm,value\n").unwrap();
        assert_eq!(
            read_text_limited(&p, "profile", 1024).unwrap(),
            "x_mm,value\n"
        );
        std::fs::write(&p, b"x_mm\xff").unwrap();
        let err = read_text_limited(&p, "profile", 1024).unwrap_err();
        assert!(err.to_string().contains("offset 4"), "{err}");
    }

    #[test]
    fn the_budget_weighs_channels_beyond_four() {
        let p = Path::new("x.exr");
        let budget = max_image_pixels();
        assert!(check_image_size(p, "EXR", budget, 1, 4).is_ok());
        assert!(check_image_size(p, "EXR", budget, 1, 8).is_err());
        let err = check_image_size(p, "EXR", 100_000, 100_000, 3).unwrap_err();
        assert!(err.to_string().contains("100000x100000"), "{err}");
    }
}
