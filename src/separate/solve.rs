//! Per-pixel estimators: the 2×2 black-level system, the sinusoid offset/amplitude inversion and
//! the lit/unlit sample classification.

use super::settings::NoiseModel;

/// Nayar's model with lit fraction α and black level b, solved for (Ld, Lg):
///
/// ```text
/// L+ = Ld + (α + b(1−α)) Lg
/// L− = b Ld + (1 − α + αb) Lg          det = (1−α)(1−b²)
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct TwoByTwo {
    /// α + b(1−α): global weight in L+.
    g_plus: f64,
    /// 1 − α + αb: global weight in L−.
    g_minus: f64,
    b: f64,
    det: f64,
}

impl TwoByTwo {
    /// `alpha` in (0, 1) and `b` in [0, 1) make the determinant positive.
    pub(crate) fn new(alpha: f64, b: f64) -> Self {
        Self {
            g_plus: alpha + b * (1.0 - alpha),
            g_minus: 1.0 - alpha + alpha * b,
            b,
            det: (1.0 - alpha) * (1.0 - b * b),
        }
    }

    /// (Ld, Lg) from (L+, L−).
    #[inline(always)]
    pub(crate) fn solve(&self, l_plus: f64, l_minus: f64) -> (f64, f64) {
        let ld = (self.g_minus * l_plus - self.g_plus * l_minus) / self.det;
        let lg = (l_minus - self.b * l_plus) / self.det;
        (ld, lg)
    }

    /// (L+, L−) from (Ld, Lg): the forward model, for tests and QA.
    #[cfg(test)]
    pub(crate) fn forward(&self, ld: f64, lg: f64) -> (f64, f64) {
        (ld + self.g_plus * lg, self.b * ld + self.g_minus * lg)
    }
}

/// Sinusoid inversion. A pattern `p = ½(1 + cos(φ − θ))` shown with black level b gives
/// `I(θ) = A + B cos(φ − θ)` with `A = (1+b)(Ld+Lg)/2` and `B = (1−b) Ld / 2`, so
/// `Ld = 2B/(1−b)` and `Lg = 2A/(1+b) − Ld` (b = 0: Ld = 2B, Lg = 2(A − B)).
#[inline]
pub(crate) fn sinusoid_solve(offset: f64, amplitude: f64, b: f64) -> (f64, f64) {
    let ld = 2.0 * amplitude / (1.0 - b);
    let lg = 2.0 * offset / (1.0 + b) - ld;
    (ld, lg)
}

/// Tuning of [`classify`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ClassifyParams {
    pub(crate) guard_fraction: f64,
    pub(crate) reject_sigma: f64,
    pub(crate) noise: Option<NoiseModel>,
}

/// Class means of one pixel-channel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Classes {
    pub(crate) l_plus: f64,
    pub(crate) l_minus: f64,
    /// Samples that entered a class mean (the rest were ambiguous or rejected).
    pub(crate) used: usize,
}

/// Consistency constant: σ ≈ 1.4826 · MAD for Gaussian noise.
const MAD_TO_SIGMA: f64 = 1.482_602_218_505_602;

/// Without a noise model the symmetric trim around the class median uses this multiple of
/// `reject_sigma` (3σ at the default): the MAD-based σ is itself uncertain.
const NO_MODEL_REJECT_FACTOR: f64 = 1.5;

/// Classes smaller than this borrow the pooled noise estimate of both classes: a MAD of fewer
/// samples is too noisy to set a rejection threshold.
const MIN_CLASS_FOR_OWN_MAD: usize = 5;

