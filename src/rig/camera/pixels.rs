//! Pixel formats of the V4L2-style backends (V4L2 itself, and nokhwa): which fourccs they
//! take, and how a buffer becomes an [`Image`].
//!
//! Raw formats stay raw: greyscale (`GREY`, `Y10`, `Y12`, `Y16`, `Y16-BE`) and Bayer mosaics
//! (8-bit, and 10/12/16-bit in 16-bit little-endian containers) become one channel of the
//! sensor's counts, unscaled and not demosaiced, which is what the scattering fit wants.
//! `RGB3`/`BGR3` become three channels as sent. Packed 4:2:2 YUV (`YUYV`, `UYVY`, `YVYU`,
//! `VYUY`) is converted to R, G, B with the matrix and range the driver reports in its format
//! (BT.601 or BT.709 or BT.2020, limited or full range), clamped to 0–255; the values stay
//! gamma-encoded as the camera sent them, and the conversion is recorded in the accepted
//! settings. Compressed formats (`MJPG`, `JPEG`, `H264`) are refused: decoding them needs a
//! codec the project does not carry, and a lossy codec is no measurement format anyway.
//!
//! Pure data handling: no device, no ioctl (the V4L2 colorimetry that picks a [`YuvMatrix`]
//! is in the V4L2 backend).

/// Big-endian variant flag of a fourcc (`Y16 ` with it is `Y16-BE`).
pub const FOURCC_BE: u32 = 1 << 31;

/// `YUYV`, `Y16` (trailing spaces dropped), `Y16-BE` for the big-endian flag.
pub fn fourcc_text(code: u32) -> String {
    let bytes = (code & !FOURCC_BE).to_le_bytes();
    let mut s: String = bytes
        .iter()
        .map(|&b| {
            if b.is_ascii_graphic() || b == b' ' {
                b as char
            } else {
                '?'
            }
        })
        .collect();
    s = s.trim_end().to_string();
    if code & FOURCC_BE != 0 {
        s.push_str("-BE");
    }
    s
}

/// Parses a fourcc as a user writes it: `YUYV`, `Y16` (padded with spaces), `Y16-BE`, case as
/// given (fourccs are case-sensitive: `Y10 ` and `y10 ` differ).
pub fn parse_fourcc(text: &str) -> Option<u32> {
    let (base, be) = match text.strip_suffix("-BE") {
        Some(b) => (b, true),
        None => (text, false),
    };
    if base.is_empty() || base.len() > 4 || !base.bytes().all(|b| b.is_ascii_graphic()) {
        return None;
    }
    let mut bytes = [b' '; 4];
    bytes[..base.len()].copy_from_slice(base.as_bytes());
    let code = u32::from_le_bytes(bytes);
    Some(if be { code | FOURCC_BE } else { code })
}

use crate::image::Image;

/// Which Y'CbCr matrix and range a YUV format uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct YuvMatrix {
    pub name: &'static str,
    pub kr: f32,
    pub kb: f32,
    pub full_range: bool,
}

impl YuvMatrix {
    pub const BT601: YuvMatrix = YuvMatrix {
        name: "BT.601",
        kr: 0.299,
        kb: 0.114,
        full_range: false,
    };

    /// Per-byte tables: R = y[Y] + rv[V], G = y[Y] + gu[U] + gv[V], B = y[Y] + bu[U].
    fn tables(&self) -> YuvTables {
        let kg = 1.0 - self.kr - self.kb;
        let (y_off, y_scale, c_scale) = if self.full_range {
            (0.0, 1.0, 1.0)
        } else {
            (16.0, 255.0 / 219.0, 255.0 / 224.0)
        };
        let mut t = YuvTables {
            y: [0.0; 256],
            rv: [0.0; 256],
            gu: [0.0; 256],
            gv: [0.0; 256],
            bu: [0.0; 256],
        };
        for i in 0..256 {
            let v = i as f32;
            t.y[i] = (v - y_off) * y_scale;
            let c = (v - 128.0) * c_scale;
            t.rv[i] = 2.0 * (1.0 - self.kr) * c;
            t.bu[i] = 2.0 * (1.0 - self.kb) * c;
            t.gu[i] = -2.0 * self.kb * (1.0 - self.kb) / kg * c;
            t.gv[i] = -2.0 * self.kr * (1.0 - self.kr) / kg * c;
        }
        t
    }
}

struct YuvTables {
    y: [f32; 256],
    rv: [f32; 256],
    gu: [f32; 256],
    gv: [f32; 256],
    bu: [f32; 256],
}

