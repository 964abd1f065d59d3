//! OpenEXR files: linear float32 images and multi-layer QA maps.
//!
//! Written files hold one part of scan lines with `f32` channels named after
//! [`Image::channel_names`] (`Y`, or `R`,`G`,`B`, or `C0`..), or `layer.Y` / `layer.R`.. for
//! [`write_exr_layers`]. The `exr` crate stores channels sorted by name (`B`,`G`,`R`), so the
//! readers map channels by name, never by position.

use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use exr::prelude::{
    AnyChannel, AnyChannels, Blocks, Compression, Encoding, FlatSamples, Layer, LayerAttributes,
    LineOrder, SmallVec, Text, Vec2, WritableImage,
};
use serde::{Deserialize, Serialize};

use super::atomic::atomic_write_with;
use super::IoLayerError;
use crate::image::Image;

const FORMAT: &str = "EXR";

/// Lossless compression of written EXR files.
///
/// Noisy float32 data barely compresses, and compression costs 15–30x the write time of an
/// uncompressed file (stack notes: 4096² RGB f32 0.27 s uncompressed, 4–5 s PIZ, 5–9 s ZIP), so
/// the default is `None`; choose `Piz` or `Zip` for archives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExrCompression {
    /// Uncompressed scan lines: fastest to write and read.
    #[default]
    None,
    /// ZIP (deflate) over blocks of 16 scan lines.
    Zip,
    /// PIZ (wavelet + Huffman); usually the smallest for natural images.
    Piz,
}

impl ExrCompression {
    fn encoding(self) -> Encoding {
        let compression = match self {
            ExrCompression::None => Compression::Uncompressed,
            ExrCompression::Zip => Compression::ZIP16,
            ExrCompression::Piz => Compression::PIZ,
        };
        Encoding {
            compression,
            blocks: Blocks::ScanLines,
            // Increasing order keeps the file bytes deterministic under parallel compression.
            line_order: LineOrder::Increasing,
        }
    }
}

/// Writes `image` as a linear float32 EXR with channels named by [`Image::channel_names`].
pub fn write_exr(
    path: &Path,
    image: &Image,
    compression: ExrCompression,
) -> Result<(), IoLayerError> {
    let channels = image
        .channel_names()
        .into_iter()
        .zip(deinterleave(image))
        .collect();
    write_channels(path, image.width(), image.height(), channels, compression)
}

/// Writes several same-sized images into one EXR part, channels prefixed by the layer name
/// (`direct.R`, `direct.G`, `direct.B`, `saturated.Y`, ...), the OpenEXR layer convention that
/// viewers show as selectable layers.
///
/// Layer names must be non-empty, unique, printable Latin-1, and must not start or end with `.`.
pub fn write_exr_layers(
    path: &Path,
    layers: &[(&str, &Image)],
    compression: ExrCompression,
) -> Result<(), IoLayerError> {
    let Some((_, first)) = layers.first() else {
        return Err(IoLayerError::invalid(path, "no layers to write"));
    };
    let (width, height) = (first.width(), first.height());
    let mut channels = Vec::new();
    for (i, (name, image)) in layers.iter().enumerate() {
        validate_layer_name(path, name)?;
        if layers[..i].iter().any(|(other, _)| other == name) {
            return Err(IoLayerError::invalid(
                path,
                format!("layer name {name:?} is used twice"),
            ));
        }
        if (image.width(), image.height()) != (width, height) {
            return Err(IoLayerError::invalid(
                path,
                format!(
                    "layer {name:?} is {}x{} but layer {:?} is {width}x{height}; all layers must share one size",
                    image.width(),
                    image.height(),
                    layers[0].0
                ),
            ));
        }
        for (channel, samples) in image.channel_names().into_iter().zip(deinterleave(image)) {
            channels.push((format!("{name}.{channel}"), samples));
        }
    }
    write_channels(path, width, height, channels, compression)
}

