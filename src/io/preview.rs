//! Tone-mapped 16-bit PNG previews of linear images, for looking at, never for measuring.
//!
//! One gain for all channels (colour balance is kept): the `percentile`-th percentile of all
//! finite samples maps to `percentile_level` of full scale, so a few hot or specular pixels clip
//! instead of darkening the whole picture. Values are clamped to 0..1 of full scale (negative
//! and NaN samples show black), optionally sRGB-encoded so that mid-tones look right on a
//! monitor, then stored as 0..65535.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::raster::{encode_u16, Container};
use super::IoLayerError;
use crate::image::Image;

/// How preview values are encoded after scaling.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PreviewTransfer {
    /// Store scaled linear values (viewers show them dark in the mid-tones).
    Linear,
    /// sRGB-encode the scaled values (what image viewers expect).
    #[default]
    Srgb,
}

/// Settings of [`write_preview_png16`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PreviewSettings {
    /// Percentile (0 < p ≤ 100) of the finite samples that sets the scale; default 99.5.
    pub percentile: f64,
    /// Fraction of full scale (0 < f ≤ 1) the percentile maps to; default 0.9, which leaves
    /// headroom so the brightest non-outlier detail does not clip.
    pub percentile_level: f64,
    /// Encoding after scaling; default sRGB.
    pub transfer: PreviewTransfer,
}

impl Default for PreviewSettings {
    fn default() -> Self {
        Self {
            percentile: 99.5,
            percentile_level: 0.9,
            transfer: PreviewTransfer::Srgb,
        }
    }
}

impl PreviewSettings {
    /// Checks the ranges documented on the fields.
    pub fn validate(&self) -> Result<(), IoLayerError> {
        if !(self.percentile > 0.0 && self.percentile <= 100.0) {
            return Err(IoLayerError::InvalidSettings {
                detail: format!(
                    "percentile must be in (0, 100], got {}",
                    crate::num::Num(self.percentile)
                ),
            });
        }
        if !(self.percentile_level > 0.0 && self.percentile_level <= 1.0) {
            return Err(IoLayerError::InvalidSettings {
                detail: format!(
                    "percentile_level must be in (0, 1], got {}",
                    crate::num::Num(self.percentile_level)
                ),
            });
        }
        Ok(())
    }
}

/// The scale a preview was made with, to print on a figure or log beside it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PreviewScale {
    /// The linear value at the chosen percentile (or the maximum, when the percentile is ≤ 0
    /// because most of the image is black); 0 when no sample is positive.
    pub reference_value: f32,
    /// Fraction of full scale per linear unit, before the transfer; 0 for an all-black preview.
    pub gain: f64,
}

/// Writes a 1- or 3-channel linear image as a tone-mapped 16-bit PNG (see the module docs) and
/// returns the scale used.
pub fn write_preview_png16(
    path: &Path,
    image: &Image,
    settings: &PreviewSettings,
) -> Result<PreviewScale, IoLayerError> {
    settings
        .validate()
        .map_err(|e| IoLayerError::invalid(path, e.to_string()))?;
    if !matches!(image.channels(), 1 | 3) {
        return Err(IoLayerError::invalid(
            path,
            format!(
                "a preview needs 1 or 3 channels, the image has {}",
                image.channels()
            ),
        ));
    }
    let scale = preview_scale(image, settings);
    let samples = image
        .data()
        .iter()
        .map(|&v| {
            let x = (f64::from(v) * scale.gain).clamp(0.0, 1.0);
            let x = if x.is_nan() { 0.0 } else { x };
            let y = match settings.transfer {
                PreviewTransfer::Linear => x,
                PreviewTransfer::Srgb => linear_to_srgb(x),
            };
            (y * 65535.0).round() as u16
        })
        .collect();
    encode_u16(path, image, samples, Container::Png)?;
    Ok(scale)
}

fn preview_scale(image: &Image, settings: &PreviewSettings) -> PreviewScale {
    let mut finite: Vec<f32> = image
        .data()
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .collect();
    if finite.is_empty() {
        return PreviewScale {
            reference_value: 0.0,
            gain: 0.0,
        };
    }
    // Nearest-rank percentile: the smallest sample with at least p% of samples at or below it.
    let n = finite.len();
    let rank = ((settings.percentile / 100.0) * n as f64).ceil() as usize;
    let index = rank.clamp(1, n) - 1;
    let (_, &mut at_percentile, _) = finite.select_nth_unstable_by(index, f32::total_cmp);
    let reference = if at_percentile > 0.0 {
        at_percentile
    } else {
        // Sparse images (a thin projected line on black) have a zero percentile; fall back to
        // the maximum so the line is still visible.
        finite.iter().copied().fold(0.0f32, f32::max)
    };
    if reference > 0.0 {
        PreviewScale {
            reference_value: reference,
            gain: settings.percentile_level / f64::from(reference),
        }
    } else {
        PreviewScale {
            reference_value: 0.0,
            gain: 0.0,
        }
    }
}

