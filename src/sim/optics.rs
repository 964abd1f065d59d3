//! Lens blur, the projector→camera homography and the camera's pixel-footprint integration.

use rayon::prelude::*;

/// A sampled, normalised 1D Gaussian of standard deviation `sigma_px`, truncated at
/// `ceil(4σ)` (a single tap for σ = 0).
pub fn gaussian_kernel_1d(sigma_px: f64) -> Vec<f32> {
    if sigma_px <= 0.0 {
        return vec![1.0];
    }
    let radius = (4.0 * sigma_px).ceil().max(1.0) as i64;
    let taps: Vec<f64> = (-radius..=radius)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma_px * sigma_px)).exp())
        .collect();
    let sum: f64 = taps.iter().sum();
    taps.iter().map(|t| (t / sum) as f32).collect()
}

/// How a separable blur treats samples beyond the plane's edge.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Edge {
    /// Nothing is there (the projector emits no light outside its frame).
    Zero,
    /// The edge value continues (the scene goes on beyond the sensor's edge).
    Clamp,
}

/// Separable convolution of a `w`×`h` plane by `kernel` along both axes, in place.
pub fn blur_plane(plane: &mut [f32], w: usize, h: usize, kernel: &[f32], edge: Edge) {
    if kernel.len() <= 1 || plane.len() != w * h || w == 0 {
        return;
    }
    let r = (kernel.len() / 2) as isize;
    let mut tmp = vec![0.0f32; w * h];
    let fetch = |src: &[f32], i: isize, n: isize| -> Option<usize> {
        if (0..n).contains(&i) {
            Some(i as usize)
        } else {
            match edge {
                Edge::Zero => None,
                Edge::Clamp => Some(i.clamp(0, n - 1) as usize),
            }
        }
        .filter(|&j| j < src.len())
    };
    // Horizontal pass: plane → tmp. Interior pixels take the bounds-free path.
    let n = kernel.len();
    tmp.par_chunks_mut(w)
        .zip(plane.par_chunks(w))
        .for_each(|(out, row)| {
            for (x, o) in out.iter_mut().enumerate() {
                let lo = x as isize - r;
                if lo >= 0 && (lo as usize) + n <= w {
                    let src = &row[lo as usize..lo as usize + n];
                    *o = src.iter().zip(kernel).map(|(s, k)| s * k).sum();
                    continue;
                }
                let mut acc = 0.0f32;
                for (k, kv) in kernel.iter().enumerate() {
                    if let Some(j) = fetch(row, lo + k as isize, w as isize) {
                        acc += kv * row[j];
                    }
                }
                *o = acc;
            }
        });
    // Vertical pass: tmp → plane, one output row at a time so rows stay contiguous.
    let tmp = &tmp;
    plane.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
        out.iter_mut().for_each(|v| *v = 0.0);
        for (k, kv) in kernel.iter().enumerate() {
            let yi = y as isize + k as isize - r;
            let Some(yy) = fetch(tmp, yi, h as isize) else {
                continue;
            };
            let src = &tmp[yy * w..(yy + 1) * w];
            for (o, s) in out.iter_mut().zip(src) {
                *o += kv * s;
            }
        }
    });
}

/// A plane homography acting on continuous pixel coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Homography {
    m: [[f64; 3]; 3],
}

impl Homography {
    /// Wraps a row-major 3×3 matrix.
    pub fn new(m: [[f64; 3]; 3]) -> Self {
        Self { m }
    }

    /// The matrix.
    pub fn matrix(&self) -> [[f64; 3]; 3] {
        self.m
    }

    /// Maps `(x, y)`; `None` where the point goes to or behind infinity (w ≤ 0) or is not finite.
    pub fn apply(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        let m = &self.m;
        let w = m[2][0] * x + m[2][1] * y + m[2][2];
        if w.is_nan() || w <= 0.0 {
            return None;
        }
        let u = (m[0][0] * x + m[0][1] * y + m[0][2]) / w;
        let v = (m[1][0] * x + m[1][1] * y + m[1][2]) / w;
        (u.is_finite() && v.is_finite()).then_some((u, v))
    }