/// Writes named f32 planes (`width × height` samples each, row-major) into one EXR part, for
/// data that is not an [`Image`] (the per-pixel maps: `R.albedo2`, `R.status`, …). Names must
/// be non-empty, unique and Latin-1.
pub fn write_exr_planes(
    path: &Path,
    width: usize,
    height: usize,
    planes: Vec<(String, Vec<f32>)>,
    compression: ExrCompression,
) -> Result<(), IoLayerError> {
    if planes.is_empty() {
        return Err(IoLayerError::invalid(path, "no channels to write"));
    }
    for (i, (name, samples)) in planes.iter().enumerate() {
        if name.is_empty() || planes[..i].iter().any(|(other, _)| other == name) {
            return Err(IoLayerError::invalid(
                path,
                format!("channel name {name:?} is empty or used twice"),
            ));
        }
        if samples.len() != width * height {
            return Err(IoLayerError::invalid(
                path,
                format!(
                    "channel {name:?} has {} samples for {width}x{height}",
                    samples.len()
                ),
            ));
        }
    }
    write_channels(path, width, height, planes, compression)
}

/// Reads a single-image EXR as a linear `f32` [`Image`].
///
/// Samples stored as f32, f16 or u32 are converted to f32 (u32 above 2^24 loses precision).
/// Accepted channel sets (all channels may share one `layer.` prefix):
/// - a single channel of any name → one channel (Y);
/// - `R`,`G`,`B` (in any file order) → R,G,B; an extra `A` is dropped with a warning;
/// - `Y`,`A` → Y, alpha dropped with a warning;
/// - `C0`..`C{n-1}` → n channels in numeric order (what [`write_exr`] writes for other counts).
///
/// Anything else (several layers, several parts, sub-sampled channels) is an
/// [`IoLayerError::Unsupported`] naming the channels found; use [`read_exr_layers`] for layered
/// files.
pub fn read_exr(path: &Path) -> Result<Image, IoLayerError> {
    read_exr_kind(path).map(|(image, _)| image)
}

/// [`read_exr`], and whether the file stores float or integer (u32) samples.
pub(crate) fn read_exr_kind(
    path: &Path,
) -> Result<(Image, super::raster::SampleKind), IoLayerError> {
    let mut parts = read_parts(path)?;
    let integer = parts.iter().flat_map(|p| &p.channels).any(|c| c.integer);
    let kind = if integer {
        super::raster::SampleKind::Integer { bits: 32 }
    } else {
        super::raster::SampleKind::Float
    };
    if parts.len() != 1 {
        let names: Vec<String> = parts.iter().map(Part::describe).collect();
        return Err(IoLayerError::unsupported(
            path,
            FORMAT,
            format!(
                "{} parts ({}): an image file here holds one image in one part",
                parts.len(),
                names.join("; ")
            ),
        ));
    }
    let part = parts.remove(0);
    let prefixes: Vec<&str> = part
        .channels
        .iter()
        .map(|c| split_layer(&c.name).0)
        .collect();
    if part.channels.len() > 1 && prefixes.iter().any(|p| *p != prefixes[0]) {
        return Err(IoLayerError::unsupported(
            path,
            FORMAT,
            format!(
                "channels [{}] form several layers: an image file here holds one image (one \
                 layer); write each layer to a file of its own",
                part.channel_names().join(", ")
            ),
        ));
    }
    Ok((
        assemble(path, part.width, part.height, part.channels)?,
        kind,
    ))
}

/// Reads every layer of an EXR file: channels are grouped by the text before their last `.`
/// (the part name, if any, comes first), and each group is assembled as in [`read_exr`].
/// Unprefixed channels form the layer named `""`. Layers come in file order (sorted by name
/// within a part).
pub fn read_exr_layers(path: &Path) -> Result<Vec<(String, Image)>, IoLayerError> {
    let mut out: Vec<(String, Image)> = Vec::new();
    for part in read_parts(path)? {
        let mut groups: Vec<(String, Vec<RawChannel>)> = Vec::new();
        for channel in part.channels {
            let (prefix, _) = split_layer(&channel.name);
            let layer = match (&part.name, prefix) {
                (Some(p), "") => p.clone(),
                (Some(p), q) => format!("{p}.{q}"),
                (None, q) => q.to_string(),
            };
            match groups.iter_mut().find(|(name, _)| *name == layer) {
                Some((_, list)) => list.push(channel),
                None => groups.push((layer, vec![channel])),
            }
        }
        for (layer, channels) in groups {
            let image = assemble(path, part.width, part.height, channels)?;
            out.push((layer, image));
        }
    }
    Ok(out)
}

