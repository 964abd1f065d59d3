//! The `fit` estimator: per-pixel weighted least squares against a blind model of how much of
//! each camera pixel every shifted checkerboard lights, with an optional spatial prior on the
//! global component.
//!
//! Why: max/min and `classify` only use the samples of a pixel that are fully lit or fully
//! unlit. Through the rig's optics (projector blur, the camera pixel's footprint, camera blur)
//! most samples of an 8 px checkerboard are partially lit, so few samples remain per class and
//! the noise barely averages. A checkerboard is `S(x − oₓ)·S(y − o_y)` (S the ±1 square wave);
//! blurred by any separable kernel it stays a product, so on a shift grid the ±1 coverage of a
//! pixel is the rank-1 matrix `uᵢ·wⱼ`. Every sample then enters one linear model
//!
//! ```text
//! v_ij = γ·G + (b + (1 − b)·c_ij)·D,   c_ij = (1 + uᵢ·wⱼ)/2,   γ = (1 + b)/2
//! ```
//!
//! together with the white (`v = G + D`) and black (`v = b·G + b·D`) frames.
//!
//! How u and w are found without calibration (docs/separation.md, "fit"):
//! 1. per pixel, the channel sum of the N = nₓ·n_y samples is fitted by an affine rank-1 matrix
//!    `a + σ·û·ŵᵀ` (alternating mean and power iteration);
//! 2. the edge spread function (ESF: the blurred square wave along one axis, in projector
//!    pixels) is learned from a subsample of pixels, starting from a ramp;
//! 3. per pixel and axis the phase of û against the ESF is found (correlation over 64 phases,
//!    parabolic refinement), which says which shifts put the pixel on a plateau (far from an
//!    edge); û is scaled so that those plateau samples average ±1;
//! 4. per channel the 2×2 weighted normal equations give D and G;
//! 5. optionally (default on) G is smoothed by a guided filter whose guide is the fitted white
//!    level D + G — global light is a convolution with a kernel of millimetres, so within a few
//!    camera pixels it is a linear function of the local white level even across region edges
//!    — and D is refitted with G fixed.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::settings::{FitSettings, NoiseModel};

/// Bound on the normalised ±1 coverage of one axis (a plateau sample is 1 ± noise).
const MAX_COVERAGE_SWING: f64 = 1.5;
/// Phases tried per period when locating a pixel's edges (and bins of the learned ESF).
const PHASE_BINS: usize = 64;
/// Power iterations for the rank-1 factor: the first singular value of the coverage dominates
/// the second by 30× or more, so a few iterations converge.
const POWER_ITERATIONS: usize = 6;
/// Alternations between the matrix mean and the rank-1 factor.
const AFFINE_ITERATIONS: usize = 3;
/// ESF learning passes and the pixels sampled for it.
const ESF_PASSES: usize = 3;
const ESF_SAMPLE_PIXELS: usize = 20_000;
/// The frames count as binary (every sample fully lit or dark) when, at the median sampled
/// pixel and axis, |û| scatters about its mean by at most this many times the noise variance
/// (pure noise: ≈ 1; one partially lit sample on a blurred rig: hundreds or more).
const BINARY_MAX_SCATTER: f64 = 4.0;
/// A blurred square wave rises monotonically from its trough to its crest (for blur narrower
/// than a square, the shift sets' design limit). A learned ESF that dips by more than this
/// inside a half period was not resolved by the samples (typically frames whose camera pixels
/// all sit at the same phase of the projector grid, so whole bins are never sampled).
const ESF_MAX_DIP: f64 = 0.03;
/// Half the span of a pixel's normalised samples must be 1 within this many noise σ plus this
/// absolute tolerance (what the plateau level leaves: `fit.plateau_level` 0.99 lets samples
/// 1 % short of the plateau in); on an axis where it is not, the coverage is scaled by the
/// extremes instead.
const EDGE_NOISE_SIGMAS: f64 = 4.0;
const EDGE_MODEL_TOLERANCE: f64 = 0.01;
/// Above this fraction of pixels scaled by their extremes, `separation.json` says so (noise
/// alone sends ≈ 0.1 % there).
const EXTREMES_NOTE_FRACTION: f64 = 0.01;

/// Where one checkerboard frame sits: square size and offsets in projector pixels, as
/// rasterised by `pattern` (lit where `⌊(x − oₓ)/s⌋ + ⌊(y − o_y)/s⌋` is even).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckerShift {
    pub square_px: u32,
    pub offset_px: [u32; 2],
}

/// How the `fit` estimator scaled each pixel's coverage to ±1 (in `separation.json`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CoverageScale {
    /// The learned edge spread function: plateau samples average ±1.
    #[default]
    EdgeModel,
    /// The frames are binary (sharp patterns, camera pixels on the projector grid): every
    /// sample is fully lit or dark, so the coverage is exactly ±1.
    Binary,
    /// The learned edge spread function did not hold (see `esf_dip`): each pixel's most and
    /// least lit samples are taken as ±1, as `max-min` does, with every sample still fitted.
    Extremes,
}

/// What the `fit` estimator learned and how often its model held (in `separation.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitStats {
    /// Shifts along x and y of the checker grid.
    pub grid: [usize; 2],
    /// Checker period in projector pixels.
    pub period_px: f64,
    /// 10–90 % rise of the learned edge spread function, projector pixels.
    pub esf_rise_px: f64,
    /// Fraction of fitted pixels with at least one plateau sample on both axes (else their
    /// coverage scale comes from the ESF model alone).
    pub plateau_fraction: f64,
    /// Median over fitted pixels of the rank-1 model's residual energy fraction.
    pub rank1_residual_median: f64,
    /// Radius of the guided filter on the global component (0: not smoothed).
    pub global_smoothing_px: usize,
    /// Which coverage scale the fit used.
    #[serde(default)]
    pub coverage_scale: CoverageScale,
    /// Fraction of fitted pixels whose coverage was scaled by their extremes on some axis
    /// (their samples did not follow the edge model; 1 with `coverage_scale = "extremes"`).
    #[serde(default)]
    pub extremes_fraction: f64,
    /// Median over sampled pixels and axes of the scatter of |û| about its mean, in units of
    /// the noise variance: ≲ 1 for binary frames (then `coverage_scale` is `binary`).
    #[serde(default)]
    pub binary_scatter: f64,
    /// Largest dip of the learned ESF inside a half period (0 for a monotone edge); above
    /// 0.03 the edge model is not used (`coverage_scale = "extremes"`).
    #[serde(default)]
    pub esf_dip: f64,
}

/// The shift grid of the frames: `index[k] = (i, j)` into the distinct x and y offsets.
pub(crate) struct Grid {
    ox: Vec<f64>,
    oy: Vec<f64>,
    index: Vec<(usize, usize)>,
    period_px: f64,
}