/// How one buffer's bytes are laid out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Layout {
    /// 8-bit greyscale or 8-bit Bayer (`cfa` names the mosaic).
    Mono8 { cfa: Option<&'static str> },
    /// 16-bit containers holding `bits` significant bits, little-endian unless `big_endian`.
    Mono16 {
        bits: u32,
        big_endian: bool,
        cfa: Option<&'static str>,
    },
    /// Packed 4:2:2: byte offsets of Y0, U, Y1, V within each 4-byte pair of pixels.
    Yuv422 {
        order: [usize; 4],
        matrix: YuvMatrix,
    },
    /// 24-bit RGB: byte offsets of R, G, B.
    Rgb24 { order: [usize; 3] },
}

/// What a fourcc is to this backend.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Kind {
    Raw(Layout),
    /// Compressed (MJPEG, JPEG, H.264, ...): refused.
    Compressed,
    /// Anything else (planar YUV, packed 10-bit, 16-bit RGB, ...).
    Unhandled,
}

fn code(text: &str) -> u32 {
    parse_fourcc(text).unwrap_or(0)
}

/// The layout of `fourcc`. YUV formats take `matrix`, resolved from the driver's format.
pub fn kind_of(fourcc: u32, matrix: YuvMatrix) -> Kind {
    let t = |s: &str| code(s) == fourcc;
    let mono16 = |bits, cfa| {
        Kind::Raw(Layout::Mono16 {
            bits,
            big_endian: false,
            cfa,
        })
    };
    if t("GREY") {
        return Kind::Raw(Layout::Mono8 { cfa: None });
    }
    for (name, cfa) in [
        ("BA81", "BGGR"),
        ("GBRG", "GBRG"),
        ("GRBG", "GRBG"),
        ("RGGB", "RGGB"),
    ] {
        if t(name) {
            return Kind::Raw(Layout::Mono8 { cfa: Some(cfa) });
        }
    }
    for (name, bits) in [("Y10", 10), ("Y12", 12), ("Y14", 14), ("Y16", 16)] {
        if t(name) {
            return mono16(bits, None);
        }
    }
    if t("Y16-BE") {
        return Kind::Raw(Layout::Mono16 {
            bits: 16,
            big_endian: true,
            cfa: None,
        });
    }
    for (name, bits, cfa) in [
        ("BG10", 10, "BGGR"),
        ("GB10", 10, "GBRG"),
        ("BA10", 10, "GRBG"),
        ("RG10", 10, "RGGB"),
        ("BG12", 12, "BGGR"),
        ("GB12", 12, "GBRG"),
        ("BA12", 12, "GRBG"),
        ("RG12", 12, "RGGB"),
        ("BYR2", 16, "BGGR"),
        ("GB16", 16, "GBRG"),
        ("GR16", 16, "GRBG"),
        ("RG16", 16, "RGGB"),
    ] {
        if t(name) {
            return mono16(bits, Some(cfa));
        }
    }
    for (name, order) in [
        ("YUYV", [0, 1, 2, 3]),
        ("UYVY", [1, 0, 3, 2]),
        ("YVYU", [0, 3, 2, 1]),
        ("VYUY", [1, 2, 3, 0]),
    ] {
        if t(name) {
            return Kind::Raw(Layout::Yuv422 { order, matrix });
        }
    }
    if t("RGB3") {
        return Kind::Raw(Layout::Rgb24 { order: [0, 1, 2] });
    }
    if t("BGR3") {
        return Kind::Raw(Layout::Rgb24 { order: [2, 1, 0] });
    }
    if [
        "MJPG", "JPEG", "H264", "HEVC", "VP80", "VP90", "MPG1", "MPG2", "MPG4",
    ]
    .iter()
    .any(|s| t(s))
    {
        return Kind::Compressed;
    }
    Kind::Unhandled
}

impl Layout {
    pub fn channels(&self) -> usize {
        match self {
            Self::Mono8 { .. } | Self::Mono16 { .. } => 1,
            Self::Yuv422 { .. } | Self::Rgb24 { .. } => 3,
        }
    }
    pub fn bit_depth(&self) -> u32 {
        match self {
            Self::Mono16 { bits, .. } => *bits,
            _ => 8,
        }
    }
    /// Bytes one row of `width` pixels needs at least.
    pub fn row_bytes(&self, width: usize) -> usize {
        match self {
            Self::Mono8 { .. } => width,
            Self::Mono16 { .. } => width * 2,
            // Pairs of pixels; an odd width still occupies a whole pair.
            Self::Yuv422 { .. } => width.div_ceil(2) * 4,
            Self::Rgb24 { .. } => width * 3,
        }
    }
    /// Bytes a whole frame needs with rows `stride` bytes apart (the last row unpadded).
    pub fn frame_bytes(&self, width: usize, height: usize, stride: usize) -> usize {
        let row = self.row_bytes(width);
        stride.max(row) * height.saturating_sub(1) + row
    }