/// One channel as read: its full name and its samples converted to f32.
struct RawChannel {
    name: String,
    samples: Vec<f32>,
    /// Stored as u32 (counts), not float.
    integer: bool,
}

/// One part (header) of an EXR file.
struct Part {
    name: Option<String>,
    width: usize,
    height: usize,
    channels: Vec<RawChannel>,
}

impl Part {
    fn channel_names(&self) -> Vec<String> {
        self.channels.iter().map(|c| c.name.clone()).collect()
    }

    fn describe(&self) -> String {
        format!(
            "{} {}x{} with channels [{}]",
            self.name.as_deref().unwrap_or("<unnamed>"),
            self.width,
            self.height,
            self.channel_names().join(", ")
        )
    }
}

fn validate_layer_name(path: &Path, name: &str) -> Result<(), IoLayerError> {
    let bad = |why: &str| IoLayerError::invalid(path, format!("layer name {name:?} {why}"));
    if name.is_empty() {
        return Err(bad("is empty"));
    }
    if name.starts_with('.') || name.ends_with('.') {
        return Err(bad("starts or ends with '.'"));
    }
    if name.chars().any(|c| c.is_control() || u32::from(c) > 0xFF) {
        return Err(bad("has control or non-Latin-1 characters"));
    }
    Ok(())
}

/// Splits `layer.sub.R` into (`layer.sub`, `R`); a name without `.` has the empty prefix.
fn split_layer(name: &str) -> (&str, &str) {
    name.rsplit_once('.').unwrap_or(("", name))
}

/// One plane per channel, as EXR stores them.
fn deinterleave(image: &Image) -> Vec<Vec<f32>> {
    (0..image.channels())
        .map(|k| image.channel_plane(k))
        .collect()
}

fn write_channels(
    path: &Path,
    width: usize,
    height: usize,
    channels: Vec<(String, Vec<f32>)>,
    compression: ExrCompression,
) -> Result<(), IoLayerError> {
    let mut list: SmallVec<[AnyChannel<FlatSamples>; 4]> = SmallVec::new();
    for (name, samples) in channels {
        let text = Text::new_or_none(&name).ok_or_else(|| {
            IoLayerError::invalid(path, format!("channel name {name:?} is not Latin-1"))
        })?;
        list.push(AnyChannel::new(text, FlatSamples::F32(samples)));
    }
    let layer = Layer::new(
        Vec2(width, height),
        LayerAttributes::default(),
        compression.encoding(),
        AnyChannels::sort(list),
    );
    let exr_image = exr::image::Image::from_layer(layer);
    atomic_write_with(path, |w| {
        exr_image.write().to_buffered(w).map_err(|e| match e {
            exr::error::Error::Io(source) => IoLayerError::io(path, "write", source),
            other => IoLayerError::encode(path, FORMAT, other.to_string()),
        })
    })
}