impl Grid {
    /// The grid of `shifts` (one per kept frame), or why the frames do not form one.
    pub(crate) fn new(shifts: &[Option<CheckerShift>]) -> Result<Self, String> {
        let mut known = Vec::with_capacity(shifts.len());
        for (k, s) in shifts.iter().enumerate() {
            match s {
                Some(s) => known.push(*s),
                None => {
                    return Err(format!(
                        "high-frequency frame {k} carries no checkerboard geometry (square size \
                         and offsets)"
                    ))
                }
            }
        }
        let Some(first) = known.first() else {
            return Err("no high-frequency frames".to_string());
        };
        if known.iter().any(|s| s.square_px != first.square_px) {
            return Err("the checkerboards do not share one square size".to_string());
        }
        let period = 2 * first.square_px.max(1);
        let distinct = |axis: usize| {
            let mut v: Vec<u32> = known.iter().map(|s| s.offset_px[axis] % period).collect();
            v.sort_unstable();
            v.dedup();
            v
        };
        let (xs, ys) = (distinct(0), distinct(1));
        if xs.len() < 3 || ys.len() < 3 {
            return Err(format!(
                "the checkerboards are shifted to {}×{} offsets; the fit needs at least 3 along \
                 each axis",
                xs.len(),
                ys.len()
            ));
        }
        let mut seen = vec![false; xs.len() * ys.len()];
        let mut index = Vec::with_capacity(known.len());
        for s in &known {
            let i = xs.binary_search(&(s.offset_px[0] % period)).unwrap_or(0);
            let j = ys.binary_search(&(s.offset_px[1] % period)).unwrap_or(0);
            let slot = &mut seen[i * ys.len() + j];
            if *slot {
                return Err(format!(
                    "two frames show the checkerboard at offset ({}, {})",
                    s.offset_px[0], s.offset_px[1]
                ));
            }
            *slot = true;
            index.push((i, j));
        }
        if seen.iter().any(|s| !s) {
            return Err(format!(
                "the {} frames do not fill the {}×{} shift grid",
                known.len(),
                xs.len(),
                ys.len()
            ));
        }
        Ok(Self {
            ox: xs.iter().map(|&v| f64::from(v)).collect(),
            oy: ys.iter().map(|&v| f64::from(v)).collect(),
            index,
            period_px: f64::from(period),
        })
    }

    fn nx(&self) -> usize {
        self.ox.len()
    }

    fn ny(&self) -> usize {
        self.oy.len()
    }
}

/// Borrowed inputs of one fit.
pub(crate) struct FitInput<'a> {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    /// Raw high-frequency frames (dark not subtracted), in push order.
    pub frames: &'a [Vec<f32>],
    pub grid: &'a Grid,
    pub dark: Option<&'a [f32]>,
    /// Dark-subtracted white and black frames.
    pub white: Option<&'a [f32]>,
    pub black: Option<&'a [f32]>,
    /// Pixels to skip (background or saturated).
    pub masked: &'a [bool],
    pub black_level: f64,
    pub noise: Option<NoiseModel>,
    pub settings: &'a FitSettings,
}

/// Per-sample maps (interleaved like the frames) and statistics.
pub(crate) struct FitOutput {
    pub direct: Vec<f32>,
    pub global: Vec<f32>,
    pub l_plus: Vec<f32>,
    pub l_minus: Vec<f32>,
    pub stats: FitStats,
    /// Why the fit departed from its edge model, for `separation.json`'s notes.
    pub notes: Vec<String>,
}

/// A periodic edge spread function sampled at `PHASE_BINS` points over one period.
#[derive(Clone)]
struct Esf {
    f: Vec<f64>,
    period: f64,
}

impl Esf {
    /// A ramp from −1 to 1 over `2·half_width` around each edge: the starting guess.
    fn ramp(period: f64, half_width: f64) -> Self {
        let half = period / 2.0;
        let f = (0..PHASE_BINS)
            .map(|q| {
                let t = (q as f64 + 0.5) * period / PHASE_BINS as f64;
                let sign = if t < half { 1.0 } else { -1.0 };
                let e = (t % half).min(half - t % half);
                sign * (e / half_width).min(1.0)
            })
            .collect();
        Self { f, period }
    }

    /// f(t), periodic, linear between bin centres.
    fn at(&self, t: f64) -> f64 {
        let n = PHASE_BINS as f64;
        let x = (t / self.period).rem_euclid(1.0) * n - 0.5;
        let x0 = x.floor();
        let fr = x - x0;
        let i0 = (x0 as i64).rem_euclid(PHASE_BINS as i64) as usize;
        let i1 = (i0 + 1) % PHASE_BINS;
        self.f[i0] * (1.0 - fr) + self.f[i1] * fr
    }

    /// Unit-norm templates `f(φ_q − o)` for every trial phase φ_q = q·P/64, row-major.
    fn templates(&self, offsets: &[f64]) -> Vec<f64> {
        let n = offsets.len();
        let mut t = vec![0.0; PHASE_BINS * n];
        for q in 0..PHASE_BINS {
            let phi = q as f64 * self.period / PHASE_BINS as f64;
            let row = &mut t[q * n..(q + 1) * n];
            for (v, o) in row.iter_mut().zip(offsets) {
                *v = self.at(phi - o);
            }
            let norm = row.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-300);
            row.iter_mut().for_each(|v| *v /= norm);
        }
        t
    }

    /// 10–90 % rise distance of the (antisymmetric) ESF, in projector pixels.
    fn rise(&self) -> f64 {
        // Finely resampled over the rising half: first crossings of 0.1·max and 0.9·max.
        let steps = 4096;
        let (mut best, mut at) = (f64::MIN, 0.0);
        for s in 0..steps {
            let t = s as f64 * self.period / steps as f64;
            let v = self.at(t);
            if v > best {
                best = v;
                at = t;
            }
        }
        // Walk backwards from the maximum to the zero crossing.
        let dt = self.period / steps as f64;
        let (mut t10, mut t90) = (None, None);
        let mut t = at;
        for _ in 0..steps / 2 {
            let v = self.at(t);
            if t90.is_none() && v < 0.9 * best {
                t90 = Some(t);
            }
            if v < 0.1 * best {
                t10 = Some(t);
                break;
            }
            t -= dt;
        }
        match (t10, t90) {
            (Some(a), Some(b)) => b - a,
            _ => f64::NAN,
        }
    }
}

/// The residual of an affine rank-1 fit.
#[derive(Clone, Copy)]
struct Rank1 {
    /// Residual energy as a fraction of the energy about the mean.
    fraction: f64,
    /// Noise of each component of the unit vectors û, ŵ (residual RMS per degree of freedom
    /// over σ).
    noise: f64,
}

