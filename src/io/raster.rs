//! PNG and TIFF files (through the `image` crate), and [`read_image`], the reader for every
//! format this crate handles.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::Path;

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::codecs::tiff::TiffEncoder;
use image::{DynamicImage, ImageBuffer, ImageFormat, ImageReader, Luma, Rgb};
use serde::{Deserialize, Serialize};

use super::atomic::{atomic_write_with, WriteSeek};
use super::IoLayerError;
use crate::image::Image;

/// The transfer function of 8-bit files, which carry no reliable statement of their own
/// (sRGB/gAMA chunks are ignored: camera tools write them inconsistently).
///
/// The default is [`Transfer8::Linear`]: 8-bit camera frames hold linear sensor counts, and a
/// wrong sRGB decode would bend the direct/global separation silently. Declare
/// [`Transfer8::Srgb`] for images that came from a display pipeline (screenshots, phone JPEG
/// converted to PNG).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Transfer8 {
    /// Samples are linear counts: 0..255 read as 0.0..255.0.
    #[default]
    Linear,
    /// Samples are sRGB-encoded: decoded to linear light and scaled to 0.0..255.0, so white
    /// stays 255 and mid-grey code 128 reads ≈ 55.0.
    Srgb,
}

/// The file formats [`read_image`] tells apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Container {
    Exr,
    Png,
    Tiff,
}

impl Container {
    fn name(self) -> &'static str {
        match self {
            Container::Exr => "EXR",
            Container::Png => "PNG",
            Container::Tiff => "TIFF",
        }
    }

    fn signatures(self) -> &'static [&'static [u8]] {
        match self {
            Container::Exr => &[&[0x76, 0x2f, 0x31, 0x01]],
            Container::Png => &[b"\x89PNG\r\n\x1a\n"],
            // Classic TIFF and BigTIFF, little and big endian.
            Container::Tiff => &[b"II*\0", b"MM\0*", b"II+\0", b"MM\0+"],
        }
    }

    fn from_magic(head: &[u8]) -> Option<Self> {
        [Container::Exr, Container::Png, Container::Tiff]
            .into_iter()
            .find(|c| c.signatures().iter().any(|s| head.starts_with(s)))
    }

    fn from_extension(path: &Path) -> Result<Self, IoLayerError> {
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        match ext.as_str() {
            "exr" => Ok(Container::Exr),
            "png" => Ok(Container::Png),
            "tif" | "tiff" => Ok(Container::Tiff),
            _ => Err(IoLayerError::UnknownExtension {
                path: path.to_path_buf(),
                extension: ext,
            }),
        }
    }
}

/// Reads an image file as linear `f32`, 8-bit files as [`Transfer8::Linear`].
///
/// See [`read_image_with`].
pub fn read_image(path: &Path) -> Result<Image, IoLayerError> {
    read_image_with(path, Transfer8::default())
}

/// Reads an image file as linear `f32`.
///
/// The extension must be `.exr`, `.png`, `.tif` or `.tiff`; the first bytes then decide the
/// format (a PNG named `.tif` is read as PNG, with a warning). Sample values:
/// - EXR: as stored (see [`read_exr`](super::read_exr));
/// - 16-bit PNG/TIFF: the integer counts 0..65535, exactly;
/// - 32-bit float TIFF (RGB): as stored;
/// - 8-bit PNG/TIFF (and palette or 1/2/4-bit PNG, expanded to 8 bits): 0..255 by `transfer8`.
///
/// Gray gives one channel, RGB three; an alpha channel is dropped with a warning. Every error
/// names the file: missing, unknown extension, wrong signature, truncated or corrupt (with the
/// decoder's message), unsupported colour layout or bit depth.
pub fn read_image_with(path: &Path, transfer8: Transfer8) -> Result<Image, IoLayerError> {
    read_image_kind(path, transfer8).map(|(image, _)| image)
}