fn read_parts(path: &Path) -> Result<Vec<Part>, IoLayerError> {
    use exr::prelude::traits::*;

    let map_err = |e: exr::error::Error| match e {
        exr::error::Error::Io(source) => IoLayerError::io(path, "read", source),
        exr::error::Error::NotSupported(m) => IoLayerError::unsupported(path, FORMAT, m),
        other => IoLayerError::decode(path, FORMAT, other.to_string()),
    };
    // The headers alone first: a declared size over the budget is refused before the decoder
    // allocates anything for it.
    let file = File::open(path).map_err(|e| IoLayerError::io(path, "open", e))?;
    let meta =
        exr::meta::MetaData::read_from_buffered(BufReader::new(file), false).map_err(map_err)?;
    let (mut pixels, mut samples) = (0u64, 0u64);
    for h in meta.headers.iter() {
        let (w, hgt) = (h.layer_size.width() as u64, h.layer_size.height() as u64);
        let channels = h.channels.list.len() as u64;
        pixels = pixels.saturating_add(w.saturating_mul(hgt));
        samples = samples.saturating_add(w.saturating_mul(hgt).saturating_mul(channels));
        super::limits::check_image_size(path, FORMAT, w, hgt, channels)?;
    }
    if meta.headers.len() > 1 {
        // Several parts together: their samples count against one budget.
        let per_pixel = samples.div_ceil(pixels.max(1));
        super::limits::check_image_size(path, FORMAT, pixels, 1, per_pixel)?;
    }
    let file = File::open(path).map_err(|e| IoLayerError::io(path, "open", e))?;
    let image = exr::prelude::read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .all_layers()
        .all_attributes()
        // Strict: validates the chunk offset table and leftover bytes after decompression, so a
        // damaged file fails instead of decoding to plausible-looking wrong pixels.
        .pedantic()
        .from_buffered(BufReader::new(file))
        .map_err(map_err)?;
    let mut parts = Vec::new();
    for layer in image.layer_data {
        let (width, height) = (layer.size.width(), layer.size.height());
        let mut channels = Vec::new();
        for channel in layer.channel_data.list {
            let name = channel.name.to_string();
            if channel.sampling != Vec2(1, 1) {
                return Err(IoLayerError::unsupported(
                    path,
                    FORMAT,
                    format!(
                        "channel {name:?} is sub-sampled by {}x{}",
                        channel.sampling.x(),
                        channel.sampling.y()
                    ),
                ));
            }
            let integer = matches!(channel.sample_data, FlatSamples::U32(_));
            let samples: Vec<f32> = match channel.sample_data {
                FlatSamples::F16(v) => v.iter().map(|s| s.to_f32()).collect(),
                FlatSamples::F32(v) => v,
                // u32 ids/counts; exact up to 2^24, which covers any camera DN.
                FlatSamples::U32(v) => v.into_iter().map(|s| s as f32).collect(),
            };
            if samples.len() != width * height {
                return Err(IoLayerError::decode(
                    path,
                    FORMAT,
                    format!(
                        "channel {name:?} has {} samples for a {width}x{height} layer",
                        samples.len()
                    ),
                ));
            }
            channels.push(RawChannel {
                name,
                samples,
                integer,
            });
        }
        parts.push(Part {
            name: layer.attributes.layer_name.map(|t| t.to_string()),
            width,
            height,
            channels,
        });
    }
    Ok(parts)
}

/// Output channel order for a set of channel base names, and whether an alpha was dropped.
fn channel_order(bases: &[&str]) -> Option<(Vec<usize>, bool)> {
    let find = |n: &str| bases.iter().position(|b| *b == n);
    if bases.len() == 1 {
        return Some((vec![0], false));
    }
    let alpha = find("A").is_some();
    if let (Some(r), Some(g), Some(b)) = (find("R"), find("G"), find("B")) {
        if bases.len() == 3 + usize::from(alpha) {
            return Some((vec![r, g, b], alpha));
        }
    }
    if let (Some(y), true) = (find("Y"), alpha) {
        if bases.len() == 2 {
            return Some((vec![y], true));
        }
    }
    let numbered: Option<Vec<usize>> = (0..bases.len()).map(|i| find(&format!("C{i}"))).collect();
    numbered.map(|order| (order, false))
}