/// Estimates L+ and L− of one pixel-channel from all its samples (dark-subtracted).
///
/// 1. Guard band: with the sample max M and min m, samples ≥ mid + g·(M−m) are lit, samples
///    ≤ mid − g·(M−m) unlit, the rest (half-lit by blur) are dropped.
/// 2. With a noise model (σ at each class's extreme), the plateau: the fully lit samples form the top plateau of the lit class, and a camera pixel
///    that straddles a blurred square edge gives samples anywhere below it. Starting from the
///    class extreme, the estimate is the mean of the samples no more than `reject_sigma`·σ on
///    the partial side of it (none are dropped on the far side: those are noise, and dropping
///    them is what biases max/min), iterated to a fixed point. Fully lit samples are kept
///    unless they fall more than `reject_sigma`·σ below the plateau; partial samples are kept
///    only when within that of it, so both biases are a small fraction of σ.
/// 3. Without one: class centres are the upper median of the lit class and the lower median of
///    the unlit class, σ = 1.4826·MAD of each class, and each class is averaged over the samples
///    within 1.5·`reject_sigma`·σ of its centre. Good when partially lit samples are few (sharp
///    optics); with many (the simulated rig's blur) it is biased low by a few per cent, so give
///    the camera's noise model when there is one.
///
/// `lit` and `unlit` are scratch buffers (cleared here) so that the caller can reuse them.
pub(crate) fn classify(
    samples: &[f32],
    params: &ClassifyParams,
    lit: &mut Vec<f32>,
    unlit: &mut Vec<f32>,
) -> Classes {
    lit.clear();
    unlit.clear();
    let (mut hi, mut lo) = (f32::NEG_INFINITY, f32::INFINITY);
    for &s in samples {
        hi = hi.max(s);
        lo = lo.min(s);
    }
    if samples.is_empty() {
        return Classes {
            l_plus: 0.0,
            l_minus: 0.0,
            used: 0,
        };
    }
    let (hi64, lo64) = (f64::from(hi), f64::from(lo));
    let mid = 0.5 * (hi64 + lo64);
    let guard = params.guard_fraction * (hi64 - lo64);
    for &s in samples {
        let v = f64::from(s);
        if v >= mid + guard {
            lit.push(s);
        }
        if v <= mid - guard {
            unlit.push(s);
        }
    }
    lit.sort_unstable_by(f32::total_cmp);
    unlit.sort_unstable_by(f32::total_cmp);
    // The max is always lit and the min always unlit (guard < ½), so neither class is empty.
    // Below this the threshold is lost in f32 rounding of the samples themselves.
    let floor = 8.0 * f64::from(f32::EPSILON) * hi64.abs().max(lo64.abs()).max(f64::MIN_POSITIVE);
    let (mp, np, mm, nm) = match params.noise {
        Some(n) => {
            let (mp, np) = plateau_mean(
                lit,
                hi64,
                (params.reject_sigma * n.sigma_dn(hi64)).max(floor),
                1.0,
            );
            let (mm, nm) = plateau_mean(
                unlit,
                lo64,
                (params.reject_sigma * n.sigma_dn(lo64)).max(floor),
                -1.0,
            );
            (mp, np, mm, nm)
        }
        None => {
            // Without a noise model: a robust centre (the one-sided medians lean away from the
            // partially lit samples), σ from the class MAD, and a symmetric trimmed mean.
            let c_plus = f64::from(lit.get(lit.len() / 2).copied().unwrap_or(hi));
            let c_minus = f64::from(
                unlit
                    .get(unlit.len().saturating_sub(1) / 2)
                    .copied()
                    .unwrap_or(lo),
            );
            let mad_p = mad(lit, c_plus);
            let mad_m = mad(unlit, c_minus);
            let pooled = if lit.len() < MIN_CLASS_FOR_OWN_MAD || unlit.len() < MIN_CLASS_FOR_OWN_MAD
            {
                pooled_mad(lit, c_plus, unlit, c_minus)
            } else {
                0.0
            };
            let own = |m: f64, n: usize| if n < MIN_CLASS_FOR_OWN_MAD { pooled } else { m };
            let reject = NO_MODEL_REJECT_FACTOR * params.reject_sigma;
            let s_plus = MAD_TO_SIGMA * own(mad_p, lit.len());
            let s_minus = MAD_TO_SIGMA * own(mad_m, unlit.len());
            let (mp, np) = trimmed_mean(lit, c_plus, (reject * s_plus).max(floor));
            let (mm, nm) = trimmed_mean(unlit, c_minus, (reject * s_minus).max(floor));
            (mp, np, mm, nm)
        }
    };
    Classes {
        l_plus: mp,
        l_minus: mm,
        used: np + nm,
    }
}

/// Mean of the samples within `half_width` of `centre`.
fn trimmed_mean(class: &[f32], centre: f64, half_width: f64) -> (f64, usize) {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for &s in class {
        let v = f64::from(s);
        if (v - centre).abs() <= half_width {
            sum += v;
            n += 1;
        }
    }
    if n == 0 {
        (centre, 0)
    } else {
        (sum / n as f64, n)
    }
}

/// Fixed point of "mean of the samples within `depth` of the estimate on the partial side":
/// `side` = +1 for the lit plateau (partials lie below), −1 for the unlit one (partials above).
fn plateau_mean(class: &[f32], start: f64, depth: f64, side: f64) -> (f64, usize) {
    let mut centre = start;
    let mut used = 0usize;
    // Each pass can only move the window by less than `depth`; a few passes reach the fixed
    // point for any realistic class (the loop stops early once membership is stable).
    for _ in 0..8 {
        let (mut sum, mut n) = (0.0f64, 0usize);
        for &s in class {
            let v = f64::from(s);
            if side * (v - centre) >= -depth {
                sum += v;
                n += 1;
            }
        }
        if n == 0 {
            return (centre, used);
        }
        let next = sum / n as f64;
        let stable = n == used;
        centre = next;
        used = n;
        if stable {
            break;
        }
    }
    (centre, used)
}

