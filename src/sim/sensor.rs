//! The camera sensor: electrons, photon and read noise, gain, nonlinearity, offset, ADC.
//!
//! For a noise-free mean signal `S` (DN above the offset, at the capture's exposure) in one
//! sample:
//! 1. mean electrons `λ = S / gain`; photo-electrons `n ~ Poisson(λ)` (or `n = λ` noise-free);
//! 2. signal `D = gain·n`, then the optional nonlinearity `D' = D·(1 + k·D/full_scale)`;
//! 3. `DN = D' + gain·read_noise_e·z + offset`, `z ~ N(0, 1)` (0 noise-free);
//! 4. clamp to `[0, 2^bits − 1]` (saturation) and round to the nearest integer (unless
//!    `quantise` is off: then a noise-free camera reports the mean output).
//!
//! Noise of capture `k`, row `y` comes from its own stream `(seed, Sensor, k, y)`, so a frame does
//! not depend on what was captured before nor on the thread count.

use rayon::prelude::*;

use super::rng::{Rng, Stream};
use super::settings::SimCameraSettings;

/// Sensor constants, taken from [`SimCameraSettings`].
#[derive(Debug, Clone)]
pub struct Sensor {
    gain_dn_per_e: f64,
    read_noise_e: f64,
    offset_dn: f64,
    full_scale_dn: f64,
    nonlinearity_k: f64,
    noise_free: bool,
    quantise: bool,
}

impl Sensor {
    /// The sensor of a validated camera.
    pub fn new(cam: &SimCameraSettings) -> Self {
        Self {
            gain_dn_per_e: cam.gain_dn_per_e,
            read_noise_e: cam.read_noise_e,
            offset_dn: cam.black_offset_dn,
            full_scale_dn: cam.full_scale_dn(),
            nonlinearity_k: cam.nonlinearity_k,
            noise_free: cam.noise_free,
            quantise: cam.quantise,
        }
    }

    /// Turns mean signals (DN above offset, interleaved, rows of `row_len` samples) into a
    /// quantised frame, in place.
    pub fn expose(&self, samples: &mut [f32], row_len: usize, seed: u64, capture_index: u64) {
        if row_len == 0 {
            return;
        }
        samples
            .par_chunks_mut(row_len)
            .enumerate()
            .for_each(|(y, row)| {
                let mut rng = Rng::for_stream(seed, Stream::Sensor, capture_index, y as u64);
                for s in row.iter_mut() {
                    *s = self.sample(*s as f64, &mut rng) as f32;
                }
            });
    }

    fn sample(&self, mean_dn: f64, rng: &mut Rng) -> f64 {
        let g = self.gain_dn_per_e;
        let lambda = (mean_dn.max(0.0)) / g;
        let (electrons, z) = if self.noise_free {
            (lambda, 0.0)
        } else {
            let n = rng.poisson(lambda);
            let z = if self.read_noise_e > 0.0 {
                rng.normal()
            } else {
                0.0
            };
            (n, z)
        };
        let mut d = g * electrons;
        if self.nonlinearity_k != 0.0 {
            d *= 1.0 + self.nonlinearity_k * d / self.full_scale_dn;
        }
        let dn = d + g * self.read_noise_e * z + self.offset_dn;
        // Clamp to the integer range first, then round half up by truncation (cheaper than the
        // libm `round`; identical for the non-negative values left after clamping).
        let dn = dn.clamp(0.0, self.full_scale_dn);
        if !self.quantise {
            return dn;
        }
        (dn + 0.5) as u32 as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> SimCameraSettings {
        SimCameraSettings::default()
    }

    #[test]
    fn noise_free_quantises_and_saturates() {
        let c = SimCameraSettings {
            noise_free: true,
            ..cam()
        };
        let s = Sensor::new(&c);
        let mut v = vec![0.0f32, 0.4, 0.6, 100.25, 1e6, -5.0];
        s.expose(&mut v, 3, 1, 0);
        assert_eq!(v, vec![64.0, 64.0, 65.0, 164.0, 4095.0, 64.0]);
    }

    #[test]
    fn unquantised_noise_free_is_the_mean_output_clamped_to_the_adc_range() {
        let c = SimCameraSettings {
            noise_free: true,
            quantise: false,
            ..cam()
        };
        let s = Sensor::new(&c);
        let mut v = vec![0.0f32, 0.4, 0.6, 100.25, 1e6, -5.0];
        s.expose(&mut v, 3, 1, 0);
        assert_eq!(v, vec![64.0, 64.4, 64.6, 164.25, 4095.0, 64.0]);
    }

    #[test]
    fn nonlinearity_bends_the_response() {
        let c = SimCameraSettings {
            noise_free: true,
            nonlinearity_k: 0.1,
            black_offset_dn: 0.0,
            ..cam()
        };
        let s = Sensor::new(&c);
        let mut v = vec![2000.0f32];
        s.expose(&mut v, 1, 1, 0);
        let want = (2000.0 * (1.0 + 0.1 * 2000.0 / 4095.0) as f32).round();
        assert_eq!(v[0], want);
    }

    #[test]
    fn noise_statistics_match_the_model() {
        let c = cam();
        let s = Sensor::new(&c);
        let mean_dn = 2400.0f64;
        let n = 256 * 200;
        let mut v = vec![mean_dn as f32; n];
        s.expose(&mut v, 256, 5, 3);
        let m = v.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
        let var = v.iter().map(|&x| (x as f64 - m).powi(2)).sum::<f64>() / (n - 1) as f64;
        let g = c.gain_dn_per_e;
        let want_var = g * mean_dn + (g * c.read_noise_e).powi(2) + 1.0 / 12.0;
        assert!((m - (mean_dn + c.black_offset_dn)).abs() < 0.5, "mean {m}");
        assert!(
            (var / want_var - 1.0).abs() < 0.03,
            "var {var} want {want_var}"
        );
        // About 1 % photon noise at the white level.
        assert!((var.sqrt() / mean_dn - 0.01).abs() < 0.002);
        // Dark: offset + read noise only.
        let mut d = vec![0.0f32; n];
        s.expose(&mut d, 256, 5, 4);
        let md = d.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
        let vd = d.iter().map(|&x| (x as f64 - md).powi(2)).sum::<f64>() / (n - 1) as f64;
        assert!((md - 64.0).abs() < 0.05, "dark mean {md}");
        let want = (g * c.read_noise_e).powi(2) + 1.0 / 12.0;
        assert!((vd / want - 1.0).abs() < 0.05, "dark var {vd} want {want}");
    }

    #[test]
    fn same_stream_same_noise() {
        let s = Sensor::new(&cam());
        let mut a = vec![1000.0f32; 64 * 4];
        let mut b = a.clone();
        let mut c = a.clone();
        s.expose(&mut a, 64, 9, 2);
        s.expose(&mut b, 64, 9, 2);
        s.expose(&mut c, 64, 9, 3);
        assert_eq!(a, b);
        assert_ne!(a, c);
    }
}
