//! The synthetic face-like subject, sampled on the projector pixel grid.
//!
//! Layout in face coordinates `u = (x − cx)/ax`, `v = (y − cy)/ay` (v grows downwards), face
//! ellipse `u² + v² < 1` centred on the projector frame with `ax = 0.25·W`, `ay = 0.34·H`:
//! - forehead: `v < −0.45` (soft over 0.08 in v);
//! - eyebrows: ellipses at `(±0.42, −0.30)`, radii `(0.25, 0.05)`;
//! - cheeks: ellipses at `(±0.50, 0.20)`, radii `(0.26, 0.22)`;
//! - lips: ellipse at `(0, 0.62)`, radii `(0.30, 0.10)`;
//! - mole: disc at `(0.25, 0.42)`, radius 0.05 in u.
//!
//! Region edges are smoothstep ramps about 0.5 mm wide (edges of real skin features are not
//! pixel-sharp), and the face carries a multiplicative low-frequency variation
//! `1 + A·(sum of three plane waves of 15–40 mm period)/3`, with seed-derived directions and phases.

use super::rng::{Rng, Stream};
use super::settings::{SceneSettings, SceneShape, SkinParams};

/// Face semi-axis along x, as a fraction of the projector width.
pub const FACE_AX_FRAC: f64 = 0.25;
/// Face semi-axis along y, as a fraction of the projector height.
pub const FACE_AY_FRAC: f64 = 0.34;

/// Per-pixel scene maps on the `w`×`h` subject (= projector) grid, planar per channel.
#[derive(Debug, Clone)]
pub struct SceneMaps {
    pub w: usize,
    pub h: usize,
    /// Direct reflectance ρd, per channel R, G, B.
    pub direct: [Vec<f32>; 3],
    /// Global transport factor t = √albedo, per channel R, G, B.
    pub t: [Vec<f32>; 3],
    /// Face membership in [0, 1] (0.5 at the face outline).
    pub face: Vec<f32>,
}

fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Membership of an ellipse with a soft edge of `soft` (in units of the normalised radius).
fn ellipse(u: f64, v: f64, cu: f64, cv: f64, ru: f64, rv: f64, soft: f64) -> f64 {
    let d = (((u - cu) / ru).powi(2) + ((v - cv) / rv).powi(2)).sqrt();
    1.0 - smoothstep(1.0 - soft, 1.0 + soft, d)
}

/// The named regions, in the order of [`layout_at`]'s weights: plain skin first.
pub const REGIONS: [&str; 6] = ["skin", "forehead", "cheeks", "lips", "eyebrows", "mole"];

/// Where the bands scene's forehead ends and its chin begins, as fractions of the height.
pub const BANDS_EDGES_FRAC: [f64; 2] = [0.375, 0.625];

/// The subject at projector point `(px, py)` of a `w`×`h` grid: face membership, the blended
/// region parameters (before the texture) and each region's weight in the blend (summing to 1;
/// indexed like [`REGIONS`]).
pub fn layout_at(
    s: &SceneSettings,
    w: usize,
    h: usize,
    px: f64,
    py: f64,
) -> (f64, SkinParams, [f64; 6]) {
    let pitch = s.pitch_mm_per_px;
    let mut weights = [0.0f64; 6];
    weights[0] = 1.0;
    let mut p = s.skin;
    let mut blend = |p: &mut SkinParams, region: usize, a: f64| {
        let params = [s.skin, s.forehead, s.cheeks, s.lips, s.eyebrows, s.mole][region];
        *p = lerp(p, &params, a);
        weights.iter_mut().for_each(|v| *v *= 1.0 - a);
        weights[region] += a;
    };
    match s.shape {
        SceneShape::Slab => (1.0, s.skin, weights),
        SceneShape::Bands => {
            // Edge ramps of ±0.25 mm like the face's.
            let soft = 0.25 / pitch;
            let [a, b] = BANDS_EDGES_FRAC.map(|f| f * h as f64);
            blend(&mut p, 2, smoothstep(a - soft, a + soft, py));
            blend(&mut p, 0, smoothstep(b - soft, b + soft, py));
            blend(&mut p, 1, 1.0 - smoothstep(a - soft, a + soft, py));
            (1.0, p, weights)
        }
        SceneShape::Face => {
            let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
            let (ax, ay) = (FACE_AX_FRAC * w as f64, FACE_AY_FRAC * h as f64);
            // Edge ramps of ±0.25 mm, expressed in normalised radius.
            let soft_face = (0.25 / pitch) / ax.min(ay);
            let u = (px - cx) / ax;
            let v = (py - cy) / ay;
            let sf = |scale: f64| soft_face / scale;
            let f = ellipse(u, v, 0.0, 0.0, 1.0, 1.0, soft_face);
            blend(&mut p, 1, 1.0 - smoothstep(-0.49, -0.41, v));
            for side in [-1.0, 1.0] {
                blend(
                    &mut p,
                    2,
                    ellipse(u, v, side * 0.5, 0.2, 0.26, 0.22, sf(0.22)),
                );
                blend(
                    &mut p,
                    4,
                    ellipse(u, v, side * 0.42, -0.3, 0.25, 0.05, sf(0.05)),
                );
            }
            blend(&mut p, 3, ellipse(u, v, 0.0, 0.62, 0.3, 0.1, sf(0.1)));
            blend(
                &mut p,
                5,
                ellipse(u, v, 0.25, 0.42, 0.05, 0.05 * ax / ay, sf(0.05)),
            );
            (f, p, weights)
        }
    }
}