/// Affine rank-1 fit `a + σ·u·wᵀ` of the channel-summed samples `m` (nx × ny, row-major in
/// i): unit vectors into `u` and `w`.
fn rank1(m: &[f64], nx: usize, ny: usize, u: &mut [f64], w: &mut [f64]) -> Rank1 {
    let n = (nx * ny) as f64;
    let mut a = m.iter().sum::<f64>() / n;
    let mut sigma = 0.0;
    let mut r = vec![0.0; nx * ny];
    for _ in 0..AFFINE_ITERATIONS {
        for (rv, mv) in r.iter_mut().zip(m) {
            *rv = mv - a;
        }
        // Start from the row of largest norm: never orthogonal to the leading vector.
        let mut best = (0, -1.0);
        for i in 0..nx {
            let e: f64 = r[i * ny..(i + 1) * ny].iter().map(|v| v * v).sum();
            if e > best.1 {
                best = (i, e);
            }
        }
        let norm = best.1.sqrt().max(1e-300);
        for (wv, rv) in w.iter_mut().zip(&r[best.0 * ny..(best.0 + 1) * ny]) {
            *wv = rv / norm;
        }
        for _ in 0..POWER_ITERATIONS {
            for (i, uv) in u.iter_mut().enumerate() {
                *uv = r[i * ny..(i + 1) * ny]
                    .iter()
                    .zip(w.iter())
                    .map(|(a, b)| a * b)
                    .sum();
            }
            let nu = u.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-300);
            u.iter_mut().for_each(|v| *v /= nu);
            for (j, wv) in w.iter_mut().enumerate() {
                *wv = (0..nx).map(|i| r[i * ny + j] * u[i]).sum();
            }
            sigma = w.iter().map(|v| v * v).sum::<f64>().sqrt();
            let s = sigma.max(1e-300);
            w.iter_mut().for_each(|v| *v /= s);
        }
        let mut sum = 0.0;
        for i in 0..nx {
            for j in 0..ny {
                sum += m[i * ny + j] - sigma * u[i] * w[j];
            }
        }
        a = sum / n;
    }
    let mut total = 0.0;
    let mut res = 0.0;
    for i in 0..nx {
        for j in 0..ny {
            let d = m[i * ny + j] - a;
            total += d * d;
            let e = d - sigma * u[i] * w[j];
            res += e * e;
        }
    }
    let dof = (nx * ny).saturating_sub(nx + ny).max(1) as f64;
    Rank1 {
        fraction: if total > 0.0 { res / total } else { 1.0 },
        noise: (res / dof).sqrt() / sigma.max(1e-300),
    }
}

/// How far the samples of one axis are from two levels ±a: Σ(|vₖ| − a)² over (n − 1)·noise²
/// (a floor of 10⁻⁶·a stands for f32 rounding in noise-free frames).
fn binary_scatter(v: &[f64], noise: f64) -> f64 {
    let n = v.len().max(2) as f64;
    let a = v.iter().map(|x| x.abs()).sum::<f64>() / n;
    let var = noise * noise + (1e-6 * a) * (1e-6 * a);
    let chi: f64 = v.iter().map(|x| (x.abs() - a).powi(2)).sum();
    chi / ((n - 1.0) * var.max(1e-300))
}

/// Median of the binary scatter over the sampled pixels' two axes.
fn median_binary_scatter(factors: &[(Vec<f64>, Vec<f64>, Rank1)]) -> f64 {
    let mut all: Vec<f64> = factors
        .iter()
        .flat_map(|(u, w, r)| [binary_scatter(u, r.noise), binary_scatter(w, r.noise)])
        .filter(|v| v.is_finite())
        .collect();
    if all.is_empty() {
        return f64::INFINITY;
    }
    let mid = all.len() / 2;
    all.select_nth_unstable_by(mid, f64::total_cmp);
    all[mid]
}

/// ±1 coverage of one axis when every sample is fully lit or dark.
fn binary_axis(uhat: &[f64], out: &mut [f64]) {
    for (o, &u) in out.iter_mut().zip(uhat) {
        *o = u.signum();
    }
}

