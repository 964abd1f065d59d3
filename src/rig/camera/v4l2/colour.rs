//! The Y'CbCr matrix and range that a V4L2 format's colorimetry fields name.

use super::sys::raw;
use crate::rig::camera::pixels::YuvMatrix;

impl YuvMatrix {
    /// From the `v4l2_pix_format` fields, resolving the DEFAULT values the way the kernel's
    /// `V4L2_MAP_*_DEFAULT` macros do.
    pub fn from_format(colorspace: u32, ycbcr_enc: u32, quantization: u32) -> Self {
        let enc = if ycbcr_enc == raw::v4l2_ycbcr_encoding_V4L2_YCBCR_ENC_DEFAULT {
            match colorspace {
                raw::v4l2_colorspace_V4L2_COLORSPACE_REC709
                | raw::v4l2_colorspace_V4L2_COLORSPACE_DCI_P3 => {
                    raw::v4l2_ycbcr_encoding_V4L2_YCBCR_ENC_709
                }
                raw::v4l2_colorspace_V4L2_COLORSPACE_BT2020 => {
                    raw::v4l2_ycbcr_encoding_V4L2_YCBCR_ENC_BT2020
                }
                raw::v4l2_colorspace_V4L2_COLORSPACE_SMPTE240M => {
                    raw::v4l2_ycbcr_encoding_V4L2_YCBCR_ENC_SMPTE240M
                }
                _ => raw::v4l2_ycbcr_encoding_V4L2_YCBCR_ENC_601,
            }
        } else {
            ycbcr_enc
        };
        let full_range = match quantization {
            raw::v4l2_quantization_V4L2_QUANTIZATION_FULL_RANGE => true,
            raw::v4l2_quantization_V4L2_QUANTIZATION_LIM_RANGE => false,
            // DEFAULT: full range only for JPEG's colorspace (the kernel's rule for YUV).
            _ => colorspace == raw::v4l2_colorspace_V4L2_COLORSPACE_JPEG,
        };
        let (name, kr, kb) = match enc {
            raw::v4l2_ycbcr_encoding_V4L2_YCBCR_ENC_709
            | raw::v4l2_ycbcr_encoding_V4L2_YCBCR_ENC_XV709 => ("BT.709", 0.2126, 0.0722),
            raw::v4l2_ycbcr_encoding_V4L2_YCBCR_ENC_BT2020
            | raw::v4l2_ycbcr_encoding_V4L2_YCBCR_ENC_BT2020_CONST_LUM => {
                ("BT.2020", 0.2627, 0.0593)
            }
            raw::v4l2_ycbcr_encoding_V4L2_YCBCR_ENC_SMPTE240M => ("SMPTE 240M", 0.212, 0.087),
            _ => ("BT.601", 0.299, 0.114),
        };
        Self {
            name,
            kr,
            kb,
            full_range,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matrix_defaults_follow_the_kernel() {
        let m = YuvMatrix::from_format(raw::v4l2_colorspace_V4L2_COLORSPACE_SRGB, 0, 0);
        assert_eq!((m.name, m.full_range), ("BT.601", false));
        let m = YuvMatrix::from_format(raw::v4l2_colorspace_V4L2_COLORSPACE_REC709, 0, 0);
        assert_eq!(m.name, "BT.709");
        let m = YuvMatrix::from_format(raw::v4l2_colorspace_V4L2_COLORSPACE_JPEG, 0, 0);
        assert!(m.full_range);
        let m = YuvMatrix::from_format(
            raw::v4l2_colorspace_V4L2_COLORSPACE_SRGB,
            raw::v4l2_ycbcr_encoding_V4L2_YCBCR_ENC_709,
            raw::v4l2_quantization_V4L2_QUANTIZATION_FULL_RANGE,
        );
        assert_eq!((m.name, m.full_range), ("BT.709", true));
    }
}
