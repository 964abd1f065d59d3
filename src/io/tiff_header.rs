//! A TIFF's first image directory (IFD), read ahead of the decoder. The `tiff` crate parses that
//! directory inside the `image` crate's decoder constructor, under its own default limits
//! (256 MiB a buffer), before ours can be handed to it; a tag declaring millions of values makes
//! it reserve room for them, so a file of a few hundred bytes could reserve hundreds of MB. Here
//! every entry's declared values must fit in the file (values that do not cannot be read anyway),
//! and the declared image size must fit the pixel budget, before the decoder sees the file.
//!
//! Only definite violations are refused: a header this reader cannot follow (bad signature,
//! offsets past the end) is left to the decoder, whose error says what is wrong.

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::Path;

use super::limits::check_image_size;
use super::IoLayerError;

const IMAGE_WIDTH: u16 = 256;
const IMAGE_LENGTH: u16 = 257;
const SAMPLES_PER_PIXEL: u16 = 277;

/// Bytes of one value of a TIFF field type; `None` for types the decoder skips.
fn type_size(field_type: u16) -> Option<u64> {
    match field_type {
        1 | 2 | 6 | 7 => Some(1),   // BYTE, ASCII, SBYTE, UNDEFINED
        3 | 8 => Some(2),           // SHORT, SSHORT
        4 | 9 | 11 | 13 => Some(4), // LONG, SLONG, FLOAT, IFD
        5 | 10 | 12 => Some(8),     // RATIONAL, SRATIONAL, DOUBLE
        16..=18 => Some(8),         // LONG8, SLONG8, IFD8 (BigTIFF)
        _ => None,
    }
}

struct Header<R> {
    reader: R,
    little: bool,
}

impl<R: Read> Header<R> {
    /// An unsigned integer of `bytes` (at most 8) bytes in the file's byte order.
    fn value(&self, bytes: &[u8]) -> u64 {
        let fold = |v: u64, &b: &u8| (v << 8) | u64::from(b);
        if self.little {
            bytes.iter().rev().fold(0, fold)
        } else {
            bytes.iter().fold(0, fold)
        }
    }

    /// The next `n` (at most 8) bytes as an unsigned integer; `None` at the end of the file.
    fn uint(&mut self, n: usize) -> Option<u64> {
        let mut b = [0u8; 8];
        self.reader.read_exact(&mut b[..n]).ok()?;
        Some(self.value(&b[..n]))
    }

    /// An inline single SHORT, LONG or LONG8 value from an entry's value field.
    fn inline_unsigned(&self, field_type: u16, value: &[u8; 8]) -> Option<u64> {
        match field_type {
            3 => Some(self.value(&value[..2])),
            4 => Some(self.value(&value[..4])),
            16 => Some(self.value(&value[..8])),
            _ => None,
        }
    }
}

