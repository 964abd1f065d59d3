//! The raw frame store format: 16-bit PNG when lossless, EXR float32 otherwise.
//!
//! Camera frames are integer DN and compress well as 16-bit PNG, which every tool opens; frames
//! that are not (averaged, dark-subtracted, simulated with float noise) go to EXR so nothing is
//! rounded. [`crate::io::read_image`] reads both back exactly.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use super::exr_file::{write_exr, ExrCompression};
use super::raster::write_png16;
use super::IoLayerError;
use crate::image::Image;

/// True when every sample is an integer in 0..=65535 (and not −0.0) and there are 1 or 3
/// channels, i.e. when a 16-bit PNG holds the image exactly.
pub fn fits_png16(image: &Image) -> bool {
    matches!(image.channels(), 1 | 3)
        && image
            .data()
            .iter()
            .all(|&v| (0.0..=65535.0).contains(&v) && v.fract() == 0.0 && !v.is_sign_negative())
}

/// Writes a frame losslessly, choosing the format: `<path_without_ext>.png` (16-bit) when
/// [`fits_png16`], else `<path_without_ext>.exr` (float32, uncompressed). The extension is
/// appended, never substituted (`frame.0007` becomes `frame.0007.png`). Returns the path written.
pub fn write_frame(path_without_ext: &Path, image: &Image) -> Result<PathBuf, IoLayerError> {
    let png = fits_png16(image);
    let mut name = OsString::from(path_without_ext.as_os_str());
    name.push(if png { ".png" } else { ".exr" });
    let path = PathBuf::from(name);
    if png {
        write_png16(&path, image, 1.0)?;
    } else {
        write_exr(&path, image, ExrCompression::None)?;
    }
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::read_image;
    use proptest::prelude::*;

    #[test]
    fn integer_frames_go_to_png_others_to_exr() {
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path().join("frame.0007");
        let dn = Image::from_vec(2, 2, 1, vec![0.0, 1.0, 4095.0, 65535.0]).unwrap();
        let p = write_frame(&base, &dn).unwrap();
        assert_eq!(p, dir.path().join("frame.0007.png"));
        assert_eq!(read_image(&p).unwrap(), dn);

        for bad in [0.5, -1.0, 65536.0, f32::NAN, -0.0] {
            let im = Image::from_vec(2, 1, 1, vec![3.0, bad]).unwrap();
            assert!(!fits_png16(&im), "{bad}");
            let p = write_frame(&dir.path().join("f"), &im).unwrap();
            assert_eq!(p.extension().unwrap(), "exr");
            let back = read_image(&p).unwrap();
            assert_eq!(back.data()[1].to_bits(), bad.to_bits());
        }
        let two = Image::filled(2, 2, 2, 5.0).unwrap();
        let p = write_frame(&dir.path().join("two"), &two).unwrap();
        assert_eq!(p.extension().unwrap(), "exr");
        assert_eq!(read_image(&p).unwrap(), two);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        #[test]
        fn any_frame_round_trips_bit_exactly(
            w in 1usize..9, h in 1usize..9, c in prop::sample::select(vec![1usize, 2, 3]),
            ints in any::<bool>(), seed in any::<u64>()
        ) {
            let mut state = seed | 1;
            let data: Vec<f32> = (0..w * h * c).map(|_| {
                state ^= state << 13; state ^= state >> 7; state ^= state << 17;
                if ints { (state % 65536) as f32 } else { f32::from_bits(state as u32) }
            }).collect();
            let im = Image::from_vec(w, h, c, data).unwrap();
            let dir = tempfile::tempdir().unwrap();
            let p = write_frame(&dir.path().join("x"), &im).unwrap();
            let back = read_image(&p).unwrap();
            prop_assert_eq!(back.shape(), im.shape());
            for (a, b) in back.data().iter().zip(im.data()) {
                prop_assert_eq!(a.to_bits(), b.to_bits());
            }
        }
    }
}