/// Interleaves channels (all of one layer) into an [`Image`], ordered by name.
fn assemble(
    path: &Path,
    width: usize,
    height: usize,
    channels: Vec<RawChannel>,
) -> Result<Image, IoLayerError> {
    let bases: Vec<&str> = channels.iter().map(|c| split_layer(&c.name).1).collect();
    let Some((order, dropped_alpha)) = channel_order(&bases) else {
        let names: Vec<&str> = channels.iter().map(|c| c.name.as_str()).collect();
        return Err(IoLayerError::unsupported(
            path,
            FORMAT,
            format!(
                "cannot map channels [{}] to an image: expected one channel (read as Y), \
                 R,G,B (+ optional A, dropped), Y,A, or C0..C(n-1); drop any other channel \
                 (such as Z)",
                names.join(", ")
            ),
        ));
    };
    if dropped_alpha {
        tracing::warn!(path = %path.display(), "EXR alpha channel dropped on read");
    }
    let n = order.len();
    let mut data = vec![0.0f32; width * height * n];
    for (k, &src) in order.iter().enumerate() {
        let plane = &channels[src].samples;
        for (dst, &s) in data.iter_mut().skip(k).step_by(n).zip(plane) {
            *dst = s;
        }
    }
    Image::from_vec(width, height, n, data).map_err(|e| IoLayerError::shape(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Regression: a few hundred bytes whose header declares 100000 x 100000 aborted the
    /// process in the decoder's allocation (exit 134); the header check refuses it first.
    #[test]
    fn a_header_declaring_a_huge_image_is_refused_before_allocation() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("huge.exr");
        write_exr(&p, &ramp(1, 1, 3), ExrCompression::None).unwrap();
        let mut bytes = std::fs::read(&p).unwrap();
        let key = b"dataWindow\0box2i\0";
        let at = bytes
            .windows(key.len())
            .position(|w| w == key)
            .expect("a dataWindow attribute")
            + key.len()
            + 4;
        bytes[at + 8..at + 12].copy_from_slice(&99_999i32.to_le_bytes());
        bytes[at + 12..at + 16].copy_from_slice(&99_999i32.to_le_bytes());
        std::fs::write(&p, &bytes).unwrap();
        assert!(bytes.len() < 1000);
        let err = read_exr(&p).unwrap_err();
        assert!(matches!(err, IoLayerError::TooLarge { .. }), "{err}");
        let msg = err.to_string();
        assert!(
            msg.contains("100000x100000") && msg.contains("huge.exr"),
            "{msg}"
        );
        assert!(read_exr_layers(&p).is_err());
    }

    fn ramp(w: usize, h: usize, c: usize) -> Image {
        let data = (0..w * h * c)
            .map(|i| (i as f32) * 0.37 - 5.0 + (i % 7) as f32 * 1e-3)
            .collect();
        Image::from_vec(w, h, c, data).unwrap()
    }

    #[test]
    fn round_trip_one_and_three_channels_exact_all_compressions() {
        let dir = tempfile::tempdir().unwrap();
        for c in [1, 3, 2] {
            for comp in [
                ExrCompression::None,
                ExrCompression::Zip,
                ExrCompression::Piz,
            ] {
                let im = ramp(17, 9, c);
                let p = dir.path().join(format!("r{c}{comp:?}.exr"));
                write_exr(&p, &im, comp).unwrap();
                let back = read_exr(&p).unwrap();
                assert_eq!(back.shape(), im.shape());
                let same = back
                    .data()
                    .iter()
                    .zip(im.data())
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{c} channels {comp:?} not bit-exact");
            }
        }
    }

    #[test]
    fn rgb_order_survives_alphabetical_storage() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("rgb.exr");
        let im = Image::from_vec(2, 1, 3, vec![1.0, 2.0, 3.0, 10.0, 20.0, 30.0]).unwrap();
        write_exr(&p, &im, ExrCompression::None).unwrap();
        let parts = read_parts(&p).unwrap();
        let stored: Vec<String> = parts[0].channel_names();
        assert_eq!(stored, vec!["B", "G", "R"]);
        assert_eq!(parts[0].channels[0].samples, vec![3.0, 30.0]);
        assert_eq!(read_exr(&p).unwrap(), im);
    }

    #[test]
    fn f16_single_channel_with_any_name_reads_as_y() {
        use exr::prelude::f16;
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("depth.exr");
        let samples: Vec<f16> = [0.5f32, 1.25, -2.0, 1024.0]
            .iter()
            .map(|&v| f16::from_f32(v))
            .collect();
        let channels = AnyChannels::sort(SmallVec::from_vec(vec![AnyChannel::new(
            "Z",
            FlatSamples::F16(samples),
        )]));
        let img = exr::image::Image::from_channels((2, 2), channels);
        img.write().to_file(&p).unwrap();
        let back = read_exr(&p).unwrap();
        assert_eq!(back.shape(), (2, 2, 1));
        assert_eq!(back.data(), &[0.5, 1.25, -2.0, 1024.0]);
    }

    #[test]
    fn rgba_drops_alpha_and_unknown_layout_names_channels() {
        let dir = tempfile::tempdir().unwrap();
        let mk = |names: &[&str]| {
            let list: Vec<AnyChannel<FlatSamples>> = names
                .iter()
                .enumerate()
                .map(|(i, n)| AnyChannel::new(*n, FlatSamples::F32(vec![i as f32; 4])))
                .collect();
            exr::image::Image::from_channels((2, 2), AnyChannels::sort(SmallVec::from_vec(list)))
        };
        let p = dir.path().join("rgba.exr");
        mk(&["R", "G", "B", "A"]).write().to_file(&p).unwrap();
        let im = read_exr(&p).unwrap();
        assert_eq!(im.channels(), 3);
        assert_eq!(&im.data()[..3], &[0.0, 1.0, 2.0]);

        let q = dir.path().join("uv.exr");
        mk(&["U", "V"]).write().to_file(&q).unwrap();
        let msg = read_exr(&q).unwrap_err().to_string();
        assert!(msg.contains("uv.exr"), "{msg}");
        assert!(msg.contains("[U, V]"), "{msg}");
    }

    #[test]
    fn layers_round_trip_and_read_exr_refuses_them() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("qa.exr");
        let direct = ramp(5, 4, 3);
        let sat = ramp(5, 4, 1);
        write_exr_layers(
            &p,
            &[("direct", &direct), ("saturated", &sat)],
            ExrCompression::Zip,
        )
        .unwrap();
        let names = read_parts(&p).unwrap()[0].channel_names();
        assert_eq!(
            names,
            vec!["direct.B", "direct.G", "direct.R", "saturated.Y"]
        );
        let layers = read_exr_layers(&p).unwrap();
        assert_eq!(layers.len(), 2);
        assert_eq!(layers[0], ("direct".to_string(), direct));
        assert_eq!(layers[1], ("saturated".to_string(), sat));
        let msg = read_exr(&p).unwrap_err().to_string();
        // Regression: the message named the internal function to call instead.
        assert!(!msg.contains("read_exr_layers"), "{msg}");
        assert!(msg.contains("several layers"), "{msg}");
        assert!(msg.contains("direct.R"), "{msg}");
    }

    #[test]
    fn single_prefixed_layer_reads_with_read_exr() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("one.exr");
        let g = ramp(3, 3, 3);
        write_exr_layers(&p, &[("global", &g)], ExrCompression::None).unwrap();
        assert_eq!(read_exr(&p).unwrap(), g);
    }

    #[test]
    fn layer_arguments_are_checked() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.exr");
        let a = ramp(3, 3, 1);
        let b = ramp(4, 3, 1);
        for layers in [
            vec![],
            vec![("", &a)],
            vec![("x", &a), ("x", &a)],
            vec![("x", &a), ("y", &b)],
            vec![("x.", &a)],
        ] {
            let err = write_exr_layers(&p, &layers, ExrCompression::None).unwrap_err();
            assert!(matches!(err, IoLayerError::InvalidArgument { .. }), "{err}");
            assert!(err.to_string().contains("bad.exr"));
        }
        assert!(!p.exists());
    }

    #[test]
    fn compression_serde_names() {
        assert_eq!(
            serde_json::to_string(&ExrCompression::Piz).unwrap(),
            "\"piz\""
        );
        let c: ExrCompression = serde_json::from_str("\"zip\"").unwrap();
        assert_eq!(c, ExrCompression::Zip);
        assert_eq!(ExrCompression::default(), ExrCompression::None);
        assert!(serde_json::from_str::<ExrCompression>("\"lzma\"").is_err());
    }
}