/// ±1 coverage of one axis with the most and least lit samples at ±1 (the shift sets are
/// designed so that every point is fully lit in one frame and fully dark in another).
fn extremes_axis(uhat: &[f64], out: &mut [f64]) {
    let (lo, hi) = uhat
        .iter()
        .fold((f64::MAX, f64::MIN), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    // Not recentred: the affine rank-1 split fixes where û is 0, and an offset in u has no
    // place in the coverage model.
    let half = 0.5 * (hi - lo);
    for (o, &u) in out.iter_mut().zip(uhat) {
        *o = if half > 0.0 {
            (u / half).clamp(-MAX_COVERAGE_SWING, MAX_COVERAGE_SWING)
        } else {
            0.0
        };
    }
}

/// The phase of `uhat` against the ESF templates: (φ, sign of the correlation).
fn phase_of(uhat: &[f64], templates: &[f64], period: f64) -> (f64, f64) {
    let n = uhat.len();
    let corr = |q: usize| -> f64 {
        templates[q * n..(q + 1) * n]
            .iter()
            .zip(uhat)
            .map(|(a, b)| a * b)
            .sum()
    };
    let (mut best, mut best_abs, mut best_q) = (0.0, -1.0, 0);
    for q in 0..PHASE_BINS {
        let c = corr(q);
        if c.abs() > best_abs {
            best = c;
            best_abs = c.abs();
            best_q = q;
        }
    }
    let ym = corr((best_q + PHASE_BINS - 1) % PHASE_BINS).abs();
    let yp = corr((best_q + 1) % PHASE_BINS).abs();
    let den = ym - 2.0 * best_abs + yp;
    let dl = if den < 0.0 {
        (0.5 * (ym - yp) / den).clamp(-0.5, 0.5)
    } else {
        0.0
    };
    let phi = ((best_q as f64 + dl) * period / PHASE_BINS as f64).rem_euclid(period);
    (phi, if best < 0.0 { -1.0 } else { 1.0 })
}

/// What the edge model made of one axis of one pixel.
struct AxisFit {
    /// Some sample was on a plateau.
    plateau: bool,
    /// The normalised samples reach ±1: half their range is 1 within noise plus
    /// `EDGE_MODEL_TOLERANCE`.
    holds: bool,
}

/// ±1 coverage of one axis: `uhat` scaled so its plateau samples (|ESF| ≥ level) average ±1.
/// `noise` is the noise of each component of `uhat`.
fn normalise_axis(
    uhat: &[f64],
    offsets: &[f64],
    esf: &Esf,
    templates: &[f64],
    (level, noise): (f64, f64),
    out: &mut [f64],
) -> AxisFit {
    let (phi, sign) = phase_of(uhat, templates, esf.period);
    let (mut sum, mut count) = (0.0, 0usize);
    let (mut yf, mut ff) = (0.0, 0.0);
    for (&u, &o) in uhat.iter().zip(offsets) {
        let f = esf.at(phi - o);
        let y = sign * u;
        yf += y * f;
        ff += f * f;
        if f.abs() >= level {
            sum += y * f.signum();
            count += 1;
        }
    }
    let plateau = count > 0 && sum > 0.0;
    let scale = if plateau {
        sum / count as f64
    } else if yf > 0.0 {
        yf / ff.max(1e-300)
    } else {
        // No modulation at all (e.g. a pixel that sees no direct light): any scale will do,
        // the least squares then finds D ≈ 0.
        uhat.iter().fold(0.0f64, |a, v| a.max(v.abs())).max(1e-300)
    };
    // Not clamped to ±1: noise scatters plateau samples on both sides of 1, and cutting one
    // side would bias the contrast down (D up). Only absurd values are bounded.
    for (o, &u) in out.iter_mut().zip(uhat) {
        *o = (sign * u / scale).clamp(-MAX_COVERAGE_SWING, MAX_COVERAGE_SWING);
    }
    // The shift sets are designed so that every point is fully lit in one frame and fully
    // dark in another: whatever the blur within that design, the normalised coverage spans
    // [−1, 1]. An edge model that does not fit the pixel shows as a span off 1, and the span
    // is exactly what sets D (D ∝ 1/scale). Noise widens the span by ≈ 0.6σ at most pixels.
    let (lo, hi) = out
        .iter()
        .fold((f64::MAX, f64::MIN), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    let tol = EDGE_NOISE_SIGMAS * noise / scale + EDGE_MODEL_TOLERANCE;
    let holds = (0.5 * (hi - lo) - 1.0).abs() <= tol;
    AxisFit { plateau, holds }
}

impl Esf {
    /// The largest fall of f on its way up from the trough (t = P/2 + ε → P) and then from
    /// the crest down to the edge, in plateau units: 0 for a monotone edge.
    fn dip(&self) -> f64 {
        // One positive lobe, bins 0 … P/2 (f > 0 there; the other lobe is its negative).
        let lobe = &self.f[..PHASE_BINS / 2];
        let peak = lobe
            .iter()
            .enumerate()
            .fold((0, f64::MIN), |b, (i, &v)| if v > b.1 { (i, v) } else { b });
        let mut worst = 0.0f64;
        let mut run = f64::MIN;
        for &v in &lobe[..=peak.0] {
            run = run.max(v);
            worst = worst.max(run - v);
        }
        run = f64::MIN;
        for &v in lobe[peak.0..].iter().rev() {
            run = run.max(v);
            worst = worst.max(run - v);
        }
        worst
    }
}

/// Learns the ESF from up to `ESF_SAMPLE_PIXELS` factors (x and y axes pooled).
fn learn_esf(factors: &[(Vec<f64>, Vec<f64>, Rank1)], grid: &Grid) -> Esf {
    let period = grid.period_px;
    let mut esf = Esf::ramp(period, period / 16.0);
    for _ in 0..ESF_PASSES {
        let tx = esf.templates(&grid.ox);
        let ty = esf.templates(&grid.oy);
        let mut acc = vec![0.0f64; PHASE_BINS];
        let mut cnt = vec![0.0f64; PHASE_BINS];
        for (u, w, _) in factors {
            for (v, offsets, templates) in [(u, &grid.ox, &tx), (w, &grid.oy, &ty)] {
                let (phi, sign) = phase_of(v, templates, period);
                let (mut yf, mut ff) = (0.0, 0.0);
                for (&x, &o) in v.iter().zip(offsets.iter()) {
                    let f = esf.at(phi - o);
                    yf += sign * x * f;
                    ff += f * f;
                }
                if yf <= 0.0 || ff <= 0.0 {
                    continue;
                }
                let scale = yf / ff;
                for (&x, &o) in v.iter().zip(offsets.iter()) {
                    let t = (phi - o).rem_euclid(period);
                    let q = ((t / period * PHASE_BINS as f64) as usize).min(PHASE_BINS - 1);
                    acc[q] += sign * x / scale;
                    cnt[q] += 1.0;
                }
            }
        }
        let mut f: Vec<f64> = (0..PHASE_BINS)
            .map(|q| {
                if cnt[q] > 0.0 {
                    acc[q] / cnt[q]
                } else {
                    esf.f[q]
                }
            })
            .collect();
        // The square wave is antisymmetric under a half-period shift; so is any blur of it.
        let h = PHASE_BINS / 2;
        let anti: Vec<f64> = (0..PHASE_BINS)
            .map(|q| 0.5 * (f[q] - f[(q + h) % PHASE_BINS]))
            .collect();
        f = anti;
        // Plateau = the quarter of the bins farthest from the edges (largest |f|).
        let mut mags: Vec<f64> = f.iter().map(|v| v.abs()).collect();
        mags.sort_by(|a, b| b.total_cmp(a));
        let top = PHASE_BINS / 4;
        let plateau = mags[..top].iter().sum::<f64>() / top as f64;
        if plateau > 0.0 && plateau.is_finite() {
            f.iter_mut().for_each(|v| *v /= plateau);
            esf.f = f;
        }
    }
    esf
}

/// Separable masked box mean of radius `r` over a `w`×`h` grid: Σ(v·m)/Σm in the window.
fn box_mean(values: &[f64], mask: &[f64], w: usize, h: usize, r: usize) -> Vec<f64> {
    let run = |v: &[f64]| -> Vec<f64> {
        // Rows, then columns, each by a prefix sum.
        let mut tmp = vec![0.0; w * h];
        tmp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let src = &v[y * w..(y + 1) * w];
            let mut prefix = vec![0.0; w + 1];
            for x in 0..w {
                prefix[x + 1] = prefix[x] + src[x];
            }
            for (x, o) in row.iter_mut().enumerate() {
                let a = x.saturating_sub(r);
                let b = (x + r + 1).min(w);
                *o = prefix[b] - prefix[a];
            }
        });
        let mut out = vec![0.0; w * h];
        out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let a = y.saturating_sub(r);
            let b = (y + r + 1).min(h);
            for yy in a..b {
                for (o, t) in row.iter_mut().zip(&tmp[yy * w..(yy + 1) * w]) {
                    *o += t;
                }
            }
        });
        out
    };
    let vm: Vec<f64> = values.iter().zip(mask).map(|(v, m)| v * m).collect();
    let num = run(&vm);
    let den = run(mask);
    num.iter()
        .zip(&den)
        .map(|(n, d)| if *d > 0.0 { n / d } else { 0.0 })
        .collect()
}

/// Guided filter (He, Sun, Tang 2013) of `p` with guide `i` over unmasked pixels.
fn guided_filter(
    p: &[f64],
    i: &[f64],
    mask: &[f64],
    (w, h): (usize, usize),
    r: usize,
    eps_rel: f64,
) -> Vec<f64> {
    let mean_i = box_mean(i, mask, w, h, r);
    let mean_p = box_mean(p, mask, w, h, r);
    let ip: Vec<f64> = i.iter().zip(p).map(|(a, b)| a * b).collect();
    let ii: Vec<f64> = i.iter().map(|a| a * a).collect();
    let corr_ip = box_mean(&ip, mask, w, h, r);
    let corr_ii = box_mean(&ii, mask, w, h, r);
    let (mut sum, mut cnt) = (0.0, 0.0);
    for (v, m) in i.iter().zip(mask) {
        sum += v * m;
        cnt += m;
    }
    let level = if cnt > 0.0 { sum / cnt } else { 0.0 };
    // Regularisation relative to the scene's level, so the filter is exposure-invariant.
    let eps = eps_rel * level * level + 1e-300;
    let a: Vec<f64> = (0..w * h)
        .map(|k| {
            let var = corr_ii[k] - mean_i[k] * mean_i[k];
            (corr_ip[k] - mean_i[k] * mean_p[k]) / (var.max(0.0) + eps)
        })
        .collect();
    let bcoef: Vec<f64> = (0..w * h).map(|k| mean_p[k] - a[k] * mean_i[k]).collect();
    let ma = box_mean(&a, mask, w, h, r);
    let mb = box_mean(&bcoef, mask, w, h, r);
    (0..w * h).map(|k| ma[k] * i[k] + mb[k]).collect()
}

