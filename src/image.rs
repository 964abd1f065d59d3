//! The in-memory image type shared by every layer.
//!
//! Pixels are `f32`, interleaved by channel, row-major, top row first. Camera frames hold linear
//! digital numbers (DN); separated images hold the same units with the black offset removed.
//! One type for all of them keeps the math layers free of format concerns: readers and writers in
//! `io` convert at the edges.

use thiserror::Error;

/// Shape mismatch or invalid dimensions when building an [`Image`].
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum ImageError {
    #[error("image of {width}x{height}x{channels} needs {expected} samples, got {got}")]
    WrongLength {
        width: usize,
        height: usize,
        channels: usize,
        expected: usize,
        got: usize,
    },
    #[error("image dimensions must be non-zero (got {width}x{height}x{channels})")]
    Empty {
        width: usize,
        height: usize,
        channels: usize,
    },
}

/// A linear floating-point image, interleaved channels (1 = Y, 3 = R,G,B).
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    width: usize,
    height: usize,
    channels: usize,
    data: Vec<f32>,
}

impl Image {
    /// An all-zero image.
    pub fn zeros(width: usize, height: usize, channels: usize) -> Result<Self, ImageError> {
        Self::filled(width, height, channels, 0.0)
    }

    /// An image with every sample set to `value`.
    pub fn filled(
        width: usize,
        height: usize,
        channels: usize,
        value: f32,
    ) -> Result<Self, ImageError> {
        if width == 0 || height == 0 || channels == 0 {
            return Err(ImageError::Empty {
                width,
                height,
                channels,
            });
        }
        Ok(Self {
            width,
            height,
            channels,
            data: vec![value; width * height * channels],
        })
    }

    /// Wraps interleaved samples; the length must be `width * height * channels`.
    pub fn from_vec(
        width: usize,
        height: usize,
        channels: usize,
        data: Vec<f32>,
    ) -> Result<Self, ImageError> {
        if width == 0 || height == 0 || channels == 0 {
            return Err(ImageError::Empty {
                width,
                height,
                channels,
            });
        }
        let expected = width * height * channels;
        if data.len() != expected {
            return Err(ImageError::WrongLength {
                width,
                height,
                channels,
                expected,
                got: data.len(),
            });
        }
        Ok(Self {
            width,
            height,
            channels,
            data,
        })
    }

    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn channels(&self) -> usize {
        self.channels
    }
    /// Number of pixels (`width * height`).
    pub fn pixel_count(&self) -> usize {
        self.width * self.height
    }
    /// `(width, height, channels)`.
    pub fn shape(&self) -> (usize, usize, usize) {
        (self.width, self.height, self.channels)
    }
    pub fn data(&self) -> &[f32] {
        &self.data
    }
    /// Channel `k`'s samples, row-major (empty if `k` is not a channel).
    pub fn channel_plane(&self, k: usize) -> Vec<f32> {
        if k >= self.channels {
            return Vec::new();
        }
        self.data
            .iter()
            .skip(k)
            .step_by(self.channels)
            .copied()
            .collect()
    }
    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }
    pub fn into_vec(self) -> Vec<f32> {
        self.data
    }

    /// Sample at `(x, y, c)`; `None` outside the image.
    pub fn get(&self, x: usize, y: usize, c: usize) -> Option<f32> {
        if x >= self.width || y >= self.height || c >= self.channels {
            return None;
        }
        self.data
            .get((y * self.width + x) * self.channels + c)
            .copied()
    }

    /// Sets the sample at `(x, y, c)`; out-of-range coordinates are ignored and reported as `false`.
    pub fn set(&mut self, x: usize, y: usize, c: usize, value: f32) -> bool {
        if x >= self.width || y >= self.height || c >= self.channels {
            return false;
        }
        let i = (y * self.width + x) * self.channels + c;
        match self.data.get_mut(i) {
            Some(s) => {
                *s = value;
                true
            }
            None => false,
        }
    }

    /// The channel names used on export: `["Y"]` or `["R", "G", "B"]` (others are numbered).
    pub fn channel_names(&self) -> Vec<String> {
        match self.channels {
            1 => vec!["Y".to_string()],
            3 => ["R", "G", "B"].iter().map(|s| s.to_string()).collect(),
            n => (0..n).map(|i| format!("C{i}")).collect(),
        }
    }
}

/// A per-pixel boolean map (true = the property holds), row-major, one entry per pixel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    width: usize,
    height: usize,
    data: Vec<bool>,
}

impl Mask {
    pub fn new(width: usize, height: usize, value: bool) -> Self {
        Self {
            width,
            height,
            data: vec![value; width * height],
        }
    }
    pub fn from_vec(width: usize, height: usize, data: Vec<bool>) -> Option<Self> {
        (data.len() == width * height).then_some(Self {
            width,
            height,
            data,
        })
    }
    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn data(&self) -> &[bool] {
        &self.data
    }
    pub fn data_mut(&mut self) -> &mut [bool] {
        &mut self.data
    }
    /// Number of pixels where the mask is true.
    pub fn count(&self) -> usize {
        self.data.iter().filter(|&&b| b).count()
    }
    /// As a single-channel image of 0.0 / 1.0, for export.
    pub fn to_image(&self) -> Image {
        Image {
            width: self.width.max(1),
            height: self.height.max(1),
            channels: 1,
            data: if self.data.is_empty() {
                vec![0.0]
            } else {
                self.data
                    .iter()
                    .map(|&b| if b { 1.0 } else { 0.0 })
                    .collect()
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn from_vec_checks_length() {
        assert!(Image::from_vec(2, 2, 3, vec![0.0; 12]).is_ok());
        assert!(matches!(
            Image::from_vec(2, 2, 3, vec![0.0; 11]),
            Err(ImageError::WrongLength {
                expected: 12,
                got: 11,
                ..
            })
        ));
        assert!(matches!(
            Image::zeros(0, 2, 1),
            Err(ImageError::Empty { .. })
        ));
    }

    #[test]
    fn get_set_round_trip_and_bounds() {
        let mut im = Image::zeros(3, 2, 3).unwrap();
        assert!(im.set(2, 1, 2, 5.0));
        assert_eq!(im.get(2, 1, 2), Some(5.0));
        assert_eq!(im.data()[(3 + 2) * 3 + 2], 5.0);
        assert!(!im.set(3, 0, 0, 1.0));
        assert_eq!(im.get(0, 2, 0), None);
    }
}