/// What a file's samples are, as stored: frames of one separation must all be of one kind,
/// since float radiance, 16-bit counts and 8-bit codes are on different scales.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SampleKind {
    /// Floating point (EXR half/float, float TIFF).
    Float,
    /// Unsigned integer counts of this many bits (EXR u32 is 32).
    Integer { bits: u8 },
}

impl std::fmt::Display for SampleKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SampleKind::Float => write!(f, "float samples"),
            SampleKind::Integer { bits } => write!(f, "{bits}-bit integer counts"),
        }
    }
}

/// [`read_image_with`], and the kind of samples the file stores.
pub fn read_image_kind(
    path: &Path,
    transfer8: Transfer8,
) -> Result<(Image, SampleKind), IoLayerError> {
    match sniff(path)? {
        Container::Exr => super::exr_file::read_exr_kind(path),
        c @ (Container::Png | Container::Tiff) => read_raster(path, c, transfer8),
    }
}

/// Writes a 1- or 3-channel image as a 16-bit PNG of `round(value * scale)` clamped to
/// 0..=65535 (NaN becomes 0). With `scale = 1` camera DN round-trip exactly.
pub fn write_png16(path: &Path, image: &Image, scale: f32) -> Result<(), IoLayerError> {
    let samples = quantize_u16(path, image, scale)?;
    encode_u16(path, image, samples, Container::Png)
}

/// Writes a 1- or 3-channel image as a 16-bit TIFF, quantised as in [`write_png16`].
pub fn write_tiff16(path: &Path, image: &Image, scale: f32) -> Result<(), IoLayerError> {
    let samples = quantize_u16(path, image, scale)?;
    encode_u16(path, image, samples, Container::Tiff)
}

/// Writes a 3-channel image as an RGB float32 TIFF, exactly.
///
/// Single-channel float TIFF is not offered: the `image` crate neither writes nor reads it; use
/// EXR for float gray images.
pub fn write_tiff_f32(path: &Path, image: &Image) -> Result<(), IoLayerError> {
    if image.channels() != 3 {
        return Err(IoLayerError::invalid(
            path,
            format!(
                "float TIFF needs 3 channels, the image has {}; write EXR instead",
                image.channels()
            ),
        ));
    }
    let (w, h) = dims_u32(path, image.width(), image.height())?;
    let buffer = ImageBuffer::<Rgb<f32>, Vec<f32>>::from_raw(w, h, image.data().to_vec())
        .ok_or_else(|| IoLayerError::invalid(path, "sample count does not match the size"))?;
    encode(path, Container::Tiff, &DynamicImage::ImageRgb32F(buffer))
}

/// Writes an 8-bit gray PNG from raw bytes (pattern rasters, masks): `pixels` is row-major,
/// `width * height` long.
pub fn write_png8_gray(
    path: &Path,
    width: usize,
    height: usize,
    pixels: &[u8],
) -> Result<(), IoLayerError> {
    if width == 0 || height == 0 || pixels.len() != width * height {
        return Err(IoLayerError::invalid(
            path,
            format!(
                "a {width}x{height} gray raster needs {} non-empty bytes, got {}",
                width.saturating_mul(height),
                pixels.len()
            ),
        ));
    }
    let (w, h) = dims_u32(path, width, height)?;
    let buffer = ImageBuffer::<Luma<u8>, Vec<u8>>::from_raw(w, h, pixels.to_vec())
        .ok_or_else(|| IoLayerError::invalid(path, "sample count does not match the size"))?;
    encode(path, Container::Png, &DynamicImage::ImageLuma8(buffer))
}

/// Writes already-quantised 16-bit samples of `image`'s shape (1 or 3 channels).
pub(crate) fn encode_u16(
    path: &Path,
    image: &Image,
    samples: Vec<u16>,
    container: Container,
) -> Result<(), IoLayerError> {
    let (w, h) = dims_u32(path, image.width(), image.height())?;
    let bad_len = || IoLayerError::invalid(path, "sample count does not match the size");
    let dynamic = match image.channels() {
        1 => DynamicImage::ImageLuma16(
            ImageBuffer::<Luma<u16>, Vec<u16>>::from_raw(w, h, samples).ok_or_else(bad_len)?,
        ),
        3 => DynamicImage::ImageRgb16(
            ImageBuffer::<Rgb<u16>, Vec<u16>>::from_raw(w, h, samples).ok_or_else(bad_len)?,
        ),
        n => return Err(channels_1_or_3(path, n)),
    };
    encode(path, container, &dynamic)
}

