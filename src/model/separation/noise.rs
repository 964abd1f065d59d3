//! What camera noise does to a max/min separation's split (`docs/fit.md`, "The noise's
//! max/min bias").
//!
//! The maximum of n noisy samples is biased up and the minimum down (`separation.md`: by about
//! k(n)·σ each when the n samples are equal), so a max/min separation of noisy frames calls
//! more light direct than the noise-free split the refinement models
//! ([`SeparationResponse::sampled`]): on the simulated phantom R_direct read 0.4–0.9 % high at
//! the default noise, and the layers moved with it. How much depends on how many shifts come
//! close to each pixel's extremes, which is a property of the pattern, the shifts, the blur and
//! the kernel, so it is computed from the same field the sampled split uses:
//!
//! - at a grid of positions over one period (32 × 32 for the checker, 512 for stripes), every
//!   shift's value of the blurred pattern's field F(u) = K̂(0)/2 + Σ c_mn·B̂K̂(k_mn)·cos(2πmu_x)
//!   cos(2πnu_y) (the parent module's series, each order (m, n) separately), lit by a projector
//!   whose unlit pixels emit b: v = b·K̂(0) + (1 − b)·F, in DN (× `dn_per_unit_reflectance`);
//! - the noise of each value σ² = gain·v + read² + q (q: the ADC's rounding, 1/12 DN²);
//! - E(max) and E(min) of the independent Gaussians by quadrature of the maximum's
//!   distribution, E(max) = t₀ + ∫_{t₀}^{t₁}(1 − Π_i Φ((t − v_i)/σ_i))dt over
//!   [max(v_i − 8σ_i), max(v_i + 8σ_i)] (Simpson, 128 intervals: 1/8 σ steps at worst);
//! - the separation's formulas (fill ½): ΔD = (β₊ + β₋)/(1 − b), ΔG = −2(β₋ + bβ₊)/(1 − b²)
//!   with β₊ = E(max) − max, β₋ = min − E(min) (the noise-free extremes over the same shifts),
//!   averaged over the positions and divided by the DN scale.
//!
//! The result is what the noise adds to the *expected* split: subtracting it from the measured
//! totals leaves the noise-free split the refinement models. It ignores correlations between
//! frames (each frame's noise is independent) and the spread of the DN scale across the region
//! (the flat field), and takes the kernel as the medium's everywhere (no texture).

use super::{cos_table, sigma_odd, PatternKind, SeparationResponse};
use crate::model::error::{InputError, ModelError};
use serde::Serialize;
use std::f64::consts::PI;

/// One cosine term of the blurred pattern's field: coef·K̂(k)·cos(2πm·u_x)·cos(2πn·u_y).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct FieldTerm {
    m: usize,
    n: usize,
    k_per_mm: f64,
    /// The pattern's amplitude times the blur's transform at k.
    coef: f64,
}

/// The field's terms for `kind` at fundamental `w` (1/mm), harmonics to `m_max` (the radius
/// √(m² + n²) for the checker), blurred by `blur_hat`.
pub(super) fn field_terms(
    kind: PatternKind,
    w: f64,
    m_max: usize,
    blur_hat: &dyn Fn(f64) -> f64,
) -> Vec<FieldTerm> {
    let mut out = Vec::new();
    match kind {
        PatternKind::Sinusoid => out.push(FieldTerm {
            m: 1,
            n: 0,
            k_per_mm: w,
            coef: 0.5 * blur_hat(w),
        }),
        PatternKind::Stripes => {
            for m in (1..=m_max).step_by(2) {
                let k = w * m as f64;
                out.push(FieldTerm {
                    m,
                    n: 0,
                    k_per_mm: k,
                    coef: 2.0 / PI * sigma_odd(m) / m as f64 * blur_hat(k),
                });
            }
        }
        PatternKind::Checker => {
            for m in (1..=m_max).step_by(2) {
                for n in (1..=m_max).step_by(2) {
                    let r = ((m * m + n * n) as f64).sqrt();
                    if r > m_max as f64 {
                        break;
                    }
                    let k = w * r;
                    out.push(FieldTerm {
                        m,
                        n,
                        k_per_mm: k,
                        coef: 8.0 / (PI * PI) * sigma_odd(m) * sigma_odd(n) / (m * n) as f64
                            * blur_hat(k),
                    });
                }
            }
        }
    }
    out
}