    /// For the accepted settings: what was done to the pixels.
    pub fn conversion(&self, fourcc: &str) -> String {
        match self {
            Self::Mono8 { cfa: None } => {
                format!("none: {fourcc} kept as raw 8-bit counts in 1 channel")
            }
            Self::Mono8 { cfa: Some(cfa) } => format!(
                "none: {fourcc} Bayer {cfa} mosaic kept as raw 8-bit counts in 1 channel, not demosaiced"
            ),
            Self::Mono16 {
                bits,
                big_endian,
                cfa,
            } => format!(
                "none: {fourcc} kept as raw {bits}-bit counts ({} 16-bit words, unscaled) in 1 channel{}",
                if *big_endian { "big-endian" } else { "little-endian" },
                cfa.map(|c| format!(", Bayer {c} mosaic not demosaiced"))
                    .unwrap_or_default()
            ),
            Self::Yuv422 { matrix, .. } => format!(
                "{fourcc} → RGB ({} {} range, clamped to 0–255, gamma-encoded as sent)",
                matrix.name,
                if matrix.full_range { "full" } else { "limited" }
            ),
            Self::Rgb24 { .. } => format!("none: {fourcc} kept as 8-bit R, G, B"),
        }
    }
}

/// Decodes one buffer (`data` cut to `bytesused`) into an image. `stride` is the driver's
/// `bytesperline` (rows may be padded).
pub fn decode(
    layout: &Layout,
    width: usize,
    height: usize,
    stride: usize,
    data: &[u8],
) -> Result<Image, String> {
    let row = layout.row_bytes(width);
    let stride = stride.max(row);
    let needed = layout.frame_bytes(width, height, stride);
    if height == 0 || width == 0 {
        return Err(format!("empty frame size {width}x{height}"));
    }
    if data.len() < needed {
        return Err(format!(
            "the buffer holds {} bytes, a {width}x{height} frame needs {needed}",
            data.len()
        ));
    }
    let channels = layout.channels();
    let mut out = Vec::with_capacity(width * height * channels);
    for y in 0..height {
        let line = &data[y * stride..y * stride + row];
        match layout {
            Layout::Mono8 { .. } => out.extend(line.iter().map(|&b| f32::from(b))),
            Layout::Mono16 { big_endian, .. } => {
                out.extend(line.chunks_exact(2).map(|p| {
                    let v = if *big_endian {
                        u16::from_be_bytes([p[0], p[1]])
                    } else {
                        u16::from_le_bytes([p[0], p[1]])
                    };
                    f32::from(v)
                }));
            }
            Layout::Rgb24 { order } => {
                for p in line.chunks_exact(3) {
                    out.extend_from_slice(&[
                        f32::from(p[order[0]]),
                        f32::from(p[order[1]]),
                        f32::from(p[order[2]]),
                    ]);
                }
            }
            Layout::Yuv422 { order, matrix } => {
                yuv422_row(line, width, order, &matrix.tables(), &mut out);
            }
        }
    }
    Image::from_vec(width, height, channels, out).map_err(|e| e.to_string())
}