fn channels_1_or_3(path: &Path, n: usize) -> IoLayerError {
    IoLayerError::invalid(
        path,
        format!("PNG/TIFF images need 1 or 3 channels, the image has {n}; write EXR instead"),
    )
}

fn quantize_u16(path: &Path, image: &Image, scale: f32) -> Result<Vec<u16>, IoLayerError> {
    if !(scale.is_finite() && scale > 0.0) {
        return Err(IoLayerError::invalid(
            path,
            format!("scale must be finite and > 0, got {scale}"),
        ));
    }
    if !matches!(image.channels(), 1 | 3) {
        return Err(channels_1_or_3(path, image.channels()));
    }
    let scale = f64::from(scale);
    Ok(image
        .data()
        .iter()
        // `as u16` maps NaN to 0; the clamp keeps the rest in range.
        .map(|&v| (f64::from(v) * scale).round().clamp(0.0, 65535.0) as u16)
        .collect())
}

fn dims_u32(path: &Path, width: usize, height: usize) -> Result<(u32, u32), IoLayerError> {
    match (u32::try_from(width), u32::try_from(height)) {
        (Ok(w), Ok(h)) => Ok((w, h)),
        _ => Err(IoLayerError::invalid(
            path,
            format!("{width}x{height} is too large for PNG/TIFF"),
        )),
    }
}

fn encode(path: &Path, container: Container, image: &DynamicImage) -> Result<(), IoLayerError> {
    let map = |e: image::ImageError| match e {
        image::ImageError::IoError(source) => IoLayerError::io(path, "write", source),
        other => IoLayerError::encode(path, container.name(), other.to_string()),
    };
    atomic_write_with(path, |w: &mut dyn WriteSeek| match container {
        // Fast deflate: frames are noisy and barely compress; write speed matters in capture.
        Container::Png => image
            .write_with_encoder(PngEncoder::new_with_quality(
                w,
                CompressionType::Fast,
                FilterType::Adaptive,
            ))
            .map_err(map),
        Container::Tiff => image.write_with_encoder(TiffEncoder::new(w)).map_err(map),
        Container::Exr => Err(IoLayerError::invalid(path, "EXR goes through write_exr")),
    })
}

