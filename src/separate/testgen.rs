//! Synthetic frames for the separation tests: per-pixel Ld and Lg, binary patterns (shifted
//! checkerboards or stripes) with lit fraction α, black level b, optional Gaussian noise and
//! optional blur (which makes partially lit samples), and a camera dark offset.
//!
//! A sample whose camera pixel is lit by a fraction p of the pattern is
//! `p·L+ + (1−p)·L−` with L± from Nayar's model in notes/separation.md; the white frame is
//! `Ld + Lg`, the black frame `b·(Ld + Lg)`.

use crate::image::Image;

use super::solve::TwoByTwo;

/// splitmix64: tiny, deterministic, good enough for test data.
pub(crate) struct SynthRng(u64);

impl SynthRng {
    pub(crate) fn new(seed: u64) -> Self {
        Self(seed)
    }
    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub(crate) fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    pub(crate) fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }
    /// Standard normal (Box–Muller).
    pub(crate) fn gaussian(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// Ground truth per pixel-channel, in DN.
pub(crate) struct Scene {
    pub(crate) width: usize,
    pub(crate) height: usize,
    pub(crate) channels: usize,
    pub(crate) ld: Vec<f64>,
    pub(crate) lg: Vec<f64>,
}

impl Scene {
    pub(crate) fn random(
        width: usize,
        height: usize,
        channels: usize,
        ld: (f64, f64),
        lg: (f64, f64),
        rng: &mut SynthRng,
    ) -> Self {
        let n = width * height * channels;
        let ld: Vec<f64> = (0..n).map(|_| rng.range(ld.0, ld.1)).collect();
        let lg: Vec<f64> = (0..n).map(|_| rng.range(lg.0, lg.1)).collect();
        Self {
            width,
            height,
            channels,
            ld,
            lg,
        }
    }

    fn pixels(&self) -> usize {
        self.width * self.height
    }
}

/// Measure of `[u0, u1]` that falls in the even squares (`[0, s)`, `[2s, 3s)`, …).
fn even_measure(u0: f64, u1: f64, s: f64) -> f64 {
    let f = |u: f64| {
        let k = (u / (2.0 * s)).floor();
        let r = u - 2.0 * s * k;
        k * s + r.min(s)
    };
    f(u1) - f(u0)
}

/// Lit fraction per pixel of each pattern frame.
pub(crate) type Coverage = Vec<Vec<f64>>;

/// `shifts`×`shifts` shifted checkerboards of square side `square_px` (projector px = camera
/// px), shift step `2·square_px/shifts`, a box blur of half-width `blur_px`. α = ½.
pub(crate) fn checkerboards(
    width: usize,
    height: usize,
    square_px: f64,
    shifts: usize,
    blur_px: f64,
) -> Coverage {
    let step = 2.0 * square_px / shifts as f64;
    let mut out = Vec::new();
    for j in 0..shifts {
        for i in 0..shifts {
            let (sx, sy) = (i as f64 * step, j as f64 * step);
            let mut cov = Vec::with_capacity(width * height);
            for y in 0..height {
                let (v0, v1) = (y as f64 + sy - blur_px, y as f64 + 1.0 + sy + blur_px);
                let ay = even_measure(v0, v1, square_px) / (v1 - v0);
                for x in 0..width {
                    let (u0, u1) = (x as f64 + sx - blur_px, x as f64 + 1.0 + sx + blur_px);
                    let ax = even_measure(u0, u1, square_px) / (u1 - u0);
                    cov.push(ax * ay + (1.0 - ax) * (1.0 - ay));
                }
            }
            out.push(cov);
        }
    }
    out
}

/// Checkerboards of side `square_px` on the grid `offsets_x` × `offsets_y` (x inner), in the
/// `pattern` convention (lit where `⌊(x − oₓ)/s⌋ + ⌊(y − o_y)/s⌋` is even; projector px =
/// camera px), with a box blur of half-width `blur_px` (0: every sample fully lit or dark).
pub(crate) fn checker_grid(
    width: usize,
    height: usize,
    square_px: f64,
    offsets_x: &[f64],
    offsets_y: &[f64],
    blur_px: f64,
) -> Coverage {
    let lit = |x: usize, o: f64| {
        let (u0, u1) = (x as f64 - o - blur_px, x as f64 + 1.0 - o + blur_px);
        even_measure(u0, u1, square_px) / (u1 - u0)
    };
    let mut out = Vec::new();
    for &oy in offsets_y {
        for &ox in offsets_x {
            let mut cov = Vec::with_capacity(width * height);
            for y in 0..height {
                let ay = lit(y, oy);
                for x in 0..width {
                    let ax = lit(x, ox);
                    cov.push(ax * ay + (1.0 - ax) * (1.0 - ay));
                }
            }
            out.push(cov);
        }
    }
    out
}

/// Vertical stripes, period `period_px`, lit width `lit_px` (α = lit/period), shifted by one
/// pixel `period_px` times: every pixel is fully lit or fully dark in each frame.
pub(crate) fn stripes(width: usize, height: usize, period_px: usize, lit_px: usize) -> Coverage {
    (0..period_px)
        .map(|j| {
            (0..width * height)
                .map(|p| {
                    let x = p % width;
                    if (x + j) % period_px < lit_px {
                        1.0
                    } else {
                        0.0
                    }
                })
                .collect()
        })
        .collect()
}

/// Capture parameters.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Capture {
    pub(crate) alpha: f64,
    pub(crate) b: f64,
    /// σ = noise_rel × the noiseless sample.
    pub(crate) noise_rel: f64,
    /// Added to every sample of every frame; the dark frame holds it.
    pub(crate) dark_dn: f64,
}

