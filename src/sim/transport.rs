//! Long-range light transport: linear convolution with the sum-of-Gaussians kernel by FFT.
//!
//! Planned once per rig: the padded grid `nx × ny` is the smallest 2·3·5-smooth size with at
//! least `R` zeros beyond the image on each axis, where `R` is the kernel's truncation radius.
//! A kernel tap at offset `d ∈ [−R, R]` then never wraps an image sample back onto the image
//! (`nx ≥ w + R` suffices), so the circular FFT product equals the linear convolution with zero
//! outside the projector frame. FFT plans and the kernel spectra are built once and reused by
//! every frame; per-frame buffers come from a pool.

use std::sync::{Arc, Mutex};

use rayon::prelude::*;
use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};

/// Rows handled by one parallel task in the transposes (keeps reads cache-friendly).
const BLOCK: usize = 16;

/// Largest padded axis we accept (memory guard: 8192² complex f32 is 512 MiB per buffer).
pub const MAX_FFT_AXIS: usize = 8192;

fn smooth_size_at_least(n: usize) -> usize {
    let mut m = n.max(1);
    loop {
        let mut r = m;
        for p in [2, 3, 5] {
            while r.is_multiple_of(p) {
                r /= p;
            }
        }
        if r == 1 {
            return m;
        }
        m += 1;
    }
}

/// Truncation radius in pixels of a kernel with these terms (σ in pixels): ⌈4σ_max⌉.
pub fn kernel_radius_px(terms_px: &[(f64, f64)]) -> usize {
    let smax = terms_px.iter().map(|t| t.1).fold(0.0f64, f64::max);
    (4.0 * smax).ceil().max(1.0) as usize
}

/// The sampled kernel on `[−r, r]²`, row-major `(2r+1)²`: each Gaussian term is the outer
/// product of a sampled 1D Gaussian normalised to sum 1, so the whole kernel sums to Σwᵢ = 1.
pub fn sampled_kernel(terms_px: &[(f64, f64)], r: usize) -> Vec<f64> {
    let n = 2 * r + 1;
    let mut k = vec![0.0f64; n * n];
    for &(weight, sigma_px) in terms_px {
        let g: Vec<f64> = (0..n)
            .map(|i| {
                let d = i as f64 - r as f64;
                if sigma_px > 0.0 {
                    (-d * d / (2.0 * sigma_px * sigma_px)).exp()
                } else if i == r {
                    1.0
                } else {
                    0.0
                }
            })
            .collect();
        let s: f64 = g.iter().sum();
        for (y, gy) in g.iter().enumerate() {
            for (x, gx) in g.iter().enumerate() {
                k[y * n + x] += weight * gy * gx / (s * s);
            }
        }
    }
    k
}

/// The padded FFT size for `w`×`h` images and a kernel radius of `r` px, or that size as the
/// error when an axis exceeds [`MAX_FFT_AXIS`]. Check this before sampling a kernel: a radius
/// that is too large would also make the sampled kernel itself huge.
pub fn padded_size_for(w: usize, h: usize, r: usize) -> Result<(usize, usize), (usize, usize)> {
    let nx = smooth_size_at_least(w + r);
    let ny = smooth_size_at_least(h + r);
    if nx > MAX_FFT_AXIS || ny > MAX_FFT_AXIS {
        return Err((nx, ny));
    }
    Ok((nx, ny))
}

/// A kernel sampled on the pixel grid: `(2·radius_px + 1)²` taps, row-major, centred.
#[derive(Debug, Clone, PartialEq)]
pub struct SampledKernel {
    /// Half-size in pixels.
    pub radius_px: usize,
    /// The taps (they should sum to 1 for a normalised transport).
    pub taps: Vec<f64>,
}

/// Per-frame complex buffers.
struct Workspace {
    /// `ny` rows of `nx` (image rows, then their row spectra).
    rows: Vec<Complex<f32>>,
    /// `nx` rows of `ny` (transposed).
    cols: Vec<Complex<f32>>,
}

/// FFT convolution engine for a fixed image size and a fixed set of kernels.
pub struct Transport {
    w: usize,
    h: usize,
    nx: usize,
    ny: usize,
    row_fwd: Arc<dyn Fft<f32>>,
    row_inv: Arc<dyn Fft<f32>>,
    col_fwd: Arc<dyn Fft<f32>>,
    col_inv: Arc<dyn Fft<f32>>,
    /// Per kernel: real spectrum in transposed layout `[kx·ny + ky]`, pre-divided by `nx·ny`.
    spectra: Vec<Vec<f32>>,
    pool: Mutex<Vec<Workspace>>,
}