/// The camera noise of a max/min separation's frames and the scale that turns the split's
/// units (reflectance) into the camera's DN.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SplitNoise {
    /// DN per unit reflectance in the separation's frames (dark-subtracted): the white
    /// reference's response scaled to the separation's exposure, divided by its reflectance.
    pub dn_per_unit_reflectance: f64,
    /// DN per photo-electron: the shot-noise slope of the variance.
    pub gain_dn_per_electron: f64,
    /// Read noise, DN.
    pub read_noise_dn: f64,
    /// The ADC's rounding, DN² (1/12 for a camera that rounds to whole DN).
    pub quantisation_var_dn2: f64,
    /// The projector's black level b (unlit pixels emit b times the lit level).
    pub black_level: f64,
}

impl SplitNoise {
    /// Refuses a scale that is not positive, negative or non-finite noise terms, and a black
    /// level outside [0, 1).
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |name: &'static str, value: f64, why: &'static str| {
            Err(ModelError::from(InputError::Rejected { name, value, why }))
        };
        if !(self.dn_per_unit_reflectance.is_finite() && self.dn_per_unit_reflectance > 0.0) {
            return bad(
                "dn_per_unit_reflectance",
                self.dn_per_unit_reflectance,
                "the DN scale must be finite and > 0",
            );
        }
        for (name, v) in [
            ("gain_dn_per_electron", self.gain_dn_per_electron),
            ("read_noise_dn", self.read_noise_dn),
            ("quantisation_var_dn2", self.quantisation_var_dn2),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(name, v, "noise terms must be finite and >= 0");
            }
        }
        if !(self.black_level.is_finite() && (0.0..1.0).contains(&self.black_level)) {
            return bad("black_level", self.black_level, "must be in [0, 1)");
        }
        Ok(())
    }

    fn sigma_dn(&self, v_dn: f64) -> f64 {
        (self.gain_dn_per_electron * v_dn.max(0.0)
            + self.read_noise_dn * self.read_noise_dn
            + self.quantisation_var_dn2)
            .sqrt()
    }
}

/// The simulated camera's default noise (gain 0.24 DN/e⁻, 3 e⁻ read noise, rounding) at
/// `dn_per_unit_reflectance`, with a 2 % black level: the tests' camera.
#[cfg(test)]
pub(crate) fn test_camera(dn_per_unit_reflectance: f64) -> SplitNoise {
    SplitNoise {
        dn_per_unit_reflectance,
        gain_dn_per_electron: 0.24,
        read_noise_dn: 0.72,
        quantisation_var_dn2: 1.0 / 12.0,
        black_level: 0.02,
    }
}

/// The noise's expected change of the split (reflectance): the measured totals minus these are
/// the noise-free split.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SplitBias {
    /// E(D) − D.
    pub direct: f64,
    /// E(G) − G.
    pub global: f64,
    /// Mean over positions of E(max) − max, DN.
    pub max_dn: f64,
    /// Mean over positions of min − E(min), DN.
    pub min_dn: f64,
}

/// Positions per period and axis for the checker's bias.
pub const NOISE_POSITIONS_2D: usize = 32;

/// Positions per period for stripes' bias.
pub const NOISE_POSITIONS_1D: usize = 512;

/// Relative size below which a field term is dropped (of K̂(0)).
const TERM_CUTOFF: f64 = 1e-12;