    /// The inverse, normalised so that `m[2][2] = 1` when possible (sign kept so that w > 0 maps to
    /// w > 0); `None` if singular.
    pub fn inverse(&self) -> Option<Self> {
        let m = &self.m;
        let c00 = m[1][1] * m[2][2] - m[1][2] * m[2][1];
        let c01 = m[0][2] * m[2][1] - m[0][1] * m[2][2];
        let c02 = m[0][1] * m[1][2] - m[0][2] * m[1][1];
        let c10 = m[1][2] * m[2][0] - m[1][0] * m[2][2];
        let c11 = m[0][0] * m[2][2] - m[0][2] * m[2][0];
        let c12 = m[0][2] * m[1][0] - m[0][0] * m[1][2];
        let c20 = m[1][0] * m[2][1] - m[1][1] * m[2][0];
        let c21 = m[0][1] * m[2][0] - m[0][0] * m[2][1];
        let c22 = m[0][0] * m[1][1] - m[0][1] * m[1][0];
        let det = m[0][0] * c00 + m[0][1] * c10 + m[0][2] * c20;
        if det == 0.0 || !det.is_finite() {
            return None;
        }
        let inv = [[c00, c01, c02], [c10, c11, c12], [c20, c21, c22]].map(|r| r.map(|v| v / det));
        // The inverse is only defined up to scale; choose the scale that keeps w positive for the
        // points the forward map sends to w > 0 (a positive multiple of the true inverse).
        let s = if inv[2][2].abs() > 1e-300 {
            1.0 / inv[2][2].abs()
        } else {
            1.0
        };
        Some(Self::new(inv.map(|r| r.map(|v| v * s))))
    }

    /// Local area scale |det J| (output px² per input px²) at `(x, y)`.
    pub fn area_scale_at(&self, x: f64, y: f64) -> Option<f64> {
        let h = 1e-3;
        let (x0, y0) = self.apply(x - h, y)?;
        let (x1, y1) = self.apply(x + h, y)?;
        let (x2, y2) = self.apply(x, y - h)?;
        let (x3, y3) = self.apply(x, y + h)?;
        let (ax, ay) = ((x1 - x0) / (2.0 * h), (y1 - y0) / (2.0 * h));
        let (bx, by) = ((x3 - x2) / (2.0 * h), (y3 - y2) / (2.0 * h));
        Some((ax * by - ay * bx).abs())
    }
}

/// Border of zeros around subject planes, so every bilinear tap is inside the buffer.
pub const PAD: usize = 2;

/// Precomputed bilinear taps for integrating a subject plane over each camera pixel.
///
/// Each camera pixel has `s²` sample points on a regular sub-grid; each point maps through
/// `projector_from_camera` to the subject grid (samples at projector pixel centres) and is
/// interpolated bilinearly from a plane padded by [`PAD`] zeros, so light from outside the
/// projector frame is zero. The camera value is the mean of the samples: the mean radiance over
/// the pixel footprint.
#[derive(Debug, Clone)]
pub struct Warp {
    cam_w: usize,
    cam_h: usize,
    samples_per_px: usize,
    padded_w: usize,
    padded_h: usize,
    idx: Vec<u32>,
    fx: Vec<f32>,
    fy: Vec<f32>,
}

impl Warp {
    /// Builds the taps for a `cam_w`×`cam_h` camera looking at a `proj_w`×`proj_h` subject grid.
    pub fn new(
        projector_from_camera: &Homography,
        cam_w: usize,
        cam_h: usize,
        proj_w: usize,
        proj_h: usize,
        supersample: usize,
    ) -> Self {
        let s = supersample.max(1);
        let padded_w = proj_w + 2 * PAD;
        let padded_h = proj_h + 2 * PAD;
        let n = cam_w * cam_h * s * s;
        let mut idx = vec![0u32; n];
        let mut fx = vec![0f32; n];
        let mut fy = vec![0f32; n];
        let per_row = cam_w * s * s;
        let max_x = (padded_w - 1) as f64 - 1e-4;
        let max_y = (padded_h - 1) as f64 - 1e-4;
        idx.par_chunks_mut(per_row)
            .zip(fx.par_chunks_mut(per_row))
            .zip(fy.par_chunks_mut(per_row))
            .enumerate()
            .for_each(|(cy, ((irow, fxrow), fyrow))| {
                let mut k = 0;
                for cx in 0..cam_w {
                    for b in 0..s {
                        for a in 0..s {
                            let px = cx as f64 + (a as f64 + 0.5) / s as f64;
                            let py = cy as f64 + (b as f64 + 0.5) / s as f64;
                            // Behind the camera: point at the zero border.
                            let (gx, gy) = match projector_from_camera.apply(px, py) {
                                Some((u, v)) => (
                                    (u - 0.5 + PAD as f64).clamp(0.0, max_x),
                                    (v - 0.5 + PAD as f64).clamp(0.0, max_y),
                                ),
                                None => (0.0, 0.0),
                            };
                            let x0 = gx.floor();
                            let y0 = gy.floor();
                            irow[k] = (y0 as usize * padded_w + x0 as usize) as u32;
                            fxrow[k] = (gx - x0) as f32;
                            fyrow[k] = (gy - y0) as f32;
                            k += 1;
                        }
                    }
                }
            });
        Self {
            cam_w,
            cam_h,
            samples_per_px: s * s,
            padded_w,
            padded_h,
            idx,
            fx,
            fy,
        }
    }