/// Chessboard distance from every pixel to the nearest masked pixel or the image border,
/// capped at `cap` (0 on masked pixels; 1 next to one).
fn distance_to_masked(mask: &[f64], w: usize, h: usize, cap: usize) -> Vec<usize> {
    let mut d: Vec<usize> = mask
        .iter()
        .map(|&m| if m > 0.0 { cap } else { 0 })
        .collect();
    for y in 0..h {
        for x in 0..w {
            if x == 0 || y == 0 || x + 1 == w || y + 1 == h {
                let p = y * w + x;
                d[p] = d[p].min(1);
            }
        }
    }
    // Two raster passes of the 8-neighbour chamfer (all steps cost 1).
    for y in 0..h {
        for x in 0..w {
            let p = y * w + x;
            let mut v = d[p];
            if x > 0 {
                v = v.min(d[p - 1] + 1);
            }
            if y > 0 {
                v = v.min(d[p - w] + 1);
                if x > 0 {
                    v = v.min(d[p - w - 1] + 1);
                }
                if x + 1 < w {
                    v = v.min(d[p - w + 1] + 1);
                }
            }
            d[p] = v;
        }
    }
    for y in (0..h).rev() {
        for x in (0..w).rev() {
            let p = y * w + x;
            let mut v = d[p];
            if x + 1 < w {
                v = v.min(d[p + 1] + 1);
            }
            if y + 1 < h {
                v = v.min(d[p + w] + 1);
                if x + 1 < w {
                    v = v.min(d[p + w + 1] + 1);
                }
                if x > 0 {
                    v = v.min(d[p + w - 1] + 1);
                }
            }
            d[p] = v;
        }
    }
    d
}

/// Runs the fit over every unmasked pixel.
pub(crate) fn fit(input: &FitInput<'_>) -> FitOutput {
    let (w, h, c) = (input.width, input.height, input.channels);
    let grid = input.grid;
    let (nx, ny) = (grid.nx(), grid.ny());
    let nk = input.frames.len();
    let b = input.black_level;
    let gamma = 0.5 * (1.0 + b);
    let pixels = w * h;
    let sample = |k: usize, i: usize| -> f64 {
        let d = input
            .dark
            .and_then(|d| d.get(i))
            .map_or(0.0, |&v| f64::from(v));
        input
            .frames
            .get(k)
            .and_then(|f| f.get(i))
            .map_or(0.0, |&v| f64::from(v) - d)
    };
    // Channel-summed samples of one pixel, arranged on the grid.
    let grid_sums = |p: usize, m: &mut [f64]| {
        m.iter_mut().for_each(|v| *v = 0.0);
        for (k, &(i, j)) in grid.index.iter().enumerate() {
            let s: f64 = (0..c).map(|ch| sample(k, p * c + ch)).sum();
            m[i * ny + j] = s;
        }
    };

    // 1–2: the ESF from a subsample of the foreground.
    let fg: Vec<usize> = (0..pixels)
        .filter(|&p| !input.masked.get(p).copied().unwrap_or(true))
        .collect();
    let stride = fg.len().div_ceil(ESF_SAMPLE_PIXELS).max(1);
    let factors: Vec<(Vec<f64>, Vec<f64>, Rank1)> = fg
        .par_iter()
        .step_by(stride)
        .map(|&p| {
            let mut m = vec![0.0; nx * ny];
            grid_sums(p, &mut m);
            let (mut u, mut v) = (vec![0.0; nx], vec![0.0; ny]);
            let r = rank1(&m, nx, ny, &mut u, &mut v);
            (u, v, r)
        })
        .collect();
    // Binary frames first: there the ESF is a step sampled at one phase, so learning it from
    // the samples leaves bins it never saw (and, with them, a plateau that dips and a scale
    // a few per cent off: +13 % in direct on sharp 5 × 5 checkerboards).
    let binary_scatter = median_binary_scatter(&factors);
    let esf = learn_esf(&factors, grid);
    let esf_dip = esf.dip();
    let mut notes = Vec::new();
    let coverage_scale = if binary_scatter <= BINARY_MAX_SCATTER {
        tracing::info!(
            "fit: binary frames (median scatter {binary_scatter:.2} noise variances): coverage ±1"
        );
        CoverageScale::Binary
    } else if esf_dip > ESF_MAX_DIP {
        let why = format!(
            "fit: the learned edge spread function dips by {:.1} % inside a square (the samples \
             do not resolve the edge); coverage scaled by each pixel's extremes instead, as \
             max-min does",
            100.0 * esf_dip
        );
        tracing::warn!("{why}");
        notes.push(why);
        CoverageScale::Extremes
    } else {
        CoverageScale::EdgeModel
    };
    let tx = esf.templates(&grid.ox);
    let ty = esf.templates(&grid.oy);
    let level = input.settings.plateau_level;

    // 3–4: per pixel, coverage then the per-channel 2×2 solve.
    let n = pixels * c;
    let mut direct = vec![0.0f64; n];
    let mut global = vec![0.0f64; n];
    // Coverage x_k = b + (1 − b)·c_k of every fitted pixel (needed again by the refit).
    let mut x_of = vec![0.0f32; pixels * nk];
    let per_pixel: Vec<(bool, bool, f64)> = direct
        .par_chunks_mut(c)
        .zip(global.par_chunks_mut(c))
        .zip(x_of.par_chunks_mut(nk.max(1)))
        .enumerate()
        .map(|(p, ((dd, gg), xs))| {
            if input.masked.get(p).copied().unwrap_or(true) {
                return (false, true, f64::NAN);
            }
            let mut m = vec![0.0; nx * ny];
            grid_sums(p, &mut m);
            let (mut u, mut v) = (vec![0.0; nx], vec![0.0; ny]);
            let r1 = rank1(&m, nx, ny, &mut u, &mut v);
            let (mut un, mut vn) = (vec![0.0; nx], vec![0.0; ny]);
            let (plateau, held) = match coverage_scale {
                CoverageScale::EdgeModel => {
                    let fu = normalise_axis(&u, &grid.ox, &esf, &tx, (level, r1.noise), &mut un);
                    let fv = normalise_axis(&v, &grid.oy, &esf, &ty, (level, r1.noise), &mut vn);
                    if !fu.holds {
                        extremes_axis(&u, &mut un);
                    }
                    if !fv.holds {
                        extremes_axis(&v, &mut vn);
                    }
                    (fu.plateau && fv.plateau, fu.holds && fv.holds)
                }
                CoverageScale::Binary => {
                    binary_axis(&u, &mut un);
                    binary_axis(&v, &mut vn);
                    (true, true)
                }
                CoverageScale::Extremes => {
                    extremes_axis(&u, &mut un);
                    extremes_axis(&v, &mut vn);
                    (false, false)
                }
            };
            // Orientation: the lit pattern must make the pixel brighter.
            let mean = m.iter().sum::<f64>() / m.len().max(1) as f64;
            let mut corr = 0.0;
            for &(i, j) in &grid.index {
                corr += (m[i * ny + j] - mean) * un[i] * vn[j];
            }
            let flip = if corr < 0.0 { -1.0 } else { 1.0 };
            for (k, &(i, j)) in grid.index.iter().enumerate() {
                let cov = 0.5 * (1.0 + flip * un[i] * vn[j]);
                if let Some(x) = xs.get_mut(k) {
                    *x = (b + (1.0 - b) * cov) as f32;
                }
            }
            for ch in 0..c {
                let (gv, dv) = solve_pixel(input, p * c + ch, xs, gamma, None, &sample);
                dd[ch] = dv;
                gg[ch] = gv;
            }
            (plateau, held, r1.fraction)
        })
        .collect();

    // 5: the spatial prior on G, then D refitted with G fixed.
    let r = input.settings.global_smoothing_px;
    let eps_rel = input.settings.smoothing_eps;
    if r > 0 {
        let mask: Vec<f64> = (0..pixels)
            .map(|p| {
                if input.masked.get(p).copied().unwrap_or(true) {
                    0.0
                } else {
                    1.0
                }
            })
            .collect();
        // At the subject's outline the global light falls off over about one kernel width
        // while the white level only follows the outline's ramp, so the local linear model
        // fails there: the radius shrinks to the distance from the nearest masked pixel.
        let reach = distance_to_masked(&mask, w, h, r);
        for ch in 0..c {
            let gp: Vec<f64> = (0..pixels).map(|p| global[p * c + ch]).collect();
            let guide: Vec<f64> = (0..pixels)
                .map(|p| global[p * c + ch] + direct[p * c + ch])
                .collect();
            let by_radius: Vec<Vec<f64>> = (1..=r)
                .map(|rr| guided_filter(&gp, &guide, &mask, (w, h), rr, eps_rel))
                .collect();
            for p in 0..pixels {
                let rp = reach[p];
                if mask[p] > 0.0 && rp > 0 {
                    if let Some(g) = by_radius.get(rp - 1).and_then(|v| v.get(p)) {
                        global[p * c + ch] = *g;
                    }
                }
            }
        }
        direct
            .par_chunks_mut(c)
            .zip(global.par_chunks(c))
            .zip(x_of.par_chunks(nk.max(1)))
            .enumerate()
            .for_each(|(p, ((dd, gg), xs))| {
                if input.masked.get(p).copied().unwrap_or(true) {
                    return;
                }
                for ch in 0..c {
                    let (_, dv) = solve_pixel(input, p * c + ch, xs, gamma, Some(gg[ch]), &sample);
                    dd[ch] = dv;
                }
            });
    }

    let fitted: Vec<&(bool, bool, f64)> =
        per_pixel.iter().filter(|(_, _, r)| !r.is_nan()).collect();
    let fraction = |count: usize| {
        if fitted.is_empty() {
            0.0
        } else {
            count as f64 / fitted.len() as f64
        }
    };
    let plateau_fraction = fraction(fitted.iter().filter(|(p, _, _)| *p).count());
    let extremes_fraction = match coverage_scale {
        CoverageScale::EdgeModel => fraction(fitted.iter().filter(|(_, h, _)| !*h).count()),
        CoverageScale::Binary => 0.0,
        CoverageScale::Extremes => 1.0,
    };
    if coverage_scale == CoverageScale::EdgeModel && extremes_fraction > EXTREMES_NOTE_FRACTION {
        let why = format!(
            "fit: on {:.1} % of the pixels the samples do not follow the learned edge spread \
             function; their coverage was scaled by their extremes, as max-min does",
            100.0 * extremes_fraction
        );
        tracing::warn!("{why}");
        notes.push(why);
    }
    let mut residuals: Vec<f64> = fitted.iter().map(|(_, _, r)| *r).collect();
    residuals.sort_by(f64::total_cmp);
    let rank1_residual_median = residuals.get(residuals.len() / 2).copied().unwrap_or(0.0);

    let to_f32 = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let l_plus: Vec<f32> = direct
        .iter()
        .zip(&global)
        .map(|(d, g)| (d + gamma * g) as f32)
        .collect();
    let l_minus: Vec<f32> = direct
        .iter()
        .zip(&global)
        .map(|(d, g)| (b * d + gamma * g) as f32)
        .collect();
    FitOutput {
        direct: to_f32(&direct),
        global: to_f32(&global),
        l_plus,
        l_minus,
        stats: FitStats {
            grid: [nx, ny],
            period_px: grid.period_px,
            esf_rise_px: if coverage_scale == CoverageScale::Binary {
                0.0
            } else {
                esf.rise()
            },
            plateau_fraction,
            rank1_residual_median,
            global_smoothing_px: r,
            coverage_scale,
            extremes_fraction,
            binary_scatter,
            esf_dip,
        },
        notes,
    }
}

