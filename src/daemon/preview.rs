//! Small 8-bit previews of a session's images for clients to look at.

use crate::image::Image;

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