/// IEC 61966-2-1 sRGB encoding, 0..1 → 0..1.
fn linear_to_srgb(x: f64) -> f64 {
    if x <= 0.003_130_8 {
        12.92 * x
    } else {
        1.055 * x.powf(1.0 / 2.4) - 0.055
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::raster::srgb_to_linear;
    use crate::io::read_image;
    use proptest::prelude::*;

    fn linear() -> PreviewSettings {
        PreviewSettings {
            transfer: PreviewTransfer::Linear,
            ..PreviewSettings::default()
        }
    }

    #[test]
    fn percentile_maps_to_level_and_outliers_clip() {
        let dir = tempfile::tempdir().unwrap();
        // 1000 samples 1..=1000 plus one hot pixel far above.
        let mut data: Vec<f32> = (1..=1000).map(|v| v as f32).collect();
        data.push(1e6);
        data.extend(std::iter::repeat_n(0.0, 23));
        let im = Image::from_vec(32, 32, 1, data).unwrap();
        let p = dir.path().join("prev.png");
        let s = PreviewSettings {
            percentile: 50.0,
            ..linear()
        };
        let scale = write_preview_png16(&p, &im, &s).unwrap();
        // 1024 samples, rank 512 → the 512th smallest: 23 zeros then 1.. → value 489.
        assert_eq!(scale.reference_value, 489.0);
        assert!((scale.gain - 0.9 / 489.0).abs() < 1e-12);
        let back = read_image(&p).unwrap();
        // Value 489 sits at index 488, the hot pixel at 1000, zeros from 1001.
        assert_eq!(back.data()[488], (0.9f64 * 65535.0).round() as f32);
        assert_eq!(back.data()[999], 65535.0, "1000 > 489/0.9 clips");
        assert_eq!(back.data()[1000], 65535.0, "hot pixel clips");
        assert_eq!(back.data()[1001], 0.0);
        assert_eq!(back.data()[0], (0.9f64 / 489.0 * 65535.0).round() as f32);
    }

    #[test]
    fn srgb_preview_brightens_mid_tones() {
        let dir = tempfile::tempdir().unwrap();
        let im = Image::from_vec(2, 1, 3, vec![0.2, 0.2, 0.2, 1.0, 1.0, 1.0]).unwrap();
        let s = PreviewSettings {
            percentile: 100.0,
            percentile_level: 1.0,
            transfer: PreviewTransfer::Srgb,
        };
        let p = dir.path().join("srgb.png");
        write_preview_png16(&p, &im, &s).unwrap();
        let back = read_image(&p).unwrap();
        let mid = f64::from(back.data()[0]) / 65535.0;
        assert!((srgb_to_linear(mid) - 0.2).abs() < 1e-4, "{mid}");
        assert_eq!(back.data()[3], 65535.0);
    }

    #[test]
    fn sparse_and_black_images() {
        let dir = tempfile::tempdir().unwrap();
        let mut im = Image::zeros(10, 10, 1).unwrap();
        im.set(3, 4, 0, 50.0);
        let p = dir.path().join("line.png");
        let scale = write_preview_png16(&p, &im, &linear()).unwrap();
        assert_eq!(scale.reference_value, 50.0);
        assert_eq!(read_image(&p).unwrap().get(3, 4, 0), Some(58982.0));
        let black = Image::filled(4, 4, 3, f32::NAN).unwrap();
        let scale = write_preview_png16(&p, &black, &linear()).unwrap();
        assert_eq!(scale.gain, 0.0);
        assert!(read_image(&p).unwrap().data().iter().all(|&v| v == 0.0));
    }

    #[test]
    fn settings_are_validated_and_deny_unknown_fields() {
        let dir = tempfile::tempdir().unwrap();
        let im = Image::zeros(2, 2, 1).unwrap();
        let p = dir.path().join("v.png");
        for (pc, lv) in [
            (0.0, 0.9),
            (100.5, 0.9),
            (f64::NAN, 0.9),
            (99.0, 0.0),
            (99.0, 1.5),
        ] {
            let s = PreviewSettings {
                percentile: pc,
                percentile_level: lv,
                ..PreviewSettings::default()
            };
            assert!(s.validate().is_err());
            let err = write_preview_png16(&p, &im, &s).unwrap_err().to_string();
            assert!(err.contains("v.png"), "{err}");
        }
        assert!(PreviewSettings::default().validate().is_ok());
        let s: PreviewSettings = serde_json::from_str(r#"{"percentile": 99.0}"#).unwrap();
        assert_eq!(s.percentile_level, 0.9);
        assert!(serde_json::from_str::<PreviewSettings>(r#"{"gamma": 2.2}"#).is_err());
        let four = Image::zeros(2, 2, 4).unwrap();
        assert!(write_preview_png16(&p, &four, &PreviewSettings::default()).is_err());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn srgb_encode_inverts_decode(x in 0.0f64..=1.0) {
            prop_assert!((srgb_to_linear(linear_to_srgb(x)) - x).abs() < 1e-12);
        }

        #[test]
        fn gain_is_invariant_to_scaling_the_image(k in 0.01f32..100.0, seed in 0u32..1000) {
            let data: Vec<f32> = (0..64u32)
                .map(|i| ((i.wrapping_mul(2654435761).wrapping_add(seed)) % 1000) as f32 + 1.0)
                .collect();
            let a = Image::from_vec(8, 8, 1, data.clone()).unwrap();
            let b = Image::from_vec(8, 8, 1, data.iter().map(|v| v * k).collect()).unwrap();
            let s = PreviewSettings::default();
            let (sa, sb) = (preview_scale(&a, &s), preview_scale(&b, &s));
            // The preview of k·image equals the preview of image: gain scales by 1/k.
            let ratio = sa.gain / (sb.gain * f64::from(k));
            prop_assert!((ratio - 1.0).abs() < 1e-5, "ratio {}", ratio);
        }
    }
}