impl std::fmt::Debug for Transport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Transport")
            .field("image", &(self.w, self.h))
            .field("padded", &(self.nx, self.ny))
            .field("kernels", &self.spectra.len())
            .finish()
    }
}

impl Transport {
    /// Plans the FFTs for `w`×`h` images and computes each kernel's spectrum. `kernels_px[i]`
    /// lists `(weight, sigma_px)` terms. Returns the padded size it would need as the error when
    /// that exceeds [`MAX_FFT_AXIS`].
    pub fn new(w: usize, h: usize, kernels_px: &[Vec<(f64, f64)>]) -> Result<Self, (usize, usize)> {
        let r = kernels_px
            .iter()
            .map(|k| kernel_radius_px(k))
            .max()
            .unwrap_or(1);
        padded_size_for(w, h, r)?;
        let sampled: Vec<SampledKernel> = kernels_px
            .iter()
            .map(|k| {
                let r = kernel_radius_px(k);
                SampledKernel {
                    radius_px: r,
                    taps: sampled_kernel(k, r),
                }
            })
            .collect();
        Self::from_sampled(w, h, &sampled)
    }

    /// Like [`Transport::new`] for kernels already sampled on the pixel grid (the two-layer
    /// skin's radial profiles). The padding follows the largest radius.
    pub fn from_sampled(
        w: usize,
        h: usize,
        kernels: &[SampledKernel],
    ) -> Result<Self, (usize, usize)> {
        let r = kernels
            .iter()
            .map(|k| k.radius_px)
            .max()
            .unwrap_or(1)
            .max(1);
        let (nx, ny) = padded_size_for(w, h, r)?;
        let mut planner = FftPlanner::<f32>::new();
        let row_fwd = planner.plan_fft_forward(nx);
        let row_inv = planner.plan_fft_inverse(nx);
        let col_fwd = planner.plan_fft_forward(ny);
        let col_inv = planner.plan_fft_inverse(ny);
        let mut me = Self {
            w,
            h,
            nx,
            ny,
            row_fwd,
            row_inv,
            col_fwd,
            col_inv,
            spectra: Vec::new(),
            pool: Mutex::new(Vec::new()),
        };
        me.spectra = kernels
            .iter()
            .map(|k| me.kernel_spectrum(&k.taps, k.radius_px))
            .collect();
        Ok(me)
    }

    /// Padded FFT size `(nx, ny)`.
    pub fn padded_size(&self) -> (usize, usize) {
        (self.nx, self.ny)
    }

    fn kernel_spectrum(&self, k: &[f64], r: usize) -> Vec<f32> {
        let (nx, ny) = (self.nx, self.ny);
        let n = 2 * r + 1;
        if k.len() != n * n {
            // A malformed kernel transports nothing rather than reading out of bounds.
            return vec![0.0; nx * ny];
        }
        // Spectrum in f64 (one-off), centred kernel placed at wrapped offsets.
        let mut planner = FftPlanner::<f64>::new();
        let fx = planner.plan_fft_forward(nx);
        let fy = planner.plan_fft_forward(ny);
        let mut grid = vec![Complex::new(0.0f64, 0.0); nx * ny];
        for j in 0..n {
            for i in 0..n {
                let dx = (i as isize - r as isize).rem_euclid(nx as isize) as usize;
                let dy = (j as isize - r as isize).rem_euclid(ny as isize) as usize;
                grid[dy * nx + dx].re += k[j * n + i];
            }
        }
        for row in grid.chunks_mut(nx) {
            fx.process(row);
        }
        let mut t = vec![Complex::new(0.0f64, 0.0); nx * ny];
        for y in 0..ny {
            for x in 0..nx {
                t[x * ny + y] = grid[y * nx + x];
            }
        }
        for col in t.chunks_mut(ny) {
            fy.process(col);
        }
        // The kernel is real and even, so its spectrum is real; fold in the 1/(nx·ny) of the
        // unnormalised inverse FFT.
        let norm = 1.0 / (nx * ny) as f64;
        t.iter().map(|c| (c.re * norm) as f32).collect()
    }

    fn take_workspace(&self) -> Workspace {
        let reused = self.pool.lock().ok().and_then(|mut p| p.pop());
        reused.unwrap_or_else(|| Workspace {
            rows: vec![Complex::new(0.0, 0.0); self.nx * self.ny],
            cols: vec![Complex::new(0.0, 0.0); self.nx * self.ny],
        })
    }