fn yuv422_row(line: &[u8], width: usize, order: &[usize; 4], t: &YuvTables, out: &mut Vec<f32>) {
    let [oy0, ou, oy1, ov] = *order;
    let mut x = 0;
    for pair in line.chunks_exact(4) {
        let (u, v) = (pair[ou] as usize, pair[ov] as usize);
        let (rv, g_uv, bu) = (t.rv[v], t.gu[u] + t.gv[v], t.bu[u]);
        for y in [pair[oy0], pair[oy1]] {
            if x == width {
                break;
            }
            let l = t.y[y as usize];
            out.extend_from_slice(&[
                (l + rv).clamp(0.0, 255.0),
                (l + g_uv).clamp(0.0, 255.0),
                (l + bu).clamp(0.0, 255.0),
            ]);
            x += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fourcc(s: &str) -> u32 {
        parse_fourcc(s).unwrap()
    }

    #[test]
    fn kinds_of_common_fourccs() {
        let m = YuvMatrix::BT601;
        assert_eq!(
            kind_of(fourcc("GREY"), m),
            Kind::Raw(Layout::Mono8 { cfa: None })
        );
        assert!(matches!(
            kind_of(fourcc("Y12"), m),
            Kind::Raw(Layout::Mono16 {
                bits: 12,
                big_endian: false,
                cfa: None
            })
        ));
        assert!(matches!(
            kind_of(fourcc("Y16-BE"), m),
            Kind::Raw(Layout::Mono16 {
                big_endian: true,
                ..
            })
        ));
        assert!(matches!(
            kind_of(fourcc("RG10"), m),
            Kind::Raw(Layout::Mono16 {
                bits: 10,
                cfa: Some("RGGB"),
                ..
            })
        ));
        assert!(matches!(
            kind_of(fourcc("YUYV"), m),
            Kind::Raw(Layout::Yuv422 { .. })
        ));
        assert_eq!(kind_of(fourcc("MJPG"), m), Kind::Compressed);
        assert_eq!(kind_of(fourcc("NV12"), m), Kind::Unhandled);
    }

    #[test]
    fn raw_formats_keep_counts_and_honour_the_stride() {
        // 3x2 Y16 little-endian with 2 bytes of row padding.
        let mut data = Vec::new();
        for row in [[1u16, 1023, 65535], [0, 4095, 7]] {
            for v in row {
                data.extend_from_slice(&v.to_le_bytes());
            }
            data.extend_from_slice(&[0xee, 0xee]);
        }
        let layout = Layout::Mono16 {
            bits: 16,
            big_endian: false,
            cfa: None,
        };
        let img = decode(&layout, 3, 2, 8, &data).unwrap();
        assert_eq!(img.data(), &[1.0, 1023.0, 65535.0, 0.0, 4095.0, 7.0]);
        // The last row needs no padding after it.
        assert!(decode(&layout, 3, 2, 8, &data[..14]).is_ok());
        assert!(decode(&layout, 3, 2, 8, &data[..13])
            .unwrap_err()
            .contains("needs 14"));

        let be = Layout::Mono16 {
            bits: 16,
            big_endian: true,
            cfa: None,
        };
        assert_eq!(
            decode(&be, 1, 1, 2, &[0x01, 0x02]).unwrap().data(),
            &[258.0]
        );
        let grey = Layout::Mono8 { cfa: None };
        assert_eq!(
            decode(&grey, 2, 1, 0, &[7, 250]).unwrap().data(),
            &[7.0, 250.0]
        );
    }

    #[test]
    fn yuyv_limited_range_bt601_gives_the_reference_colours() {
        let layout = Layout::Yuv422 {
            order: [0, 1, 2, 3],
            matrix: YuvMatrix::BT601,
        };
        // Black, white, then limited-range BT.601 red (Y 81, U 90, V 240).
        let data = [16, 128, 235, 128, 81, 90, 81, 240];
        let img = decode(&layout, 4, 1, 8, &data).unwrap();
        let px = img.data();
        let close = |a: f32, b: f32| (a - b).abs() < 1.5;
        assert!(px[0..3].iter().all(|&v| close(v, 0.0)), "{px:?}");
        assert!(px[3..6].iter().all(|&v| close(v, 255.0)), "{px:?}");
        assert!(
            close(px[6], 255.0) && close(px[7], 0.0) && close(px[8], 0.0),
            "{px:?}"
        );
        // Every value is clamped into 0..=255.
        let wild = decode(&layout, 2, 1, 4, &[255, 0, 255, 255]).unwrap();
        assert!(wild.data().iter().all(|v| (0.0..=255.0).contains(v)));
    }

    #[test]
    fn uyvy_and_odd_widths() {
        let layout = Layout::Yuv422 {
            order: [1, 0, 3, 2],
            matrix: YuvMatrix {
                full_range: true,
                ..YuvMatrix::BT601
            },
        };
        // Full range grey 100 and 200: U = V = 128.
        let img = decode(&layout, 3, 1, 8, &[128, 100, 128, 200, 128, 50, 128, 0]).unwrap();
        assert_eq!(img.width(), 3);
        let px = img.data();
        assert!(
            (px[0] - 100.0).abs() < 1e-3
                && (px[4] - 200.0).abs() < 1e-3
                && (px[8] - 50.0).abs() < 1e-3
        );
    }
}