/// Each region's weight per projector pixel (indexed like [`REGIONS`]), the part of a pixel
/// outside the face counted as plain skin's.
pub fn region_weights(s: &SceneSettings, w: usize, h: usize) -> [Vec<f32>; 6] {
    let mut out: [Vec<f32>; 6] = std::array::from_fn(|_| vec![0f32; w * h]);
    for y in 0..h {
        for x in 0..w {
            let (f, _, wts) = layout_at(s, w, h, x as f64 + 0.5, y as f64 + 0.5);
            for (r, o) in out.iter_mut().enumerate() {
                let v = if r == 0 {
                    1.0 - f + f * wts[0]
                } else {
                    f * wts[r]
                };
                o[y * w + x] = v as f32;
            }
        }
    }
    out
}

fn lerp(a: &SkinParams, b: &SkinParams, t: f64) -> SkinParams {
    let mut out = *a;
    for c in 0..3 {
        out.direct_rgb[c] += (b.direct_rgb[c] - a.direct_rgb[c]) * t;
        out.global_albedo_rgb[c] += (b.global_albedo_rgb[c] - a.global_albedo_rgb[c]) * t;
    }
    out
}

impl SceneMaps {
    /// Builds the maps of a `w`×`h` subject grid; `seed` only moves the low-frequency texture.
    pub fn new(settings: &SceneSettings, w: usize, h: usize, seed: u64) -> Self {
        let pitch = settings.pitch_mm_per_px;
        let mut rng = Rng::for_stream(seed, Stream::Scene, 0, 0);
        let waves: Vec<(f64, f64, f64)> = (0..3)
            .map(|_| {
                let period_mm = 15.0 + 25.0 * rng.next_f64();
                let theta = std::f64::consts::TAU * rng.next_f64();
                let phase = std::f64::consts::TAU * rng.next_f64();
                let k = std::f64::consts::TAU / period_mm;
                (k * theta.cos(), k * theta.sin(), phase)
            })
            .collect();
        let s = settings;
        let n = w * h;
        let mut direct = [vec![0f32; n], vec![0f32; n], vec![0f32; n]];
        let mut t = [vec![0f32; n], vec![0f32; n], vec![0f32; n]];
        let mut face = vec![0f32; n];
        for y in 0..h {
            for x in 0..w {
                let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                let (f, p, _) = layout_at(s, w, h, px, py);
                let (xm, ym) = (px * pitch, py * pitch);
                let wave: f64 = waves
                    .iter()
                    .map(|&(kx, ky, ph)| (kx * xm + ky * ym + ph).sin())
                    .sum::<f64>()
                    / 3.0;
                let m = 1.0 + s.variation_amplitude * wave;
                let i = y * w + x;
                for c in 0..3 {
                    let mut d = p.direct_rgb[c] * m;
                    let mut g = p.global_albedo_rgb[c] * m;
                    // Keep the varied skin passive.
                    let sum = d + g;
                    if sum > 0.98 {
                        d *= 0.98 / sum;
                        g *= 0.98 / sum;
                    }
                    let d = s.background.direct_rgb[c] + (d - s.background.direct_rgb[c]) * f;
                    let g = s.background.global_albedo_rgb[c]
                        + (g - s.background.global_albedo_rgb[c]) * f;
                    direct[c][i] = d as f32;
                    t[c][i] = g.max(0.0).sqrt() as f32;
                }
                face[i] = f as f32;
            }
        }
        Self {
            w,
            h,
            direct,
            t,
            face,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_slab_is_plain_skin_everywhere() {
        let s = SceneSettings {
            shape: crate::sim::settings::SceneShape::Slab,
            variation_amplitude: 0.0,
            ..SceneSettings::default()
        };
        let m = SceneMaps::new(&s, 64, 48, 1);
        assert!(m.face.iter().all(|&f| f == 1.0));
        for c in 0..3 {
            let d = s.skin.direct_rgb[c] as f32;
            let t = s.skin.global_albedo_rgb[c].sqrt() as f32;
            // The corner and the brows' and lips' places of a face alike.
            assert!(m.direct[c].iter().all(|&v| v == d), "channel {c}");
            assert!(m.t[c].iter().all(|&v| v == t), "channel {c}");
        }
    }

    #[test]
    fn regions_differ_and_background_is_dark() {
        let s = SceneSettings::default();
        let m = SceneMaps::new(&s, 640, 480, 1);
        let at = |x: usize, y: usize| y * 640 + x;
        // Background corner.
        let bg = at(5, 5);
        assert!(m.face[bg] < 1e-6);
        for c in 0..3 {
            let total = m.direct[c][bg] + m.t[c][bg] * m.t[c][bg];
            assert!(total <= 0.01, "background reflectance {total}");
        }
        // Face centre is skin, the lips are redder relative to green than the forehead.
        assert!(m.face[at(320, 240)] > 0.999);
        let (ax, ay) = (FACE_AX_FRAC * 640.0, FACE_AY_FRAC * 480.0);
        let lips = at(320, (240.0 + 0.62 * ay) as usize);
        let forehead = at(320, (240.0 - 0.8 * ay) as usize);
        let ratio = |i: usize| m.direct[0][i] / m.direct[1][i];
        assert!(ratio(lips) > 1.5 * ratio(forehead));
        // Eyebrow much darker than the forehead.
        let brow = at((320.0 + 0.42 * ax) as usize, (240.0 - 0.3 * ay) as usize);
        assert!(m.t[0][brow] < 0.5 * m.t[0][forehead]);
    }

    #[test]
    fn variation_is_smooth_and_seeded() {
        let s = SceneSettings::default();
        let a = SceneMaps::new(&s, 640, 480, 1);
        let b = SceneMaps::new(&s, 640, 480, 2);
        let c = SceneMaps::new(&s, 640, 480, 1);
        assert_eq!(a.direct[0], c.direct[0]);
        assert_ne!(a.direct[0], b.direct[0]);
        // Within the plain skin of one cheek-free row segment, the direct map varies a little but
        // smoothly (no pixel-to-pixel jumps).
        let y = 240;
        let row: Vec<f32> = (300..340).map(|x| a.direct[2][y * 640 + x]).collect();
        let spread = row.iter().cloned().fold(f32::MIN, f32::max)
            - row.iter().cloned().fold(f32::MAX, f32::min);
        let max_step = row
            .windows(2)
            .map(|p| (p[1] - p[0]).abs())
            .fold(0.0f32, f32::max);
        assert!(max_step < 2e-4, "step {max_step}");
        assert!(spread > 1e-5, "flat: {spread}");
        // With no variation the same segment is exactly flat.
        let flat = SceneMaps::new(
            &SceneSettings {
                variation_amplitude: 0.0,
                ..s
            },
            640,
            480,
            1,
        );
        let r0 = flat.direct[2][y * 640 + 300];
        assert!((300..340).all(|x| flat.direct[2][y * 640 + x] == r0));
    }
}