impl SeparationResponse {
    /// The expected change that camera noise makes to this sampled max/min split of a kernel
    /// given by its Hankel transform `kernel_hat` (module notes). `None` for the ideal split
    /// (it has no shifts) and for the sinusoid, whose N-phase estimate is linear in the frames
    /// and so not biased by zero-mean noise.
    pub fn noise_bias(
        &self,
        kernel_hat: impl Fn(f64) -> f64,
        noise: &SplitNoise,
    ) -> Result<Option<SplitBias>, ModelError> {
        noise.validate()?;
        let Some(s) = &self.sampled else {
            return Ok(None);
        };
        if self.kind == PatternKind::Sinusoid {
            return Ok(None);
        }
        let k0 = kernel_hat(0.0);
        let terms: Vec<(usize, usize, f64)> = s
            .field
            .iter()
            .map(|t| (t.m, t.n, t.coef * kernel_hat(t.k_per_mm)))
            .filter(|t| t.2.abs() > TERM_CUTOFF * k0.abs())
            .collect();
        let m_max = terms.iter().map(|t| t.0.max(t.1)).max().unwrap_or(1);
        let b = noise.black_level;
        let scale = noise.dn_per_unit_reflectance;
        let positions: Vec<[f64; 2]> = match self.kind {
            PatternKind::Checker => {
                let g = NOISE_POSITIONS_2D;
                (0..g * g)
                    .map(|i| {
                        [
                            ((i % g) as f64 + 0.5) / g as f64,
                            ((i / g) as f64 + 0.5) / g as f64,
                        ]
                    })
                    .collect()
            }
            _ => (0..NOISE_POSITIONS_1D)
                .map(|i| [(i as f64 + 0.5) / NOISE_POSITIONS_1D as f64, 0.0])
                .collect(),
        };
        let checker = self.kind == PatternKind::Checker;
        // Stripes' terms have n = 0, so cy = cos(0) = 1 serves them unchanged.
        let (mut cx, mut cy) = (vec![0.0; m_max + 1], vec![1.0; m_max + 1]);
        let n_shift = s.offsets.len();
        let (mut v, mut sd) = (vec![0.0; n_shift], vec![0.0; n_shift]);
        let (mut sum_max, mut sum_min) = (0.0, 0.0);
        for x in &positions {
            for (i, o) in s.offsets.iter().enumerate() {
                cos_table(x[0] - o[0], m_max, &mut cx);
                if checker {
                    cos_table(x[1] - o[1], m_max, &mut cy);
                }
                let mut f = 0.5 * k0;
                for &(m, n, c) in &terms {
                    f += c * cx[m] * cy[n];
                }
                v[i] = scale * (b * k0 + (1.0 - b) * f);
                sd[i] = noise.sigma_dn(v[i]);
            }
            let hi = v.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b));
            let lo = v.iter().fold(f64::INFINITY, |a, &b| a.min(b));
            sum_max += expected_max(&v, &sd) - hi;
            for x in v.iter_mut() {
                *x = -*x;
            }
            sum_min += expected_max(&v, &sd) - (-lo);
        }
        let np = positions.len() as f64;
        let (beta_max, beta_min) = (sum_max / np, sum_min / np);
        Ok(Some(SplitBias {
            direct: (beta_max + beta_min) / (1.0 - b) / scale,
            global: -2.0 * (beta_min + b * beta_max) / (1.0 - b * b) / scale,
            max_dn: beta_max,
            min_dn: beta_min,
        }))
    }
}

/// Φ(z), the standard normal distribution function (relative error < 1.2e-7: the Chebyshev
/// erfc of Numerical Recipes, 6.2).
fn normal_cdf(z: f64) -> f64 {
    let x = -z / std::f64::consts::SQRT_2;
    let ax = x.abs();
    let t = 1.0 / (1.0 + 0.5 * ax);
    let poly = -ax * ax - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let erfc = t * poly.exp();
    let erfc = if x >= 0.0 { erfc } else { 2.0 - erfc };
    0.5 * erfc
}