    fn give_workspace(&self, ws: Workspace) {
        if let Ok(mut p) = self.pool.lock() {
            p.push(ws);
        }
    }

    /// `out = K_kernel ∗ input` (linear convolution, zero outside the image), both `w·h`
    /// row-major. Wrong lengths or an unknown kernel leave `out` zeroed.
    pub fn convolve(&self, kernel: usize, input: &[f32], out: &mut [f32]) {
        let (w, h, nx, ny) = (self.w, self.h, self.nx, self.ny);
        out.iter_mut().for_each(|v| *v = 0.0);
        let Some(spec) = self.spectra.get(kernel) else {
            return;
        };
        if input.len() != w * h || out.len() != w * h {
            return;
        }
        let mut ws = self.take_workspace();
        let zero = Complex::new(0.0f32, 0.0);

        // 1. Image rows into the first h padded rows, forward row FFTs. Rows h..ny stay zero (the
        //    inverse pass below only ever writes rows < h).
        ws.rows[..h * nx]
            .par_chunks_mut(nx * BLOCK)
            .zip(input.par_chunks(w * BLOCK))
            .for_each_init(
                || vec![zero; self.row_fwd.get_inplace_scratch_len()],
                |scratch, (rows, src)| {
                    for (row, s) in rows.chunks_mut(nx).zip(src.chunks(w)) {
                        for (d, &v) in row.iter_mut().zip(s) {
                            *d = Complex::new(v, 0.0);
                        }
                        row[w..].iter_mut().for_each(|d| *d = zero);
                    }
                    self.row_fwd.process_with_scratch(rows, scratch);
                },
            );

        // 2. Transpose (rows ≥ h are zero), column FFT, multiply by the kernel, inverse column FFT.
        {
            let rows = &ws.rows;
            ws.cols
                .par_chunks_mut(ny * BLOCK)
                .enumerate()
                .for_each_init(
                    || {
                        vec![
                            zero;
                            self.col_fwd
                                .get_inplace_scratch_len()
                                .max(self.col_inv.get_inplace_scratch_len())
                        ]
                    },
                    |scratch, (bi, cols)| {
                        let x0 = bi * BLOCK;
                        let nb = cols.len() / ny;
                        for y in 0..h {
                            let src = &rows[y * nx + x0..y * nx + x0 + nb];
                            for (j, &v) in src.iter().enumerate() {
                                cols[j * ny + y] = v;
                            }
                        }
                        for j in 0..nb {
                            cols[j * ny + h..(j + 1) * ny]
                                .iter_mut()
                                .for_each(|d| *d = zero);
                        }
                        self.col_fwd.process_with_scratch(cols, scratch);
                        let sp = &spec[x0 * ny..(x0 + nb) * ny];
                        for (c, &k) in cols.iter_mut().zip(sp) {
                            *c *= k;
                        }
                        self.col_inv.process_with_scratch(cols, scratch);
                    },
                );
        }

        // 3. Transpose back the first h rows, inverse row FFTs, keep the first w samples.
        {
            let cols = &ws.cols;
            ws.rows[..h * nx]
                .par_chunks_mut(nx * BLOCK)
                .zip(out.par_chunks_mut(w * BLOCK))
                .enumerate()
                .for_each_init(
                    || vec![zero; self.row_inv.get_inplace_scratch_len()],
                    |scratch, (bi, (rows, dst))| {
                        let y0 = bi * BLOCK;
                        let nb = rows.len() / nx;
                        for x in 0..nx {
                            let src = &cols[x * ny + y0..x * ny + y0 + nb];
                            for (j, &v) in src.iter().enumerate() {
                                rows[j * nx + x] = v;
                            }
                        }
                        self.row_inv.process_with_scratch(rows, scratch);
                        for (row, d) in rows.chunks(nx).zip(dst.chunks_mut(w)) {
                            for (o, c) in d.iter_mut().zip(row) {
                                *o = c.re;
                            }
                        }
                    },
                );
        }
        self.give_workspace(ws);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute-force linear convolution with zero outside the image.
    fn direct_conv(input: &[f32], w: usize, h: usize, k: &[f64], r: usize) -> Vec<f64> {
        let n = 2 * r + 1;
        let mut out = vec![0.0f64; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0.0;
                for j in 0..n {
                    for i in 0..n {
                        let sx = x as isize - (i as isize - r as isize);
                        let sy = y as isize - (j as isize - r as isize);
                        if sx >= 0 && sy >= 0 && (sx as usize) < w && (sy as usize) < h {
                            acc += k[j * n + i] * input[sy as usize * w + sx as usize] as f64;
                        }
                    }
                }
                out[y * w + x] = acc;
            }
        }
        out
    }