    /// Length a padded subject plane must have.
    pub fn padded_len(&self) -> usize {
        self.padded_w * self.padded_h
    }

    /// Width of a padded subject plane.
    pub fn padded_width(&self) -> usize {
        self.padded_w
    }

    /// Integrates each padded subject plane over every camera pixel; `out[p]` is a
    /// `cam_w·cam_h` plane. Planes of the wrong length give zeros.
    pub fn apply(&self, planes: &[&[f32]], out: &mut [Vec<f32>]) {
        let npx = self.cam_w * self.cam_h;
        for o in out.iter_mut() {
            o.clear();
            o.resize(npx, 0.0);
        }
        if planes.iter().any(|p| p.len() != self.padded_len()) || planes.len() != out.len() {
            return;
        }
        let pw = self.padded_w;
        let spp = self.samples_per_px;
        let inv = 1.0 / spp as f32;
        let nplanes = planes.len();
        // Interleave outputs per row so one tap computation serves every plane.
        let mut inter = vec![0.0f32; npx * nplanes];
        inter
            .par_chunks_mut(self.cam_w * nplanes)
            .enumerate()
            .for_each(|(cy, orow)| {
                let base = cy * self.cam_w * spp;
                for cx in 0..self.cam_w {
                    let mut acc = [0.0f32; 3];
                    for j in 0..spp {
                        let t = base + cx * spp + j;
                        let (Some(&i), Some(&fx), Some(&fy)) =
                            (self.idx.get(t), self.fx.get(t), self.fy.get(t))
                        else {
                            continue;
                        };
                        let i = i as usize;
                        let w00 = (1.0 - fx) * (1.0 - fy);
                        let w10 = fx * (1.0 - fy);
                        let w01 = (1.0 - fx) * fy;
                        let w11 = fx * fy;
                        for (p, plane) in planes.iter().enumerate().take(3) {
                            if let (Some(a), Some(b)) =
                                (plane.get(i..i + 2), plane.get(i + pw..i + pw + 2))
                            {
                                acc[p] += w00 * a[0] + w10 * a[1] + w01 * b[0] + w11 * b[1];
                            }
                        }
                    }
                    for (p, a) in acc.iter().enumerate().take(nplanes) {
                        orow[cx * nplanes + p] = a * inv;
                    }
                }
            });
        for (p, o) in out.iter_mut().enumerate() {
            for (k, v) in o.iter_mut().enumerate() {
                *v = inter[k * nplanes + p];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaussian_kernel_is_normalised_and_symmetric() {
        let k = gaussian_kernel_1d(1.3);
        assert_eq!(k.len(), 2 * 6 + 1);
        let s: f32 = k.iter().sum();
        assert!((s - 1.0).abs() < 1e-6);
        for i in 0..k.len() {
            assert_eq!(k[i], k[k.len() - 1 - i]);
        }
        // Variance of the sampled kernel ≈ σ².
        let var: f64 = k
            .iter()
            .enumerate()
            .map(|(i, &v)| v as f64 * ((i as f64 - 6.0).powi(2)))
            .sum();
        assert!((var - 1.69).abs() < 0.01, "variance {var}");
        assert_eq!(gaussian_kernel_1d(0.0), vec![1.0]);
    }

    #[test]
    fn blur_zero_edge_loses_light_clamp_keeps_it() {
        let (w, h) = (20, 10);
        let k = gaussian_kernel_1d(1.0);
        let mut a = vec![1.0f32; w * h];
        blur_plane(&mut a, w, h, &k, Edge::Clamp);
        assert!(a.iter().all(|v| (v - 1.0).abs() < 1e-5));
        let mut b = vec![1.0f32; w * h];
        blur_plane(&mut b, w, h, &k, Edge::Zero);
        assert!((b[5 * w + 10] - 1.0).abs() < 1e-5, "interior stays 1");
        // At a corner only the kernel's in-frame quadrant (plus half the axes) remains.
        let half: f32 = k[k.len() / 2..].iter().sum();
        assert!(
            (b[0] - half * half).abs() < 1e-5,
            "corner {} vs {}",
            b[0],
            half * half
        );
        assert!(b[0] < 0.5);
        // An impulse in the interior keeps its energy and spreads symmetrically.
        let mut c = vec![0.0f32; w * h];
        c[5 * w + 10] = 1.0;
        blur_plane(&mut c, w, h, &k, Edge::Zero);
        let total: f32 = c.iter().sum();
        assert!((total - 1.0).abs() < 1e-5);
        assert!((c[5 * w + 9] - c[5 * w + 11]).abs() < 1e-7);
        assert!((c[4 * w + 10] - c[6 * w + 10]).abs() < 1e-7);
    }

    #[test]
    fn homography_round_trip() {
        let h = Homography::new(crate::sim::settings::default_homography(
            (320.0, 240.0),
            (256.3, 191.8),
            1.1,
            3.0,
            [2e-5, -1.5e-5],
        ));
        let inv = h.inverse().unwrap();
        for &(x, y) in &[(0.0, 0.0), (639.5, 479.5), (100.25, 400.75), (320.0, 240.0)] {
            let (u, v) = h.apply(x, y).unwrap();
            let (x2, y2) = inv.apply(u, v).unwrap();
            assert!(
                (x2 - x).abs() < 1e-9 && (y2 - y).abs() < 1e-9,
                "({x},{y})→({x2},{y2})"
            );
        }
        let (u, v) = h.apply(320.0, 240.0).unwrap();
        assert!((u - 256.3).abs() < 1e-9 && (v - 191.8).abs() < 1e-9);
        let a = h.area_scale_at(320.0, 240.0).unwrap();
        assert!((a - 1.21).abs() < 1e-6, "area scale {a}");
        assert!(
            Homography::new([[1.0, 2.0, 0.0], [2.0, 4.0, 0.0], [0.0, 0.0, 1.0]])
                .inverse()
                .is_none()
        );
        // Behind the camera.
        assert!(
            Homography::new([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
                .apply(1.0, 1.0)
                .is_none()
        );
    }

    #[test]
    fn warp_identity_reproduces_plane_and_integrates_linear_ramps() {
        let (w, h) = (12, 9);
        let mut plane = vec![0.0f32; (w + 2 * PAD) * (h + 2 * PAD)];
        let pw = w + 2 * PAD;
        for y in 0..h {
            for x in 0..w {
                plane[(y + PAD) * pw + x + PAD] = (3 * x + 7 * y) as f32;
            }
        }
        let id = Homography::new([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
        let warp = Warp::new(&id, w, h, w, h, 1);
        let mut out = vec![Vec::new()];
        warp.apply(&[&plane], &mut out);
        for y in 0..h {
            for x in 0..w {
                assert!((out[0][y * w + x] - (3 * x + 7 * y) as f32).abs() < 1e-4);
            }
        }
        // A half-pixel shift on a linear ramp gives the ramp at the shifted point (interior).
        let shift = Homography::new([[1.0, 0.0, -0.5], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
        let warp = Warp::new(&shift.inverse().unwrap(), w, h, w, h, 2);
        warp.apply(&[&plane], &mut out);
        // camera x ↔ projector x + 0.5
        for y in 1..h - 1 {
            for x in 1..w - 2 {
                let want = 3.0 * (x as f32 + 0.5) + 7.0 * y as f32;
                assert!((out[0][y * w + x] - want).abs() < 1e-3, "({x},{y})");
            }
        }
    }
}
