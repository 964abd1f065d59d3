//! Small 8-bit previews of a session's images for clients to look at: of the separation once
//! it is written, and before that of a running max/min over the frames captured so far.

use crate::image::Image;
use crate::session::RecordedRole;

/// The separation so far: the per-pixel max and min over the session's shifted binary
/// frames, as they arrive (Nayar's max/min: direct = max − min, global = min / lit fraction).
/// Full resolution: averaging a high-frequency frame down first would average its pattern
/// away. A look only; the session's own separation replaces it once written.
#[derive(Debug, Default)]
pub struct LivePreview {
    shape: (usize, usize, usize),
    max: Vec<f32>,
    min: Vec<f32>,
    lit_fraction: f64,
    frames: usize,
}

impl LivePreview {
    /// Folds in a frame if it is one of the separation's shifted binary patterns.
    pub fn add(&mut self, role: &RecordedRole, img: &Image) {
        let lit = match *role {
            RecordedRole::HighFrequency { lit_fraction }
            | RecordedRole::Stripes { lit_fraction, .. } => lit_fraction,
            RecordedRole::Checker { .. } => 0.5,
            _ => return,
        };
        if !(lit > 0.0 && lit < 1.0) {
            return;
        }
        if self.frames == 0 || self.shape != img.shape() {
            self.shape = img.shape();
            self.max = img.data().to_vec();
            self.min = img.data().to_vec();
            self.lit_fraction = lit;
            self.frames = 1;
            return;
        }
        for ((hi, lo), v) in self.max.iter_mut().zip(&mut self.min).zip(img.data()) {
            *hi = hi.max(*v);
            *lo = lo.min(*v);
        }
        self.frames += 1;
    }

    /// Frames folded in so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// `direct` or `global` so far; `None` before two frames.
    pub fn image(&self, which: &str) -> Option<Image> {
        if self.frames < 2 {
            return None;
        }
        let (w, h, c) = self.shape;
        let data: Vec<f32> = match which {
            "direct" => self.max.iter().zip(&self.min).map(|(a, b)| a - b).collect(),
            "global" => {
                let k = (1.0 / self.lit_fraction) as f32;
                self.min.iter().map(|v| v * k).collect()
            }
            _ => return None,
        };
        Image::from_vec(w, h, c, data).ok()
    }
}

/// `img` box-downsampled to at most `max_width` px wide, scaled so its 99th percentile is
/// white, gamma 1/2.2, as PNG bytes (grey or RGB).
pub fn png(img: &Image, max_width: usize) -> Result<Vec<u8>, String> {
    let (w, h, c) = (img.width(), img.height(), img.channels());
    if w == 0 || h == 0 || c == 0 {
        return Err("empty image".into());
    }
    let step = w.div_ceil(max_width.max(1)).max(1);
    let (ow, oh) = (w.div_ceil(step), h.div_ceil(step));
    let data = img.data();
    let mut small = vec![0f32; ow * oh * c];
    for oy in 0..oh {
        for ox in 0..ow {
            for ch in 0..c {
                let (mut sum, mut n) = (0f32, 0u32);
                for y in oy * step..((oy + 1) * step).min(h) {
                    for x in ox * step..((ox + 1) * step).min(w) {
                        let v = data[(y * w + x) * c + ch];
                        if v.is_finite() {
                            sum += v;
                            n += 1;
                        }
                    }
                }
                small[(oy * ow + ox) * c + ch] = if n > 0 { sum / n as f32 } else { 0.0 };
            }
        }
    }
    let mut sorted: Vec<f32> = small.iter().copied().filter(|v| *v > 0.0).collect();
    sorted.sort_by(f32::total_cmp);
    let white = sorted
        .get(sorted.len().saturating_sub(1) * 99 / 100)
        .copied()
        .filter(|v| *v > 0.0)
        .unwrap_or(1.0);
    let bytes: Vec<u8> = small
        .iter()
        .map(|v| ((v / white).clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0).round() as u8)
        .collect();
    let colour = match c {
        1 => image::ExtendedColorType::L8,
        3 => image::ExtendedColorType::Rgb8,
        n => return Err(format!("{n} channels: previews are grey or RGB")),
    };
    let mut out = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut out),
        &bytes,
        ow as u32,
        oh as u32,
        colour,
    )
    .map_err(|e| e.to_string())?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_live_preview_is_max_minus_min_and_min_over_the_lit_fraction() {
        let mut live = LivePreview::default();
        let role = RecordedRole::Checker {
            square_px: 1,
            offset_px: [0, 0],
        };
        let frame = |v: [f32; 2]| Image::from_vec(2, 1, 1, v.to_vec()).unwrap();
        live.add(&role, &frame([3.0, 1.0]));
        assert!(live.image("direct").is_none(), "one frame is no separation");
        // Lines and calibration frames are not the separation's.
        live.add(&RecordedRole::White, &frame([9.0, 9.0]));
        live.add(&role, &frame([1.0, 3.0]));
        assert_eq!(live.frames(), 2);
        assert_eq!(live.image("direct").unwrap().data(), &[2.0, 2.0]);
        assert_eq!(live.image("global").unwrap().data(), &[2.0, 2.0]);
        assert!(live.image("qa").is_none());
        // A frame of another shape starts over rather than mixing sizes.
        live.add(&role, &Image::from_vec(1, 1, 1, vec![5.0]).unwrap());
        assert_eq!(live.frames(), 1);
    }

    #[test]
    fn a_preview_is_a_small_png_of_the_image() {
        let img = Image::from_vec(
            600,
            2,
            3,
            (0..600 * 2 * 3).map(|i| (i % 7) as f32).collect(),
        )
        .unwrap();
        let png = png(&img, 256).unwrap();
        let back = image::load_from_memory(&png).unwrap();
        assert_eq!((back.width(), back.height()), (200, 1));
        assert!(png.starts_with(b"\x89PNG"));
    }
}