/// Weighted least squares of one pixel-channel `i`: (G, D), or D alone with G fixed.
///
/// With a noise model the weights come from the model's prediction of each sample (a first,
/// unweighted solve), not from the noisy sample itself: weighting by the observed value would
/// favour samples that happen to come out low and bias both components.
fn solve_pixel(
    input: &FitInput<'_>,
    i: usize,
    xs: &[f32],
    gamma: f64,
    fixed_global: Option<f64>,
    sample: &dyn Fn(usize, usize) -> f64,
) -> (f64, f64) {
    let b = input.black_level;
    let white = input.white.and_then(|wh| wh.get(i)).map(|&v| f64::from(v));
    let black = input.black.and_then(|bk| bk.get(i)).map(|&v| f64::from(v));
    // Rows (γ_k, x_k, v_k): the patterns, then white and black.
    let rows = xs
        .iter()
        .enumerate()
        .map(|(k, &x)| (gamma, f64::from(x), sample(k, i)))
        .chain(white.map(|v| (1.0, 1.0, v)))
        .chain(black.map(|v| (b, b, v)));
    let solve = |weights: Option<(f64, f64)>| -> (f64, f64) {
        let weight = |g: f64, x: f64| match (input.noise, weights) {
            (Some(nm), Some((gp, dp))) => {
                let s = nm.sigma_dn(g * gp + x * dp);
                1.0 / (s * s).max(1e-12)
            }
            _ => 1.0,
        };
        let (mut a11, mut a12, mut a22, mut b1, mut b2) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for (g, x, v) in rows.clone() {
            let wt = weight(g, x);
            match fixed_global {
                Some(gf) => {
                    a22 += wt * x * x;
                    b2 += wt * x * (v - g * gf);
                }
                None => {
                    a11 += wt * g * g;
                    a12 += wt * g * x;
                    a22 += wt * x * x;
                    b1 += wt * g * v;
                    b2 += wt * x * v;
                }
            }
        }
        match fixed_global {
            Some(gf) => (gf, if a22 > 0.0 { b2 / a22 } else { 0.0 }),
            None => {
                let det = a11 * a22 - a12 * a12;
                if det.abs() <= 1e-12 * (a11 * a22).abs().max(1e-300) {
                    // The coverage did not vary (no modulation): all light is one component.
                    return (if a11 > 0.0 { b1 / a11 } else { 0.0 }, 0.0);
                }
                ((a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det)
            }
        }
    };
    let first = solve(None);
    if input.noise.is_some() {
        solve(Some(first))
    } else {
        first
    }
}

#[cfg(test)]
mod tests {
    use super::super::testgen::*;
    use super::super::*;

    const SQUARE: f64 = 8.0;
    const SHIFTS: usize = 4;

    /// The `testgen` checkerboards (x inner, y outer, step 2s/shifts, pattern at `u + shift`)
    /// with their geometry in the `pattern` convention (`u − offset`).
    fn checker_roles() -> Vec<FrameRole> {
        let step = (2.0 * SQUARE) as u32 / SHIFTS as u32;
        let period = 2 * SQUARE as u32;
        let mut roles = Vec::new();
        for j in 0..SHIFTS as u32 {
            for i in 0..SHIFTS as u32 {
                roles.push(FrameRole::Checker(CheckerShift {
                    square_px: SQUARE as u32,
                    offset_px: [(period - i * step) % period, (period - j * step) % period],
                }));
            }
        }
        roles
    }

    fn separate(
        scene: &Scene,
        frames: &[Image],
        roles: &[FrameRole],
        cap: &Capture,
        settings: SeparationSettings,
        rng: &mut SynthRng,
    ) -> Separation {
        let mut sep = Separator::new(scene.width, scene.height, scene.channels, settings).unwrap();
        sep.push(&white(scene, cap, rng), FrameRole::White, "white")
            .unwrap();
        sep.push(&black(scene, cap, rng), FrameRole::Black, "black")
            .unwrap();
        for (k, (f, r)) in frames.iter().zip(roles).enumerate() {
            sep.push(f, *r, &format!("hf{k}")).unwrap();
        }
        sep.finish().unwrap()
    }

    fn fit_settings(smoothing_px: usize) -> SeparationSettings {
        SeparationSettings {
            estimator: EstimatorKind::Fit,
            black_level: BlackLevel::Given(0.05),
            background_threshold: 0.0,
            fit: FitSettings {
                global_smoothing_px: smoothing_px,
                ..FitSettings::default()
            },
            ..SeparationSettings::default()
        }
    }

    /// A scene whose global component varies slowly, as light transported over millimetres does.
    fn smooth_scene(width: usize, height: usize, rng: &mut SynthRng) -> Scene {
        let mut scene = Scene::random(width, height, 3, (400.0, 1500.0), (0.0, 1.0), rng);
        for (i, lg) in scene.lg.iter_mut().enumerate() {
            let p = i / 3;
            let (x, y) = ((p % width) as f64, (p / width) as f64);
            *lg = 1500.0 + 400.0 * (x / 23.0).sin() + 300.0 * (y / 17.0).cos();
        }
        scene
    }

    #[test]
    fn partially_lit_samples_are_modelled_exactly_without_noise() {
        let mut rng = SynthRng::new(7);
        let (w, h) = (48, 40);
        let scene = Scene::random(w, h, 3, (100.0, 1500.0), (100.0, 3000.0), &mut rng);
        let cap = Capture {
            alpha: 0.5,
            b: 0.05,
            noise_rel: 0.0,
            dark_dn: 0.0,
        };
        // A box blur of ±1 px: most samples are partially lit.
        let cov = checkerboards(w, h, SQUARE, SHIFTS, 1.0);
        let frames = pattern_frames(&scene, &cov, &cap, &mut rng);
        let out = separate(
            &scene,
            &frames,
            &checker_roles(),
            &cap,
            fit_settings(0),
            &mut rng,
        );
        assert_eq!(out.estimator, EstimatorKind::Fit);
        let stats = out.stats.fit.clone().unwrap();
        assert_eq!(stats.grid, [SHIFTS, SHIFTS]);
        assert!(stats.plateau_fraction > 0.99, "{stats:?}");
        let keep = |_| true;
        let ed = rel_rmse(&out.direct, &scene.ld, keep);
        let eg = rel_rmse(&out.global, &scene.lg, keep);
        assert!(ed < 2e-3 && eg < 2e-3, "direct {ed}, global {eg}");
    }

    #[test]
    fn beats_max_min_on_noisy_partially_lit_frames() {
        let mut rng = SynthRng::new(11);
        let (w, h) = (64, 48);
        let scene = smooth_scene(w, h, &mut rng);
        let cap = Capture {
            alpha: 0.5,
            b: 0.05,
            noise_rel: 0.01,
            dark_dn: 0.0,
        };
        let cov = checkerboards(w, h, SQUARE, SHIFTS, 1.0);
        let frames = pattern_frames(&scene, &cov, &cap, &mut rng);
        let roles = checker_roles();
        let err = |s: SeparationSettings, rng: &mut SynthRng| {
            let out = separate(&scene, &frames, &roles, &cap, s, rng);
            // Away from the image border, where the smoothing window is cut.
            let keep = |i: usize| {
                let p = i / 3;
                let (x, y) = (p % w, p / w);
                (4..w - 4).contains(&x) && (4..h - 4).contains(&y)
            };
            (
                rel_rmse(&out.direct, &scene.ld, keep),
                rel_rmse(&out.global, &scene.lg, keep),
            )
        };
        let max_min = SeparationSettings {
            estimator: EstimatorKind::MaxMin,
            ..fit_settings(0)
        };
        let (dm, gm) = err(max_min, &mut rng);
        let (d0, g0) = err(fit_settings(0), &mut rng);
        let (d4, g4) = err(fit_settings(4), &mut rng);
        // On this scene (independent random direct per channel, 4 × 4 shifts) the coverage
        // model gains less than on the simulated rig (docs/bench.md), but it must gain.
        assert!(d0 < 0.9 * dm, "max-min {dm} {gm}, fit {d0} {g0}");
        assert!(
            d4 < d0 && g4 < g0,
            "unsmoothed {d0} {g0}, smoothed {d4} {g4}"
        );
    }

    #[test]
    fn frames_without_a_full_grid_fall_back_to_classify() {
        let mut rng = SynthRng::new(3);
        let (w, h) = (32, 16);
        let scene = Scene::random(w, h, 1, (100.0, 1500.0), (100.0, 1500.0), &mut rng);
        let cap = Capture {
            alpha: 0.5,
            b: 0.05,
            noise_rel: 0.0,
            dark_dn: 0.0,
        };
        let cov = checkerboards(w, h, SQUARE, SHIFTS, 0.0);
        let frames = pattern_frames(&scene, &cov, &cap, &mut rng);
        let full = checker_roles();
        let plain = vec![FrameRole::HighFrequency { lit_fraction: 0.5 }; full.len()];
        let mut repeated = full.clone();
        repeated[1] = repeated[0];
        for (roles, why) in [
            (plain, "no checkerboard geometry"),
            (repeated, "two frames show the checkerboard at offset"),
        ] {
            let out = separate(&scene, &frames, &roles, &cap, fit_settings(0), &mut rng);
            assert_eq!(out.estimator, EstimatorKind::Classify);
            assert_eq!(out.stats.estimator, EstimatorKind::Classify);
            assert!(out.stats.fit.is_none());
            assert!(
                out.stats.notes.iter().any(|n| n.contains(why)),
                "{:?}",
                out.stats.notes
            );
        }
        // Too few offsets along an axis.
        let few: Vec<Option<CheckerShift>> = (0..4)
            .map(|k| {
                Some(CheckerShift {
                    square_px: 8,
                    offset_px: [k % 2 * 4, k / 2 * 4],
                })
            })
            .collect();
        let err = super::Grid::new(&few).err().unwrap();
        assert!(err.contains("at least 3"), "{err}");
    }

    /// The shipped `nayar-checker` offsets (the 5 × 5 grid of 8 px squares).
    const NAYAR_OFFSETS: [f64; 5] = [0.0, 3.0, 6.0, 10.0, 13.0];

    fn nayar_roles() -> Vec<FrameRole> {
        let mut roles = Vec::new();
        for &oy in &NAYAR_OFFSETS {
            for &ox in &NAYAR_OFFSETS {
                roles.push(FrameRole::Checker(CheckerShift {
                    square_px: 8,
                    offset_px: [ox as u32, oy as u32],
                }));
            }
        }
        roles
    }

    /// The issue's scene: direct 0.30, global 0.39 everywhere (in DN × 1000).
    fn uniform_scene(w: usize, h: usize, c: usize) -> Scene {
        Scene {
            width: w,
            height: h,
            channels: c,
            ld: vec![300.0; w * h * c],
            lg: vec![390.0; w * h * c],
        }
    }

    /// α = ½, no dark offset.
    fn capture(b: f64, noise_rel: f64) -> Capture {
        Capture {
            alpha: 0.5,
            b,
            noise_rel,
            dark_dn: 0.0,
        }
    }

    fn nayar_separation(
        scene: &Scene,
        blur: f64,
        cap: &Capture,
        estimator: EstimatorKind,
        rng: &mut SynthRng,
    ) -> Separation {
        let cov = checker_grid(
            scene.width,
            scene.height,
            SQUARE,
            &NAYAR_OFFSETS,
            &NAYAR_OFFSETS,
            blur,
        );
        let frames = pattern_frames(scene, &cov, cap, rng);
        let settings = SeparationSettings {
            estimator,
            black_level: BlackLevel::Given(cap.b),
            ..fit_settings(4)
        };
        separate(scene, &frames, &nayar_roles(), cap, settings, rng)
    }

    fn worst_rel(est: &Image, truth: &[f64]) -> f64 {
        est.data()
            .iter()
            .zip(truth)
            .map(|(&e, &t)| (f64::from(e) - t).abs() / t)
            .fold(0.0, f64::max)
    }

    /// Regression: on sharp frames (every sample fully lit or dark, camera pixels on the
    /// projector grid, as the loopback rig captures) the learned ESF never saw the bins
    /// between the sample phases, its plateau dipped below the plateau level, and the
    /// fallback scale put direct at 0.322–0.366 (truth 0.30) with nothing flagged.
    #[test]
    fn sharp_checkerboards_are_exact() {
        for (b, c) in [(0.0, 1), (0.05, 3)] {
            let mut rng = SynthRng::new(5);
            let scene = uniform_scene(64, 48, c);
            let cap = capture(b, 0.0);
            let out = nayar_separation(&scene, 0.0, &cap, EstimatorKind::Fit, &mut rng);
            let stats = out.stats.fit.clone().unwrap();
            assert_eq!(stats.coverage_scale, CoverageScale::Binary, "{stats:?}");
            let (ed, eg) = (
                worst_rel(&out.direct, &scene.ld),
                worst_rel(&out.global, &scene.lg),
            );
            assert!(ed < 1e-5 && eg < 1e-5, "b {b}: direct {ed}, global {eg}");
        }
        // A random scene (direct and global independent per sample): still exact.
        let mut rng = SynthRng::new(9);
        let scene = Scene::random(48, 40, 3, (100.0, 1500.0), (100.0, 3000.0), &mut rng);
        let cap = capture(0.02, 0.0);
        let cov = checker_grid(48, 40, SQUARE, &NAYAR_OFFSETS, &NAYAR_OFFSETS, 0.0);
        let frames = pattern_frames(&scene, &cov, &cap, &mut rng);
        let settings = SeparationSettings {
            black_level: BlackLevel::Given(0.02),
            ..fit_settings(0)
        };
        let out = separate(&scene, &frames, &nayar_roles(), &cap, settings, &mut rng);
        let ed = worst_rel(&out.direct, &scene.ld);
        let eg = worst_rel(&out.global, &scene.lg);
        assert!(ed < 1e-4 && eg < 1e-4, "direct {ed}, global {eg}");
    }

    /// With noise, sharp frames use every sample at its exact ±1 coverage: no max/min bias.
    #[test]
    fn sharp_noisy_checkerboards_beat_max_min_without_bias() {
        let scene = uniform_scene(64, 48, 3);
        let cap = capture(0.02, 0.01);
        let run = |estimator| {
            let mut rng = SynthRng::new(21);
            nayar_separation(&scene, 0.0, &cap, estimator, &mut rng)
        };
        let (fit, max_min) = (run(EstimatorKind::Fit), run(EstimatorKind::MaxMin));
        assert_eq!(
            fit.stats.fit.as_ref().map(|s| s.coverage_scale),
            Some(CoverageScale::Binary)
        );
        let keep = |_| true;
        let (ef, em) = (
            rel_rmse(&fit.direct, &scene.ld, keep),
            rel_rmse(&max_min.direct, &scene.ld, keep),
        );
        let mean = |im: &Image| {
            im.data().iter().map(|&v| f64::from(v)).sum::<f64>() / im.data().len() as f64
        };
        let bias = mean(&fit.direct) / 300.0 - 1.0;
        assert!(ef < 0.5 * em, "fit {ef}, max-min {em}");
        assert!(bias.abs() < 2e-3, "direct bias {bias}");
    }

    /// Slightly blurred frames on the projector grid: the ESF is sampled at a few phases only.
    /// Every pixel whose normalised coverage does not span [−1, 1] is scaled by its extremes
    /// (exact without noise, since the shift set puts every point on both plateaus), and the
    /// fraction is reported.
    #[test]
    fn unresolved_edges_fall_back_to_the_extremes_and_say_so() {
        for blur in [0.25, 0.5, 1.0, 1.5] {
            let mut rng = SynthRng::new(5);
            let scene = uniform_scene(64, 48, 1);
            let cap = capture(0.0, 0.0);
            let out = nayar_separation(&scene, blur, &cap, EstimatorKind::Fit, &mut rng);
            let stats = out.stats.fit.clone().unwrap();
            let ed = worst_rel(&out.direct, &scene.ld);
            let eg = worst_rel(&out.global, &scene.lg);
            assert!(ed < 1e-4 && eg < 1e-4, "blur {blur}: {ed} {eg} {stats:?}");
            if stats.extremes_fraction > 0.01 {
                assert!(
                    out.stats.notes.iter().any(|n| n.contains("extremes")),
                    "blur {blur}: {:?}",
                    out.stats.notes
                );
            }
        }
    }

    #[test]
    fn distance_to_masked_is_the_chessboard_distance() {
        let (w, h) = (7, 5);
        let mut mask = vec![1.0; w * h];
        mask[2 * w + 3] = 0.0;
        let d = super::distance_to_masked(&mask, w, h, 9);
        assert_eq!(d[2 * w + 3], 0);
        assert_eq!(d[w + 2], 1);
        assert_eq!(d[2 * w], 1, "border");
        assert_eq!(d[2 * w + 1], 2);
        assert_eq!(d[2 * w + 2], 1);
    }
}