/// Median absolute deviation from `centre` (upper median of the deviations).
fn mad(class: &[f32], centre: f64) -> f64 {
    let mut dev: Vec<f64> = class
        .iter()
        .map(|&s| (f64::from(s) - centre).abs())
        .collect();
    dev.sort_unstable_by(f64::total_cmp);
    dev.get(dev.len() / 2).copied().unwrap_or(0.0)
}

/// MAD over both classes, each around its own centre.
fn pooled_mad(lit: &[f32], c_plus: f64, unlit: &[f32], c_minus: f64) -> f64 {
    let mut dev: Vec<f64> = lit
        .iter()
        .map(|&s| (f64::from(s) - c_plus).abs())
        .chain(unlit.iter().map(|&s| (f64::from(s) - c_minus).abs()))
        .collect();
    dev.sort_unstable_by(f64::total_cmp);
    dev.get(dev.len() / 2).copied().unwrap_or(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn two_by_two_inverts_forward(
            alpha in 0.05f64..0.95, b in 0.0f64..0.5, ld in 0.0f64..10.0, lg in 0.0f64..10.0
        ) {
            let s = TwoByTwo::new(alpha, b);
            let (lp, lm) = s.forward(ld, lg);
            let (ld2, lg2) = s.solve(lp, lm);
            prop_assert!((ld2 - ld).abs() < 1e-9 * (1.0 + ld + lg));
            prop_assert!((lg2 - lg).abs() < 1e-9 * (1.0 + ld + lg));
            // Closure: L+ + L− = (1 + b)(Ld + Lg) for every α.
            prop_assert!((lp + lm - (1.0 + b) * (ld + lg)).abs() < 1e-9 * (1.0 + ld + lg));
        }
    }

    #[test]
    fn half_alpha_matches_nayar_closed_form() {
        let b = 0.1;
        let s = TwoByTwo::new(0.5, b);
        let (lp, lm) = (3.0, 1.2);
        let (ld, lg) = s.solve(lp, lm);
        assert!((ld - (lp - lm) / (1.0 - b)).abs() < 1e-12);
        assert!((lg - 2.0 * (lm - b * lp) / (1.0 - b * b)).abs() < 1e-12);
    }

    #[test]
    fn sinusoid_solve_b_zero_is_two_b() {
        let (ld, lg) = sinusoid_solve(3.0, 1.0, 0.0);
        assert!((ld - 2.0).abs() < 1e-12 && (lg - 4.0).abs() < 1e-12);
        // With b: A = (1+b)(Ld+Lg)/2, B = (1−b)Ld/2.
        let (b, ld0, lg0) = (0.2, 1.5, 2.5);
        let (ld, lg) = sinusoid_solve((1.0 + b) * (ld0 + lg0) / 2.0, (1.0 - b) * ld0 / 2.0, b);
        assert!((ld - ld0).abs() < 1e-12 && (lg - lg0).abs() < 1e-12);
    }

    fn params() -> ClassifyParams {
        ClassifyParams {
            guard_fraction: 0.25,
            reject_sigma: 3.0,
            noise: None,
        }
    }

    #[test]
    fn classify_is_exact_on_two_levels_and_rejects_partials() {
        let mut s = vec![5.0f32; 10];
        s.extend([1.0f32; 12]);
        // Partially lit samples: one in the guard band, two just inside the classes.
        s.extend([3.0, 4.6, 1.3]);
        let (mut a, mut b) = (Vec::new(), Vec::new());
        let c = classify(&s, &params(), &mut a, &mut b);
        assert_eq!(c.l_plus, 5.0);
        assert_eq!(c.l_minus, 1.0);
        assert_eq!(c.used, 22);
    }

    #[test]
    fn classify_uses_noise_model_threshold() {
        // σ = 1 from the model: 4.6 is within 3σ of 5 and is kept, the MAD (0) would drop it.
        let mut s = vec![5.0f32; 10];
        s.extend([1.0f32; 10]);
        s.push(4.6);
        let p = ClassifyParams {
            noise: Some(NoiseModel {
                gain_dn_per_electron: 0.0,
                read_noise_dn: 1.0,
            }),
            ..params()
        };
        let (mut a, mut b) = (Vec::new(), Vec::new());
        let c = classify(&s, &p, &mut a, &mut b);
        assert!((c.l_plus - (50.0 + 4.6) / 11.0).abs() < 1e-6);
        let c = classify(&s, &params(), &mut a, &mut b);
        assert_eq!(c.l_plus, 5.0);
    }

    #[test]
    fn classify_flat_pixel_gives_equal_levels() {
        let s = vec![2.5f32; 9];
        let (mut a, mut b) = (Vec::new(), Vec::new());
        let c = classify(&s, &params(), &mut a, &mut b);
        assert_eq!((c.l_plus, c.l_minus), (2.5, 2.5));
    }
}