    #[test]
    fn smooth_sizes() {
        assert_eq!(smooth_size_at_least(800), 800);
        assert_eq!(smooth_size_at_least(641), 648);
        assert_eq!(smooth_size_at_least(7), 8);
        assert_eq!(smooth_size_at_least(1), 1);
    }

    #[test]
    fn sampled_kernel_sums_to_one() {
        let terms = [(0.6, 1.5), (0.4, 3.0)];
        let r = kernel_radius_px(&terms);
        assert_eq!(r, 12);
        let s: f64 = sampled_kernel(&terms, r).iter().sum();
        assert!((s - 1.0).abs() < 1e-12);
    }

    #[test]
    fn fft_matches_direct_convolution() {
        let (w, h) = (37, 23);
        let terms = vec![(0.7, 1.2), (0.3, 2.5)];
        let tr = Transport::new(w, h, std::slice::from_ref(&terms)).unwrap();
        let (nx, ny) = tr.padded_size();
        assert!(nx >= w + 10 && ny >= h + 10);
        // A deterministic irregular image with bright features at the borders.
        let input: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                ((x * 7 + y * 13) % 11) as f32 / 11.0 + if x == 0 || y == h - 1 { 2.0 } else { 0.0 }
            })
            .collect();
        let mut out = vec![0.0f32; w * h];
        tr.convolve(0, &input, &mut out);
        let r = kernel_radius_px(&terms);
        let want = direct_conv(&input, w, h, &sampled_kernel(&terms, r), r);
        let max_err = out
            .iter()
            .zip(&want)
            .map(|(a, b)| (*a as f64 - b).abs())
            .fold(0.0, f64::max);
        assert!(max_err < 2e-5, "max |fft − direct| = {max_err}");
        // Buffers come back from the pool: a second call gives the same answer.
        let mut again = vec![0.0f32; w * h];
        tr.convolve(0, &input, &mut again);
        assert_eq!(out, again);
    }

    #[test]
    fn no_wrap_around_at_the_borders() {
        let (w, h) = (64, 40);
        // Wide kernel relative to the image: wrap-around would be large if padding were short.
        let terms = vec![(1.0, 6.0)];
        let tr = Transport::new(w, h, &[terms]).unwrap();
        let mut input = vec![0.0f32; w * h];
        input[20 * w] = 1.0; // left edge, middle row
        let mut out = vec![0.0f32; w * h];
        tr.convolve(0, &input, &mut out);
        // The right half receives (almost) nothing: the kernel reaches 24 px.
        let right: f32 = (0..h).map(|y| out[y * w + w - 1]).sum();
        assert!(
            right.abs() < 1e-6,
            "light wrapped to the right border: {right}"
        );
        let right_half: f32 = (0..h)
            .flat_map(|y| (w / 2..w).map(move |x| (y, x)))
            .map(|(y, x)| out[y * w + x])
            .sum();
        assert!(right_half.abs() < 1e-5);
        // Half the impulse's light falls outside the image (x < 0), the rest stays.
        let total: f32 = out.iter().sum();
        let k = sampled_kernel(&[(1.0, 6.0)], 24);
        let kept: f64 = (0..49)
            .flat_map(|j| (24..49).map(move |i| (j, i)))
            .filter(|&(j, _)| (20 + j as isize - 24) >= 0 && (20 + j as isize - 24) < h as isize)
            .map(|(j, i)| k[j * 49 + i])
            .sum();
        assert!(
            (total as f64 - kept).abs() < 1e-5,
            "kept {total}, want {kept}"
        );
        assert!(kept > 0.5 && kept < 0.6);
    }

    #[test]
    fn interior_impulse_conserves_energy_and_unknown_kernel_gives_zero() {
        let (w, h) = (60, 50);
        let tr = Transport::new(w, h, &[vec![(0.5, 1.0), (0.5, 3.0)]]).unwrap();
        let mut input = vec![0.0f32; w * h];
        input[25 * w + 30] = 2.0;
        let mut out = vec![0.0f32; w * h];
        tr.convolve(0, &input, &mut out);
        let total: f32 = out.iter().sum();
        assert!((total - 2.0).abs() < 1e-4, "energy {total}");
        tr.convolve(1, &input, &mut out);
        assert!(out.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn too_large_padding_is_reported() {
        let err = Transport::new(8000, 100, &[vec![(1.0, 100.0)]]).unwrap_err();
        assert!(err.0 > MAX_FFT_AXIS);
    }
}