/// Refuses a TIFF whose first IFD declares more values than the file holds, or an image over
/// the pixel budget (module docs).
pub(crate) fn check_tiff_header(path: &Path, format: &'static str) -> Result<(), IoLayerError> {
    let file = File::open(path).map_err(|e| IoLayerError::io(path, "open", e))?;
    let len = file
        .metadata()
        .map_err(|e| IoLayerError::io(path, "read", e))?
        .len();
    let mut reader = BufReader::new(file);
    let mut order = [0u8; 2];
    if reader.read_exact(&mut order).is_err() {
        return Ok(());
    }
    let little = match &order {
        b"II" => true,
        b"MM" => false,
        _ => return Ok(()),
    };
    let mut h = Header { reader, little };
    let Some(version) = h.uint(2) else {
        return Ok(());
    };
    let big = match version {
        42 => false,
        43 => {
            // Offset size (8) and a reserved 0.
            if h.uint(2) != Some(8) || h.uint(2) != Some(0) {
                return Ok(());
            }
            true
        }
        _ => return Ok(()),
    };
    let (offset_bytes, inline_bytes, entry_bytes) = if big { (8, 8, 20) } else { (4, 4, 12) };
    let Some(first) = h.uint(offset_bytes) else {
        return Ok(());
    };
    if first >= len || h.reader.seek(SeekFrom::Start(first)).is_err() {
        return Ok(());
    }
    let Some(count) = h.uint(if big { 8 } else { 2 }) else {
        return Ok(());
    };
    // The entries the file can hold: the decoder stops at its end, so a larger count costs no
    // memory, and this loop is bounded by the file's size.
    let entries = count.min((len - first) / entry_bytes);
    let (mut width, mut height, mut samples) = (None, None, None);
    for _ in 0..entries {
        let (Some(tag), Some(field_type), Some(values)) =
            (h.uint(2), h.uint(2), h.uint(offset_bytes))
        else {
            return Ok(());
        };
        let (tag, field_type) = (tag as u16, field_type as u16);
        let mut value = [0u8; 8];
        if h.reader.read_exact(&mut value[..inline_bytes]).is_err() {
            return Ok(());
        }
        let Some(size) = type_size(field_type) else {
            continue;
        };
        let bytes = values.saturating_mul(size);
        if bytes > inline_bytes as u64 && bytes > len {
            return Err(IoLayerError::decode(
                path,
                format,
                format!(
                    "its tag {tag} declares {values} values ({bytes} bytes), more than the \
                     whole file of {len} bytes holds"
                ),
            ));
        }
        if values == 1 {
            let v = h.inline_unsigned(field_type, &value);
            match tag {
                IMAGE_WIDTH => width = v,
                IMAGE_LENGTH => height = v,
                SAMPLES_PER_PIXEL => samples = v,
                _ => {}
            }
        }
    }
    if let (Some(w), Some(hh)) = (width, height) {
        check_image_size(path, format, w, hh, samples.unwrap_or(1))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A little-endian classic TIFF with one IFD at offset 8 holding `entries`
    /// (tag, type, count, inline value).
    fn classic(entries: &[(u16, u16, u32, u32)]) -> Vec<u8> {
        let mut b = b"II*\0".to_vec();
        b.extend(8u32.to_le_bytes());
        b.extend((entries.len() as u16).to_le_bytes());
        for &(tag, ty, count, value) in entries {
            b.extend(tag.to_le_bytes());
            b.extend(ty.to_le_bytes());
            b.extend(count.to_le_bytes());
            b.extend(value.to_le_bytes());
        }
        b.extend(0u32.to_le_bytes());
        b
    }

    fn check(bytes: &[u8]) -> Result<(), IoLayerError> {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.tif");
        std::fs::write(&p, bytes).unwrap();
        check_tiff_header(&p, "TIFF")
    }

    #[test]
    fn a_tag_declaring_more_values_than_the_file_holds_is_refused() {
        // StripOffsets (273) declaring 50 M LONGs at offset 8, in a 38-byte file.
        let bytes = classic(&[(256, 3, 1, 4), (257, 3, 1, 4), (273, 4, 50_000_000, 8)]);
        let e = check(&bytes).unwrap_err().to_string();
        assert!(e.contains("tag 273 declares 50000000 values"), "{e}");
        // The same tag with what the file holds is accepted.
        let ok = classic(&[(256, 3, 1, 4), (257, 3, 1, 4), (273, 4, 2, 8)]);
        assert!(check(&ok).is_ok());
    }

    #[test]
    fn a_declared_image_over_the_budget_is_refused_from_the_ifd() {
        // 65535 × 65535 (SHORT) and 4e9 × 4e9 (LONG), big-endian as well.
        let e = check(&classic(&[(256, 3, 1, 0xFFFF), (257, 3, 1, 0xFFFF)])).unwrap_err();
        assert!(matches!(e, IoLayerError::TooLarge { .. }), "{e}");
        let e = check(&classic(&[
            (256, 4, 1, 4_000_000_000),
            (257, 4, 1, 4_000_000_000),
        ]))
        .unwrap_err();
        assert!(e.to_string().contains("4000000000x4000000000"), "{e}");
        let mut be = b"MM\0*".to_vec();
        be.extend(8u32.to_be_bytes());
        be.extend(2u16.to_be_bytes());
        for tag in [256u16, 257] {
            be.extend(tag.to_be_bytes());
            be.extend(3u16.to_be_bytes());
            be.extend(1u32.to_be_bytes());
            be.extend([0xFF, 0xFF, 0, 0]);
        }
        be.extend(0u32.to_be_bytes());
        assert!(matches!(check(&be), Err(IoLayerError::TooLarge { .. })));
    }

    #[test]
    fn what_it_cannot_follow_is_left_to_the_decoder() {
        assert!(check(b"").is_ok());
        assert!(check(b"II*\0\xff\xff\xff\xff").is_ok());
        assert!(check(b"not a tiff at all").is_ok());
        // A BigTIFF whose entry count is huge: only the entries the file holds are read.
        let mut big = b"II+\0".to_vec();
        big.extend(8u16.to_le_bytes());
        big.extend(0u16.to_le_bytes());
        big.extend(16u64.to_le_bytes());
        big.extend(u64::MAX.to_le_bytes());
        assert!(check(&big).is_ok());
    }
}