fn noisy(v: f64, cap: &Capture, rng: &mut SynthRng) -> f32 {
    let n = if cap.noise_rel > 0.0 {
        cap.noise_rel * v * rng.gaussian()
    } else {
        0.0
    };
    (v + n + cap.dark_dn) as f32
}

fn image(scene: &Scene, data: Vec<f32>) -> Image {
    Image::from_vec(scene.width, scene.height, scene.channels, data).unwrap()
}

/// The pattern frames for `coverage`.
pub(crate) fn pattern_frames(
    scene: &Scene,
    coverage: &Coverage,
    cap: &Capture,
    rng: &mut SynthRng,
) -> Vec<Image> {
    let model = TwoByTwo::new(cap.alpha, cap.b);
    let c = scene.channels;
    coverage
        .iter()
        .map(|cov| {
            let data = (0..scene.pixels() * c)
                .map(|i| {
                    let (lp, lm) = model.forward(scene.ld[i], scene.lg[i]);
                    let p = cov[i / c];
                    noisy(p * lp + (1.0 - p) * lm, cap, rng)
                })
                .collect();
            image(scene, data)
        })
        .collect()
}

/// The white frame (`Ld + Lg`), with the capture's noise and dark offset.
pub(crate) fn white(scene: &Scene, cap: &Capture, rng: &mut SynthRng) -> Image {
    let data = (0..scene.ld.len())
        .map(|i| noisy(scene.ld[i] + scene.lg[i], cap, rng))
        .collect();
    image(scene, data)
}

/// The black frame (`b·(Ld + Lg)`).
pub(crate) fn black(scene: &Scene, cap: &Capture, rng: &mut SynthRng) -> Image {
    let data = (0..scene.ld.len())
        .map(|i| noisy(cap.b * (scene.ld[i] + scene.lg[i]), cap, rng))
        .collect();
    image(scene, data)
}

/// The dark frame (the offset alone, noiseless).
pub(crate) fn dark(scene: &Scene, cap: &Capture) -> Image {
    Image::filled(
        scene.width,
        scene.height,
        scene.channels,
        cap.dark_dn as f32,
    )
    .unwrap()
}

/// Sinusoid frames `I = Ld·(b + (1−b)·½(1 + cos(φ − θ))) + Lg·(1+b)/2` with φ varying over x.
pub(crate) fn sinusoid_frames(
    scene: &Scene,
    phases_rad: &[f64],
    period_px: f64,
    cap: &Capture,
    rng: &mut SynthRng,
) -> Vec<Image> {
    let c = scene.channels;
    phases_rad
        .iter()
        .map(|&theta| {
            let data = (0..scene.pixels() * c)
                .map(|i| {
                    let x = (i / c) % scene.width;
                    let phi = std::f64::consts::TAU * x as f64 / period_px
                        + 0.3 * (i / c / scene.width) as f64;
                    let p = 0.5 * (1.0 + (phi - theta).cos());
                    let v = scene.ld[i] * (cap.b + (1.0 - cap.b) * p)
                        + scene.lg[i] * (1.0 + cap.b) / 2.0;
                    noisy(v, cap, rng)
                })
                .collect();
            image(scene, data)
        })
        .collect()
}

/// Relative RMSE ‖est − truth‖₂ / ‖truth‖₂ over the samples where `keep` is true.
pub(crate) fn rel_rmse(est: &Image, truth: &[f64], keep: impl Fn(usize) -> bool) -> f64 {
    let (mut e2, mut t2) = (0.0, 0.0);
    for (i, (&e, &t)) in est.data().iter().zip(truth).enumerate() {
        if keep(i) {
            e2 += (f64::from(e) - t).powi(2);
            t2 += t * t;
        }
    }
    (e2 / t2).sqrt()
}