/// E(max_i(v_i + σ_i·Z_i)) for independent standard normal Z_i (module notes). A σ of 0 is a
/// step.
pub(crate) fn expected_max(v: &[f64], sd: &[f64]) -> f64 {
    let reach = 8.0;
    let lo = v
        .iter()
        .zip(sd)
        .fold(f64::NEG_INFINITY, |a, (&v, &s)| a.max(v - reach * s));
    let hi = v
        .iter()
        .zip(sd)
        .fold(f64::NEG_INFINITY, |a, (&v, &s)| a.max(v + reach * s));
    if hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater) {
        return lo;
    }
    // Values whose reach ends below `lo` have Φ = 1 over the whole range.
    let live: Vec<(f64, f64)> = v
        .iter()
        .zip(sd)
        .filter(|(&v, &s)| v + reach * s > lo)
        .map(|(&v, &s)| (v, s))
        .collect();
    let cdf = |t: f64| -> f64 {
        live.iter()
            .map(|&(v, s)| {
                if s > 0.0 {
                    normal_cdf((t - v) / s)
                } else if t >= v {
                    1.0
                } else {
                    0.0
                }
            })
            .product()
    };
    let n = 128;
    let h = (hi - lo) / n as f64;
    let mut sum = 0.0;
    for j in 0..=n {
        let w = if j == 0 || j == n {
            1.0
        } else if j % 2 == 1 {
            4.0
        } else {
            2.0
        };
        sum += w * (1.0 - cdf(lo + h * j as f64));
    }
    lo + sum * h / 3.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::separation::SampledGeometry;
    use crate::sim::rng::Rng;

    #[test]
    fn normal_cdf_matches_known_values() {
        for (z, want) in [
            (0.0, 0.5),
            (1.0, 0.841_344_746_068_543),
            (-1.0, 0.158_655_253_931_457),
            (2.5, 0.993_790_334_674_224),
            (-3.0, 0.001_349_898_031_630),
        ] {
            let got = normal_cdf(z);
            assert!(
                ((got - want) / want).abs() < 2e-7,
                "Φ({z}) = {got}, want {want}"
            );
        }
    }

    #[test]
    fn expected_max_of_equal_normals_is_the_order_statistic() {
        // E[max of n standard normals]: 2: 1/√π, 3: 3/(2√π), 5: 1.162964.
        for (n, want) in [
            (2usize, 1.0 / PI.sqrt()),
            (3, 1.5 / PI.sqrt()),
            (5, 1.162_964_473_640_85),
        ] {
            let got = expected_max(&vec![10.0; n], &vec![1.0; n]) - 10.0;
            assert!((got - want).abs() < 1e-6, "n {n}: {got} vs {want}");
        }
        // One value far above the rest: no bias; a σ of 0 is a step.
        assert!((expected_max(&[0.0, 100.0], &[1.0, 1.0]) - 100.0).abs() < 1e-5);
        assert_eq!(expected_max(&[1.0, 2.0], &[0.0, 0.0]), 2.0);
    }

    fn gaussian_blur(sigma_mm: f64) -> impl Fn(f64) -> f64 {
        move |k| (-0.5 * (k * sigma_mm).powi(2)).exp()
    }

    /// A kernel with a local part and a spread part (K̂(0) = 0.5): like skin's.
    fn kernel(k: f64) -> f64 {
        0.12 / (1.0 + (0.15 * k).powi(2)).powf(1.5) + 0.38 / (1.0 + (1.2 * k).powi(2)).powf(1.5)
    }

    /// The predicted bias against max/min of simulated noisy frames at the same positions.
    #[test]
    fn predicted_bias_matches_noisy_max_min() {
        let offsets = SeparationResponse::equal_offsets(PatternKind::Checker, 5);
        let geo = SampledGeometry::new(PatternKind::Checker, 1.6, &offsets).unwrap();
        let resp = geo.blurred(gaussian_blur(0.08)).unwrap();
        let noise = test_camera(1500.0);
        let bias = resp.noise_bias(kernel, &noise).unwrap().unwrap();
        // Monte Carlo over the same positions and field: the field from the same terms.
        let s = resp.sampled.as_ref().unwrap();
        let k0 = kernel(0.0);
        let m_max = s.field.iter().map(|t| t.m.max(t.n)).max().unwrap();
        let (mut cx, mut cy) = (vec![0.0; m_max + 1], vec![0.0; m_max + 1]);
        let mut rng = Rng::from_seed(7);
        let b = noise.black_level;
        let g = NOISE_POSITIONS_2D;
        let (mut d_noisy, mut d_clean) = (0.0, 0.0);
        let trials = 200;
        for i in 0..g * g {
            let x = [
                ((i % g) as f64 + 0.5) / g as f64,
                ((i / g) as f64 + 0.5) / g as f64,
            ];
            let vals: Vec<f64> = offsets
                .iter()
                .map(|o| {
                    cos_table(x[0] - o[0], m_max, &mut cx);
                    cos_table(x[1] - o[1], m_max, &mut cy);
                    let f = 0.5 * k0
                        + s.field
                            .iter()
                            .map(|t| t.coef * kernel(t.k_per_mm) * cx[t.m] * cy[t.n])
                            .sum::<f64>();
                    noise.dn_per_unit_reflectance * (b * k0 + (1.0 - b) * f)
                })
                .collect();
            let hi = vals.iter().fold(f64::MIN, |a, &v| a.max(v));
            let lo = vals.iter().fold(f64::MAX, |a, &v| a.min(v));
            d_clean += (hi - lo) / (1.0 - b);
            for _ in 0..trials {
                let (mut h, mut l) = (f64::MIN, f64::MAX);
                for &v in &vals {
                    let z = rng.normal();
                    let y = v + noise.sigma_dn(v) * z;
                    h = h.max(y);
                    l = l.min(y);
                }
                d_noisy += (h - l) / (1.0 - b) / trials as f64;
            }
        }
        let np = (g * g) as f64;
        let mc = (d_noisy - d_clean) / np / noise.dn_per_unit_reflectance;
        // The Monte Carlo's own error: σ_D/√(positions × trials) ≈ 1.3σ/√204800.
        let sigma = noise.sigma_dn(0.3 * noise.dn_per_unit_reflectance);
        let mc_err = 1.3 * sigma / (np * trials as f64).sqrt() / noise.dn_per_unit_reflectance;
        assert!(
            (bias.direct - mc).abs() < 4.0 * mc_err,
            "predicted ΔD {:.3e}, Monte Carlo {mc:.3e} ± {mc_err:.1e}",
            bias.direct
        );
        // The noise-free extremes of the same field give the sampled split's D (the
        // distance rule it uses is exact away from near-ties).
        let d = resp.direct(kernel).0;
        let clean = d_clean / np / noise.dn_per_unit_reflectance;
        assert!(((clean - d) / d).abs() < 2e-3, "{clean} vs {d}");
        // Bias grows as the DN scale falls (relative noise grows); none for the ideal split.
        assert!(bias.direct > 0.0 && bias.global < 0.0);
        let dim = SplitNoise {
            dn_per_unit_reflectance: 300.0,
            ..noise
        };
        let more = resp.noise_bias(kernel, &dim).unwrap().unwrap();
        assert!(more.direct > 2.0 * bias.direct, "{more:?} vs {bias:?}");
        let ideal = SeparationResponse::new(PatternKind::Checker, 1.6).unwrap();
        assert_eq!(ideal.noise_bias(kernel, &noise).unwrap(), None);
    }

    #[test]
    fn bad_noise_is_refused() {
        let offsets = SeparationResponse::equal_offsets(PatternKind::Stripes, 8);
        let resp = SampledGeometry::new(PatternKind::Stripes, 1.0, &offsets)
            .unwrap()
            .blurred(|_| 1.0)
            .unwrap();
        let good = SplitNoise {
            dn_per_unit_reflectance: 1000.0,
            gain_dn_per_electron: 0.2,
            read_noise_dn: 1.0,
            quantisation_var_dn2: 0.0,
            black_level: 0.0,
        };
        assert!(resp.noise_bias(kernel, &good).unwrap().is_some());
        for bad in [
            SplitNoise {
                dn_per_unit_reflectance: 0.0,
                ..good
            },
            SplitNoise {
                read_noise_dn: f64::NAN,
                ..good
            },
            SplitNoise {
                black_level: 1.0,
                ..good
            },
        ] {
            assert!(resp.noise_bias(kernel, &bad).is_err(), "{bad:?}");
        }
    }
}