/// Decides the format: the extension must be a known one, then the signature rules.
fn sniff(path: &Path) -> Result<Container, IoLayerError> {
    let by_extension = Container::from_extension(path)?;
    let mut file = File::open(path).map_err(|e| IoLayerError::io(path, "open", e))?;
    let mut head = [0u8; 8];
    let mut n = 0;
    while n < head.len() {
        match file.read(&mut head[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(IoLayerError::io(path, "read", e)),
        }
    }
    let head = &head[..n];
    if head.is_empty() {
        return Err(IoLayerError::decode(
            path,
            by_extension.name(),
            "the file is empty",
        ));
    }
    match Container::from_magic(head) {
        Some(found) => {
            if found != by_extension {
                tracing::warn!(
                    path = %path.display(),
                    extension = by_extension.name(),
                    content = found.name(),
                    "file extension does not match its content; reading by content"
                );
            }
            Ok(found)
        }
        None => {
            let truncated_signature = by_extension
                .signatures()
                .iter()
                .any(|s| s.len() > head.len() && s.starts_with(head));
            if truncated_signature {
                Err(IoLayerError::decode(
                    path,
                    by_extension.name(),
                    format!("truncated: the file is only {} bytes long", head.len()),
                ))
            } else {
                Err(IoLayerError::BadSignature {
                    path: path.to_path_buf(),
                    expected: by_extension.name(),
                    magic: head
                        .iter()
                        .map(|b| format!("{b:02x}"))
                        .collect::<Vec<_>>()
                        .join(" "),
                })
            }
        }
    }
}

fn read_raster(
    path: &Path,
    container: Container,
    transfer8: Transfer8,
) -> Result<(Image, SampleKind), IoLayerError> {
    let format = match container {
        Container::Png => ImageFormat::Png,
        _ => ImageFormat::Tiff,
    };
    let name = container.name();
    if container == Container::Tiff {
        // The decoder parses the first IFD under the `tiff` crate's own limits, before ours.
        super::tiff_header::check_tiff_header(path, name)?;
    }
    let file = File::open(path).map_err(|e| IoLayerError::io(path, "open", e))?;
    let mut decoder = ImageReader::with_format(BufReader::new(file), format)
        .into_decoder()
        .map_err(|e| map_decode(path, name, e))?;
    let (w, h) = image::ImageDecoder::dimensions(&decoder);
    let channels = u64::from(image::ImageDecoder::color_type(&decoder).channel_count());
    super::limits::check_image_size(path, name, u64::from(w), u64::from(h), channels)?;
    // The decoder's own allocation limit, from the same budget, covers what the header check
    // cannot see (a TIFF's strips, a PNG's intermediate rows).
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(
        super::limits::max_image_pixels()
            .saturating_mul(16)
            .max(64 << 20),
    );
    image::ImageDecoder::set_limits(&mut decoder, limits).map_err(|e| map_decode(path, name, e))?;
    let decoded = DynamicImage::from_decoder(decoder).map_err(|e| map_decode(path, name, e))?;
    let (w, h) = (decoded.width() as usize, decoded.height() as usize);
    let lut = transfer_lut(transfer8);
    let u8s = |v: &[u8], c: usize| pick(v, c, |s| lut[usize::from(s)]);
    let u16s = |v: &[u16], c: usize| pick(v, c, f32::from);
    let f32s = |v: &[f32], c: usize| pick(v, c, |s| s);
    let (channels, data, had_alpha) = match &decoded {
        DynamicImage::ImageLuma8(b) => (1, u8s(b.as_raw(), 1), false),
        DynamicImage::ImageLumaA8(b) => (1, u8s(b.as_raw(), 2), true),
        DynamicImage::ImageRgb8(b) => (3, u8s(b.as_raw(), 3), false),
        DynamicImage::ImageRgba8(b) => (3, u8s(b.as_raw(), 4), true),
        DynamicImage::ImageLuma16(b) => (1, u16s(b.as_raw(), 1), false),
        DynamicImage::ImageLumaA16(b) => (1, u16s(b.as_raw(), 2), true),
        DynamicImage::ImageRgb16(b) => (3, u16s(b.as_raw(), 3), false),
        DynamicImage::ImageRgba16(b) => (3, u16s(b.as_raw(), 4), true),
        DynamicImage::ImageRgb32F(b) => (3, f32s(b.as_raw(), 3), false),
        DynamicImage::ImageRgba32F(b) => (3, f32s(b.as_raw(), 4), true),
        other => {
            return Err(IoLayerError::unsupported(
                path,
                name,
                format!("colour type {:?}", other.color()),
            ))
        }
    };
    if had_alpha {
        tracing::warn!(path = %path.display(), "alpha channel dropped on read");
    }
    let kind = match &decoded {
        DynamicImage::ImageRgb32F(_) | DynamicImage::ImageRgba32F(_) => SampleKind::Float,
        DynamicImage::ImageLuma16(_)
        | DynamicImage::ImageLumaA16(_)
        | DynamicImage::ImageRgb16(_)
        | DynamicImage::ImageRgba16(_) => SampleKind::Integer { bits: 16 },
        _ => SampleKind::Integer { bits: 8 },
    };
    let image = Image::from_vec(w, h, channels, data).map_err(|e| IoLayerError::shape(path, e))?;
    Ok((image, kind))
}

fn map_decode(path: &Path, name: &'static str, e: image::ImageError) -> IoLayerError {
    match e {
        image::ImageError::IoError(source) => {
            if source.kind() == std::io::ErrorKind::UnexpectedEof {
                IoLayerError::decode(path, name, format!("truncated: {source}"))
            } else {
                IoLayerError::io(path, "read", source)
            }
        }
        image::ImageError::Unsupported(u) => IoLayerError::unsupported(path, name, u.to_string()),
        image::ImageError::Limits(l) => IoLayerError::TooLarge {
            path: path.to_path_buf(),
            format: name,
            detail: format!("the decoder's allocation limit: {l}"),
        },
        other => IoLayerError::decode(path, name, other.to_string()),
    }
}

/// Keeps the colour channels of `stride`-sample pixels (1 of 2 for gray+alpha, 3 of 4 for RGBA).
fn pick<T: Copy>(src: &[T], stride: usize, f: impl Fn(T) -> f32) -> Vec<f32> {
    let keep = if stride == 2 || stride == 4 {
        stride - 1
    } else {
        stride
    };
    src.chunks_exact(stride)
        .flat_map(|px| px[..keep].iter().map(|&s| f(s)))
        .collect()
}

/// Value of each 8-bit code in linear 0..255 units.
fn transfer_lut(transfer: Transfer8) -> [f32; 256] {
    let mut lut = [0.0f32; 256];
    for (code, v) in lut.iter_mut().enumerate() {
        let x = code as f64 / 255.0;
        *v = match transfer {
            Transfer8::Linear => code as f32,
            Transfer8::Srgb => (255.0 * srgb_to_linear(x)) as f32,
        };
    }
    lut
}

/// IEC 61966-2-1 sRGB decoding, 0..1 → 0..1.
pub(crate) fn srgb_to_linear(x: f64) -> f64 {
    if x <= 0.04045 {
        x / 12.92
    } else {
        ((x + 0.055) / 1.055).powf(2.4)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

    fn crc32(bytes: &[u8]) -> u32 {
        let mut c = 0xFFFF_FFFFu32;
        for &b in bytes {
            c ^= u32::from(b);
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
        }
        !c
    }

    /// A PNG whose IHDR (valid CRC) declares 100000 x 100000 16-bit RGB is refused on its
    /// header, before the decoder allocates.
    #[test]
    fn a_png_header_declaring_a_huge_image_is_refused_before_allocation() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("huge.png");
        let mut ihdr = b"IHDR".to_vec();
        ihdr.extend_from_slice(&100_000u32.to_be_bytes());
        ihdr.extend_from_slice(&100_000u32.to_be_bytes());
        ihdr.extend_from_slice(&[16, 2, 0, 0, 0]);
        let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
        png.extend_from_slice(&13u32.to_be_bytes());
        png.extend_from_slice(&ihdr);
        png.extend_from_slice(&crc32(&ihdr).to_be_bytes());
        let idat = b"IDAT\x78\x9c";
        png.extend_from_slice(&2u32.to_be_bytes());
        png.extend_from_slice(idat);
        png.extend_from_slice(&crc32(idat).to_be_bytes());
        png.extend_from_slice(&0u32.to_be_bytes());
        png.extend_from_slice(b"IEND");
        png.extend_from_slice(&crc32(b"IEND").to_be_bytes());
        fs::write(&p, &png).unwrap();
        let err = read_image(&p).unwrap_err();
        assert!(matches!(err, IoLayerError::TooLarge { .. }), "{err}");
        assert!(err.to_string().contains("100000x100000"), "{err}");
    }

    fn counts(w: usize, h: usize, c: usize) -> Image {
        let data = (0..w * h * c)
            .map(|i| ((i * 7919) % 65536) as f32)
            .collect();
        Image::from_vec(w, h, c, data).unwrap()
    }

    fn cut_to_half(p: &Path) {
        let bytes = fs::read(p).unwrap();
        fs::write(p, &bytes[..bytes.len() / 2]).unwrap();
    }

    #[test]
    fn png16_and_tiff16_round_trip_exactly() {
        let dir = tempfile::tempdir().unwrap();
        for c in [1, 3] {
            let im = counts(13, 7, c);
            let p = dir.path().join(format!("f{c}.png"));
            write_png16(&p, &im, 1.0).unwrap();
            assert_eq!(read_image(&p).unwrap(), im);
            let t = dir.path().join(format!("f{c}.tiff"));
            write_tiff16(&t, &im, 1.0).unwrap();
            assert_eq!(read_image(&t).unwrap(), im);
        }
    }

    #[test]
    fn tiff_f32_round_trips_exactly_and_refuses_gray() {
        let dir = tempfile::tempdir().unwrap();
        let data: Vec<f32> = (0..5 * 4 * 3).map(|i| (i as f32).sin() * 1e3).collect();
        let im = Image::from_vec(5, 4, 3, data).unwrap();
        let p = dir.path().join("f.tif");
        write_tiff_f32(&p, &im).unwrap();
        let back = read_image(&p).unwrap();
        assert!(back
            .data()
            .iter()
            .zip(im.data())
            .all(|(a, b)| a.to_bits() == b.to_bits()));
        let gray = Image::zeros(2, 2, 1).unwrap();
        let err = write_tiff_f32(&dir.path().join("g.tif"), &gray).unwrap_err();
        assert!(err.to_string().contains("g.tif"), "{err}");
    }

    #[test]
    fn png16_scales_rounds_and_clamps() {
        let dir = tempfile::tempdir().unwrap();
        let im = Image::from_vec(6, 1, 1, vec![-3.0, 0.26, 0.74, 1000.0, f32::NAN, 1e9]).unwrap();
        let p = dir.path().join("s.png");
        write_png16(&p, &im, 2.0).unwrap();
        assert_eq!(
            read_image(&p).unwrap().data(),
            &[0.0, 1.0, 1.0, 2000.0, 0.0, 65535.0]
        );
        for bad in [0.0, -1.0, f32::INFINITY, f32::NAN] {
            assert!(write_png16(&p, &im, bad).is_err());
        }
        let two = Image::zeros(2, 2, 2).unwrap();
        let err = write_png16(&p, &two, 1.0).unwrap_err().to_string();
        assert!(err.contains("has 2"), "{err}");
    }

    #[test]
    fn png8_gray_reads_linear_by_default_and_srgb_on_request() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("pat.png");
        write_png8_gray(&p, 4, 1, &[0, 128, 200, 255]).unwrap();
        assert_eq!(read_image(&p).unwrap().data(), &[0.0, 128.0, 200.0, 255.0]);
        let s = read_image_with(&p, Transfer8::Srgb).unwrap();
        assert_eq!(s.data()[0], 0.0);
        assert!((s.data()[1] - 55.04).abs() < 0.01, "{}", s.data()[1]);
        assert!((s.data()[3] - 255.0).abs() < 1e-3);
        assert!(write_png8_gray(&p, 3, 2, &[0; 5]).is_err());
        assert!(write_png8_gray(&p, 0, 0, &[]).is_err());
    }

    #[test]
    fn rgba_and_gray_alpha_drop_alpha() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("rgba.png");
        let rgba = ImageBuffer::<image::Rgba<u16>, Vec<u16>>::from_raw(
            2,
            1,
            vec![1, 2, 3, 65535, 4, 5, 6, 0],
        )
        .unwrap();
        DynamicImage::ImageRgba16(rgba).save(&p).unwrap();
        let im = read_image(&p).unwrap();
        assert_eq!(im.shape(), (2, 1, 3));
        assert_eq!(im.data(), &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);

        let q = dir.path().join("la.png");
        let la =
            ImageBuffer::<image::LumaA<u8>, Vec<u8>>::from_raw(2, 1, vec![10, 255, 20, 9]).unwrap();
        DynamicImage::ImageLumaA8(la).save(&q).unwrap();
        let im = read_image(&q).unwrap();
        assert_eq!(im.shape(), (2, 1, 1));
        assert_eq!(im.data(), &[10.0, 20.0]);
    }

    #[test]
    fn truncated_and_garbage_files_give_errors_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let im = counts(64, 64, 3);
        let cases = [
            ("cut.png", Container::Png),
            ("cut.tiff", Container::Tiff),
            ("cut.exr", Container::Exr),
        ];
        for (name, c) in cases {
            let p = dir.path().join(name);
            match c {
                Container::Png => write_png16(&p, &im, 1.0).unwrap(),
                Container::Tiff => write_tiff16(&p, &im, 1.0).unwrap(),
                Container::Exr => {
                    super::super::write_exr(&p, &im, super::super::ExrCompression::None).unwrap()
                }
            }
            cut_to_half(&p);
            let err = read_image(&p).unwrap_err();
            let msg = err.to_string();
            assert!(msg.contains(name), "{msg}");
            assert!(
                matches!(err, IoLayerError::Decode { .. }),
                "{name}: {err:?}"
            );
        }
        for name in ["junk.png", "junk.exr", "junk.tif"] {
            let p = dir.path().join(name);
            fs::write(&p, b"this is not an image at all").unwrap();
            let err = read_image(&p).unwrap_err();
            assert!(matches!(err, IoLayerError::BadSignature { .. }), "{err:?}");
            assert!(err.to_string().contains(name), "{err}");
        }
        let e = dir.path().join("empty.png");
        fs::write(&e, b"").unwrap();
        assert!(read_image(&e).unwrap_err().to_string().contains("empty"));
        let short = dir.path().join("short.png");
        fs::write(&short, b"\x89PN").unwrap();
        assert!(read_image(&short)
            .unwrap_err()
            .to_string()
            .contains("truncated"));
    }

    #[test]
    fn corrupt_body_behind_a_valid_signature_is_a_decode_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.png");
        write_png16(&p, &counts(32, 32, 1), 1.0).unwrap();
        let mut bytes = fs::read(&p).unwrap();
        for b in bytes.iter_mut().skip(40) {
            *b ^= 0x5a;
        }
        fs::write(&p, &bytes).unwrap();
        let err = read_image(&p).unwrap_err();
        assert!(err.to_string().contains("bad.png"), "{err}");
    }

    #[test]
    fn extension_rules() {
        let dir = tempfile::tempdir().unwrap();
        let im = counts(3, 3, 1);
        let png = dir.path().join("a.png");
        write_png16(&png, &im, 1.0).unwrap();
        // Unknown extension: refused even though the content is a valid PNG.
        let jpg = dir.path().join("a.jpg");
        fs::copy(&png, &jpg).unwrap();
        let err = read_image(&jpg).unwrap_err();
        assert!(
            matches!(err, IoLayerError::UnknownExtension { .. }),
            "{err:?}"
        );
        assert!(err.to_string().contains("a.jpg"));
        let none = dir.path().join("frame");
        fs::copy(&png, &none).unwrap();
        assert!(matches!(
            read_image(&none),
            Err(IoLayerError::UnknownExtension { .. })
        ));
        // Known but mismatched extension: read by content.
        let tif = dir.path().join("A.TIF");
        fs::copy(&png, &tif).unwrap();
        assert_eq!(read_image(&tif).unwrap(), im);
        // Missing file.
        let err = read_image(&dir.path().join("gone.png")).unwrap_err();
        assert!(matches!(err, IoLayerError::NotFound { .. }), "{err:?}");
        assert!(err.to_string().contains("gone.png"));
    }

    #[test]
    fn srgb_lut_is_monotonic_and_anchored() {
        let lut = transfer_lut(Transfer8::Srgb);
        assert!(lut.windows(2).all(|w| w[1] > w[0]));
        assert_eq!(lut[0], 0.0);
        assert!((lut[255] - 255.0).abs() < 1e-4);
        // The linear segment: code 10 → 10/255/12.92 of full scale.
        assert!((lut[10] - 10.0 / 12.92).abs() < 1e-4);
    }
}
