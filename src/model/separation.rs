//! What an ideal max/min (Nayar) separation calls "direct" and "global" for translation-invariant
//! transport with a radial kernel K, given by its Hankel transform K̂(k) (`docs/models.md`,
//! "The separation response").
//!
//! With the pattern p ∈ {0, 1} of fill 1/2 written as p = (1 + s)/2 (s = ±1), the radiance at a
//! point is (K̂(0) + (K∗s)(x))/2; over a full shift grid the maximum minus the minimum is
//! D = max(K∗s) (for a kernel that is positive and decreasing in r the maximum is at the centre of
//! a lit cell, the minimum, −D, at the centre of a dark one), and G = 2·min = K̂(0) − D. The
//! square wave of period P centred on a lit cell is s1(x) = (4/π)Σ_{m odd} σ_m cos(2πmx/P)/m,
//! σ_m = (−1)^((m−1)/2), and ∫K(x, y)cos(ωx)cos(νy) = K̂(√(ω² + ν²)), so
//! - sinusoid (p = (1 + cos 2πx/P)/2): D = K̂(2π/P);
//! - stripes (s = s1(x)): D = (4/π) Σ_{m odd ≥ 1} σ_m K̂(2πm/P)/m;
//! - checker (s = s1(x)s1(y), squares P/2): D = (16/π²) Σ_{m,n odd ≥ 1} σ_mσ_n K̂(2π√(m²+n²)/P)/(mn).
//!
//! Limits: a delta kernel (K̂ ≡ c) gives D = c (Σσ_m/m = π/4); P → ∞ gives D → K̂(0); P → 0 gives
//! D → K̂(∞) = 0 for a kernel without a local part.
//!
//! The series are alternating with terms that shrink only like 1/m while 2πm/P is small against
//! the kernel's width (a wide period), so they are summed with the Cohen–Rodriguez Villegas–Zagier
//! acceleration (Algorithm 1, 2000) of [`CVZ_TERMS`] terms, nested for the checker (inner sum
//! over m for each n, outer over n). For a totally monotone term sequence its relative error is
//! below 2/5.83^n (≈ 1e-18 for n = 24); the diffusion kernels' sequences are smooth but not
//! provably totally monotone, so the error is also *estimated*, as the difference to the same
//! sum with [`CVZ_CHECK_TERMS`] terms, and reported in [`Split::error_estimate`]. Where the terms
//! fall below 1e-17 of the first within the budget, the plain partial sum is used instead (its
//! error is below the first omitted term by Leibniz's rule).
//!
//! **Sampled** ([`SeparationResponse::sampled`]): a rig shows the pattern at a few shifts only
//! (the default set: 5 × 5 offsets of a 16 px period), and its optics blur the image, so a
//! pixel's maximum is not the lit-cell centre's value. At a position x the maximum over the
//! shifts is taken at the shift s* that puts x nearest a lit-cell centre, the minimum at the one
//! nearest a dark-cell centre (s_*); the separation's D is the mean over x of
//! F(x − s*) − F(x − s_*), F the blurred field of the unshifted pattern. F is a cosine series in
//! the pattern's harmonics, so D = Σ_mn a_mn·B̂(k_mn)·K̂(k_mn)·w_mn with geometric weights
//! w_mn = mean_x[cos cos(x − s*) − cos cos(x − s_*)] (2 for continuous shifts, which gives the
//! series above), computed once on a grid of positions. Choosing the extremes by distance is
//! exact where one shift is clearly nearest and the field's level sets near the centre are round;
//! where two shifts nearly tie their values nearly tie too, so the error is of second order
//! (the blurred checker's level sets are rounded squares away from the centre; tested against
//! the true max/min of Gaussian fields: within 0.2 %, the sparse 3-shift set being the worst).
//! The mean of max + min is K̂(0) for *any* shift set: the minimum at x is the maximum
//! at x + (P/2, 0) (which swaps lit and dark cells) with F(u + P/2) = K̂(0) − F(u), and x is
//! uniform over the period; so only D needs weights, and direct + global = K̂(0) still.
//! Harmonics run to [`SAMPLED_MAX_K_PER_MM`]; the error estimate is the summed magnitude of the
//! terms in the last quarter of that range.

pub mod noise;

use super::convolved::LineSpread;
use super::error::{check_above, InputError, ModelError};
use std::f64::consts::PI;
use std::sync::Arc;

/// Terms of the accelerated alternating sums.
pub const CVZ_TERMS: usize = 24;

/// Terms of the cross-check that gives [`Split::error_estimate`].
pub const CVZ_CHECK_TERMS: usize = 16;

/// The projected pattern of the separation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PatternKind {
    /// Binary checkerboard of period P (squares P/2), fill 1/2.
    Checker,
    /// Binary stripes of period P (bars P/2), fill 1/2.
    Stripes,
    /// A sinusoid of period P, (1 + cos 2πx/P)/2.
    Sinusoid,
}

impl PatternKind {
    /// "checker", "stripes" or "sinusoid".
    pub fn name(self) -> &'static str {
        match self {
            PatternKind::Checker => "checker",
            PatternKind::Stripes => "stripes",
            PatternKind::Sinusoid => "sinusoid",
        }
    }
}

/// A max/min separation with one pattern at one period on the subject: ideal
/// ([`SeparationResponse::new`]: continuous shifts, no blur), or as a rig samples it
/// ([`SeparationResponse::sampled`]: the set's shifts and the optics' blur).
#[derive(Debug, Clone, PartialEq)]
pub struct SeparationResponse {
    kind: PatternKind,
    period_mm: f64,
    /// `None`: the ideal series; else the sampled separation's harmonic weights.
    sampled: Option<Arc<Sampled>>,
    /// The same D as one linear form in K̂ over distinct k, for [`SeparationResponse::direct_fast`].
    form: Arc<DirectForm>,
}

/// D = Σ weight_i·K̂(k_i) over distinct k_i in increasing order (harmonics of equal |k| merged),
/// with `tail_abs[i]` = Σ_{j ≥ i} |weight_j| for the early stop of
/// [`SeparationResponse::direct_fast`].
#[derive(Debug, Clone, PartialEq)]
struct DirectForm {
    k_per_mm: Vec<f64>,
    weight: Vec<f64>,
    tail_abs: Vec<f64>,
}

impl DirectForm {
    /// From (k, weight) terms in any order; terms of bitwise-equal k are merged.
    fn new(mut terms: Vec<(f64, f64)>) -> Self {
        terms.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (mut k_per_mm, mut weight) = (Vec::with_capacity(terms.len()), Vec::new());
        for (k, w) in terms {
            if k_per_mm.last() == Some(&k) {
                if let Some(last) = weight.last_mut() {
                    *last += w;
                }
            } else {
                k_per_mm.push(k);
                weight.push(w);
            }
        }
        let mut tail_abs = vec![0.0; weight.len() + 1];
        for i in (0..weight.len()).rev() {
            tail_abs[i] = tail_abs[i + 1] + weight[i].abs();
        }
        Self {
            k_per_mm,
            weight,
            tail_abs,
        }
    }

    /// The ideal series as a linear form: the CVZ sums' weights applied to the terms
    /// unconditionally (the accelerated sum without the early stop to the plain partial sum;
    /// the two differ by the weights' departure from ±1 times terms that are already tiny).
    fn ideal(kind: PatternKind, w: f64) -> Self {
        let c = weights(CVZ_TERMS);
        let odd = |j: usize| (2 * j + 1) as f64;
        let terms = match kind {
            PatternKind::Sinusoid => vec![(w, 1.0)],
            PatternKind::Stripes => (0..CVZ_TERMS)
                .map(|j| (w * odd(j), 4.0 / PI * c[j] / odd(j)))
                .collect(),
            PatternKind::Checker => {
                let mut t = Vec::with_capacity(CVZ_TERMS * CVZ_TERMS);
                for (jn, cn) in c.iter().enumerate() {
                    for (jm, cm) in c.iter().enumerate() {
                        let r2 = (2 * jm + 1) * (2 * jm + 1) + (2 * jn + 1) * (2 * jn + 1);
                        let a = 16.0 / (PI * PI) * cm / odd(jm) * cn / odd(jn);
                        t.push((w * (r2 as f64).sqrt(), a));
                    }
                }
                t
            }
        };
        Self::new(terms)
    }
}

/// Relative tolerance of the early stop of [`SeparationResponse::direct_fast`]: the terms not
/// evaluated are bounded by this fraction of |D|.
pub const DIRECT_TAIL_TOLERANCE: f64 = 1e-14;

/// The geometric part of a sampled separation (module notes, "Sampled"): the harmonics' weights
/// from the pattern, its period and the set's shifts, without the optics' blur. Building it is
/// the expensive step (a grid of positions × the shifts × the harmonics); a session builds it
/// once and blurs it per channel ([`SampledGeometry::blurred`]).
#[derive(Debug, Clone, PartialEq)]
pub struct SampledGeometry {
    kind: PatternKind,
    period_mm: f64,
    /// Unblurred weights.
    harmonics: Arc<[Harmonic]>,
    tail_from_per_mm: f64,
    /// The shifts (fractions of the period; their count is the set's) and the highest
    /// harmonic: the noise model ([`noise`]) needs every shift's value, not only the extremes'
    /// weights.
    offsets: Arc<[[f64; 2]]>,
    max_harmonic: usize,
}

/// One harmonic (or the merged harmonics of one spatial frequency) of a sampled separation:
/// D = Σ direct_weight·K̂(k).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Harmonic {
    k_per_mm: f64,
    direct_weight: f64,
}

#[derive(Debug, Clone, PartialEq)]
struct Sampled {
    harmonics: Vec<Harmonic>,
    /// Harmonics with k above this are the tail of the error estimate.
    tail_from_per_mm: f64,
    offsets: Arc<[[f64; 2]]>,
    /// The blurred pattern's cosine terms, each order (m, n) separately ([`noise`]).
    field: Vec<noise::FieldTerm>,
}

/// Least positions per period and axis at which a sampled checker's max/min is averaged; more
/// where the harmonics go higher (2·m_max + 2: the midpoint sums alias harmonic m onto
/// g − m, so g must exceed twice the highest).
pub const SAMPLED_POSITIONS_2D: usize = 96;

/// Positions per period at which sampled stripes' max/min is averaged.
pub const SAMPLED_POSITIONS_1D: usize = 4096;

/// A sampled separation's harmonics reach this spatial frequency (1/mm), or
/// [`SAMPLED_MAX_HARMONIC`], whichever is lower: diffusion kernels decay like e^{−z_s k}, and
/// z_s (the top layer's source depth, 1/σ't) is above 0.1 mm for skin, so K̂ has fallen below
/// e^{−30} of K̂(0) there.
pub const SAMPLED_MAX_K_PER_MM: f64 = 300.0;

/// The highest harmonic number (radius √(m² + n²) for the checker) of a sampled separation.
pub const SAMPLED_MAX_HARMONIC: usize = 127;

/// The split a separation assigns to a kernel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Split {
    /// The part called direct, D.
    pub direct: f64,
    /// The part called global, K̂(0) − D.
    pub global: f64,
    /// |D(n terms) − D(fewer terms)| of the accelerated sums (0 for the sinusoid and for plain
    /// partial sums whose first omitted term is below 1e-17 of the first).
    pub error_estimate: f64,
}

/// Weights c_k of the CVZ Algorithm 1: Σ_{k≥0}(−1)^k a_k ≈ Σ_{k<n} c_k a_k (signs included).
fn cvz_weights(n: usize) -> Vec<f64> {
    let nf = n as f64;
    let mut d = (3.0 + 8f64.sqrt()).powf(nf);
    d = 0.5 * (d + 1.0 / d);
    let mut b = -1.0;
    let mut c = -d;
    let mut w = Vec::with_capacity(n);
    for k in 0..n {
        let kf = k as f64;
        c = b - c;
        w.push(c / d);
        b = (kf + nf) * (kf - nf) * b / ((kf + 0.5) * (kf + 1.0));
    }
    w
}

fn weights(n: usize) -> &'static [f64] {
    use std::sync::OnceLock;
    static W: OnceLock<(Vec<f64>, Vec<f64>)> = OnceLock::new();
    let (a, b) = W.get_or_init(|| (cvz_weights(CVZ_TERMS), cvz_weights(CVZ_CHECK_TERMS)));
    if n == CVZ_TERMS {
        a
    } else {
        b
    }
}

/// Σ_{k≥0} (−1)^k a_k: (accelerated value, error estimate).
fn alternating(a: impl Fn(usize) -> f64) -> (f64, f64) {
    let terms: Vec<f64> = (0..CVZ_TERMS).map(&a).collect();
    let first = terms[0].abs();
    // Rapidly decaying terms: the partial sum is exact to the first omitted term.
    if let Some(stop) = terms.iter().position(|t| t.abs() <= 1e-17 * first) {
        let s = terms[..stop]
            .iter()
            .enumerate()
            .map(|(k, t)| if k % 2 == 0 { *t } else { -*t })
            .sum();
        return (s, terms[stop].abs());
    }
    let full: f64 = weights(CVZ_TERMS)
        .iter()
        .zip(&terms)
        .map(|(w, t)| w * t)
        .sum();
    let check: f64 = weights(CVZ_CHECK_TERMS)
        .iter()
        .zip(&terms)
        .map(|(w, t)| w * t)
        .sum();
    (full, (full - check).abs())
}

impl SeparationResponse {
    /// A pattern of `period_mm` (> 0, finite) on the subject.
    pub fn new(kind: PatternKind, period_mm: f64) -> Result<Self, ModelError> {
        let period_mm = check_above("period_mm", period_mm, 0.0, false)?;
        Ok(Self {
            kind,
            period_mm,
            sampled: None,
            form: Arc::new(DirectForm::ideal(kind, 2.0 * PI / period_mm)),
        })
    }

    /// The separation as a rig performs it (module notes, "Sampled"): the pattern shown at
    /// `offsets` only (fractions of the period, `[x, y]`; y is ignored for stripes), the image
    /// blurred by an isotropic PSF with transform `blur_hat` (1 at k = 0; the projector's and
    /// the camera's blur and the camera pixel), max and min taken over the shifts at every
    /// position and averaged over the period. For a sinusoid the N-phase estimate (N ≥ 3
    /// equally spaced phases) is exact, so only the blur enters.
    pub fn sampled(
        kind: PatternKind,
        period_mm: f64,
        offsets: &[[f64; 2]],
        blur_hat: impl Fn(f64) -> f64,
    ) -> Result<Self, ModelError> {
        SampledGeometry::new(kind, period_mm, offsets)?.blurred(blur_hat)
    }

    /// [`SeparationResponse::sampled`] blurred by the optics a measured line spread function
    /// implies ([`LineSpread::blur_transform`], the projected line's `line_width_mm` divided
    /// out), or unblurred without one.
    pub fn sampled_through(
        kind: PatternKind,
        period_mm: f64,
        offsets: &[[f64; 2]],
        lsf: Option<&LineSpread>,
        line_width_mm: f64,
    ) -> Result<Self, ModelError> {
        SampledGeometry::new(kind, period_mm, offsets)?.blurred_through(lsf, line_width_mm)
    }

    /// `n` equal steps of the period as shift offsets: an n × n grid for the checker, n steps
    /// along x otherwise.
    pub fn equal_offsets(kind: PatternKind, n: usize) -> Vec<[f64; 2]> {
        let f = |i: usize| i as f64 / n as f64;
        match kind {
            PatternKind::Checker => (0..n * n).map(|i| [f(i % n), f(i / n)]).collect(),
            _ => (0..n).map(|i| [f(i), 0.0]).collect(),
        }
    }

    /// Whether this is a sampled separation; its number of shifts.
    pub fn sampled_shifts(&self) -> Option<usize> {
        self.sampled.as_ref().map(|s| s.offsets.len())
    }

    /// The pattern.
    pub fn kind(&self) -> PatternKind {
        self.kind
    }

    /// The period on the subject, mm.
    pub fn period_mm(&self) -> f64 {
        self.period_mm
    }

    /// The pattern's fundamental angular frequency 2π/P (1/mm).
    pub fn fundamental_per_mm(&self) -> f64 {
        2.0 * PI / self.period_mm
    }

    /// The direct part D of a kernel given by its Hankel transform `kernel_hat` (k in 1/mm),
    /// with the error estimate of the series (see the module notes).
    pub fn direct(&self, kernel_hat: impl Fn(f64) -> f64) -> (f64, f64) {
        if let Some(s) = &self.sampled {
            let (mut d, mut tail) = (0.0, 0.0);
            for h in &s.harmonics {
                let t = h.direct_weight * kernel_hat(h.k_per_mm);
                d += t;
                if h.k_per_mm >= s.tail_from_per_mm {
                    tail += t.abs();
                }
            }
            return (d, tail);
        }
        let w = self.fundamental_per_mm();
        match self.kind {
            PatternKind::Sinusoid => (kernel_hat(w), 0.0),
            PatternKind::Stripes => {
                let (s, e) = alternating(|j| {
                    let m = (2 * j + 1) as f64;
                    kernel_hat(w * m) / m
                });
                (4.0 / PI * s, 4.0 / PI * e)
            }
            PatternKind::Checker => {
                // Inner errors accumulate into the outer sum with weights |c_k|/n ≤ 1.
                let inner_err = std::cell::Cell::new(0.0f64);
                let (s, e) = alternating(|jn| {
                    let n = (2 * jn + 1) as f64;
                    let (si, ei) = alternating(|jm| {
                        let m = (2 * jm + 1) as f64;
                        kernel_hat(w * m.hypot(n)) / m
                    });
                    inner_err.set(inner_err.get() + ei / n);
                    si / n
                });
                let c = 16.0 / (PI * PI);
                (c * s, c * (e + inner_err.get()))
            }
        }
    }

    /// D as [`SeparationResponse::direct`] gives it, for the refinement's many evaluations:
    /// harmonics of equal |k| evaluated once (K̂ is radial), in increasing k, and stopped once
    /// |K̂(k)| at the last k evaluated times the summed |weights| still to come is at most
    /// [`DIRECT_TAIL_TOLERANCE`]·|D|. The stop assumes |K̂| does not grow beyond that k, as
    /// for the diffusion kernels (their transforms fall like e^{−z k}; a kernel that does not
    /// fall, e.g. a delta, simply runs to the last harmonic). The ideal series are taken as one
    /// linear form (the CVZ weights always applied), which departs from [`Self::direct`]'s
    /// early switch to the plain partial sum by far less than the tolerance. No error estimate.
    pub fn direct_fast(&self, mut kernel_hat: impl FnMut(f64) -> f64) -> f64 {
        let f = &self.form;
        let mut d = 0.0;
        for (i, (&k, &w)) in f.k_per_mm.iter().zip(&f.weight).enumerate() {
            let v = kernel_hat(k);
            d += w * v;
            if v.abs() * f.tail_abs[i + 1] <= DIRECT_TAIL_TOLERANCE * d.abs() {
                break;
            }
        }
        d
    }

    /// Direct and global parts of a kernel: D and K̂(0) − D.
    pub fn split(&self, kernel_hat: impl Fn(f64) -> f64) -> Split {
        let (direct, error_estimate) = self.direct(&kernel_hat);
        Split {
            direct,
            global: kernel_hat(0.0) - direct,
            error_estimate,
        }
    }
}

impl SampledGeometry {
    /// The weights of [`SeparationResponse::sampled`] for `kind` at `period_mm` (> 0, finite)
    /// shown at `offsets` (fractions of the period, `[x, y]`; at least one, finite; at least 3
    /// phases for the sinusoid), before any blur.
    pub fn new(
        kind: PatternKind,
        period_mm: f64,
        offsets: &[[f64; 2]],
    ) -> Result<Self, ModelError> {
        let period_mm = check_above("period_mm", period_mm, 0.0, false)?;
        if offsets.is_empty() {
            return Err(InputError::Rejected {
                name: "offsets",
                value: 0.0,
                why: "a sampled separation needs at least one shift",
            }
            .into());
        }
        if let Some(o) = offsets.iter().flatten().find(|o| !o.is_finite()) {
            return Err(InputError::Rejected {
                name: "offsets",
                value: *o,
                why: "shift offsets must be finite fractions of the period",
            }
            .into());
        }
        if kind == PatternKind::Sinusoid && offsets.len() < 3 {
            return Err(InputError::Rejected {
                name: "offsets",
                value: offsets.len() as f64,
                why: "an N-phase sinusoid separation needs at least 3 phases",
            }
            .into());
        }
        let w = 2.0 * PI / period_mm;
        let max_harmonic =
            ((SAMPLED_MAX_K_PER_MM / w).floor() as usize).clamp(1, SAMPLED_MAX_HARMONIC);
        let harmonics = match kind {
            PatternKind::Sinusoid => vec![Harmonic {
                k_per_mm: w,
                direct_weight: 1.0,
            }],
            PatternKind::Stripes => stripes_harmonics(offsets, w, max_harmonic),
            PatternKind::Checker => checker_harmonics(offsets, w, max_harmonic),
        };
        Ok(Self {
            kind,
            period_mm,
            harmonics: harmonics.into(),
            tail_from_per_mm: 0.75 * w * max_harmonic as f64,
            offsets: offsets.into(),
            max_harmonic,
        })
    }

    /// The pattern.
    pub fn kind(&self) -> PatternKind {
        self.kind
    }

    /// The period on the subject, mm.
    pub fn period_mm(&self) -> f64 {
        self.period_mm
    }

    /// The number of shifts.
    pub fn shifts(&self) -> usize {
        self.offsets.len()
    }

    /// The separation with the image blurred by an isotropic PSF with transform `blur_hat`
    /// (1 at k = 0, finite at every harmonic): [`SeparationResponse::sampled`]. Cheap: one
    /// `blur_hat` evaluation and one product per harmonic.
    pub fn blurred(&self, blur_hat: impl Fn(f64) -> f64) -> Result<SeparationResponse, ModelError> {
        let b0 = blur_hat(0.0);
        if !(b0.is_finite() && (b0 - 1.0).abs() < 1e-6) {
            return Err(InputError::Rejected {
                name: "blur_hat(0)",
                value: b0,
                why: "the blur must conserve light (its transform is 1 at k = 0)",
            }
            .into());
        }
        let mut harmonics = Vec::with_capacity(self.harmonics.len());
        for h in self.harmonics.iter() {
            let b = blur_hat(h.k_per_mm);
            if !b.is_finite() {
                return Err(InputError::Rejected {
                    name: "blur_hat",
                    value: h.k_per_mm,
                    why: "the blur's transform is not finite at this k (1/mm)",
                }
                .into());
            }
            harmonics.push(Harmonic {
                direct_weight: h.direct_weight * b,
                ..*h
            });
        }
        let form = DirectForm::new(
            harmonics
                .iter()
                .map(|h| (h.k_per_mm, h.direct_weight))
                .collect(),
        );
        Ok(SeparationResponse {
            kind: self.kind,
            period_mm: self.period_mm,
            sampled: Some(Arc::new(Sampled {
                harmonics,
                tail_from_per_mm: self.tail_from_per_mm,
                offsets: self.offsets.clone(),
                field: noise::field_terms(
                    self.kind,
                    2.0 * PI / self.period_mm,
                    self.max_harmonic,
                    &blur_hat,
                ),
            })),
            form: Arc::new(form),
        })
    }

    /// [`SampledGeometry::blurred`] by the optics a measured line spread function implies
    /// ([`LineSpread::blur_transform`], the projected line's `line_width_mm` divided out), or
    /// unblurred without one: [`SeparationResponse::sampled_through`].
    pub fn blurred_through(
        &self,
        lsf: Option<&LineSpread>,
        line_width_mm: f64,
    ) -> Result<SeparationResponse, ModelError> {
        match lsf {
            Some(l) => self.blurred(|k| l.blur_transform(k, line_width_mm)),
            None => self.blurred(|_| 1.0),
        }
    }
}

/// σ_m = (−1)^((m−1)/2) for odd m.
fn sigma_odd(m: usize) -> f64 {
    if (m / 2).is_multiple_of(2) {
        1.0
    } else {
        -1.0
    }
}

/// Periodic distance of a fraction of the period to 0.
fn wrap(u: f64) -> f64 {
    let f = u - u.round();
    f.abs()
}

/// cos(2πm·u) for m = 0..=m_max by the Chebyshev recurrence.
fn cos_table(u: f64, m_max: usize, out: &mut [f64]) {
    let c1 = (2.0 * PI * u).cos();
    out[0] = 1.0;
    if m_max >= 1 {
        out[1] = c1;
    }
    for m in 2..=m_max {
        out[m] = 2.0 * c1 * out[m - 1] - out[m - 2];
    }
}

/// Stripes (bars P/2, centred on a lit bar at u = 0): at each position the shift that puts it
/// nearest a lit centre gives the maximum, nearest a dark centre (u = ½) the minimum. With
/// F(u) = K̂(0)/2 + (2/π)Σ_{m odd} σ_m K̂(mω)cos(2πmu)/m, D = mean(F(u*) − F(u_*)).
fn stripes_harmonics(offsets: &[[f64; 2]], w: f64, m_max: usize) -> Vec<Harmonic> {
    let n = SAMPLED_POSITIONS_1D;
    let mut dw = vec![0.0f64; m_max + 1];
    let (mut ca, mut cb) = (vec![0.0; m_max + 1], vec![0.0; m_max + 1]);
    for i in 0..n {
        let x = (i as f64 + 0.5) / n as f64;
        let (ulit, udark) = extremes_1d(x, offsets);
        cos_table(ulit, m_max, &mut ca);
        cos_table(udark, m_max, &mut cb);
        for m in (1..=m_max).step_by(2) {
            dw[m] += ca[m] - cb[m];
        }
    }
    (1..=m_max)
        .step_by(2)
        .map(|m| {
            let a = 2.0 / PI * sigma_odd(m) / m as f64 / n as f64;
            Harmonic {
                k_per_mm: w * m as f64,
                direct_weight: a * dw[m],
            }
        })
        .collect()
}

/// (x − s*, x − s_*): the position relative to the pattern shifted by the offset that puts it
/// nearest a lit centre, and by the one nearest a dark centre (first wins a tie).
fn extremes_1d(x: f64, offsets: &[[f64; 2]]) -> (f64, f64) {
    let (mut best_lit, mut best_dark) = ((f64::MAX, 0.0), (f64::MAX, 0.0));
    for o in offsets {
        let u = x - o[0];
        let dl = wrap(u);
        let dd = wrap(u - 0.5);
        if dl < best_lit.0 {
            best_lit = (dl, u);
        }
        if dd < best_dark.0 {
            best_dark = (dd, u);
        }
    }
    (best_lit.1, best_dark.1)
}

/// Checker (squares P/2, lit centres at (0, 0) and (½, ½), dark at (½, 0) and (0, ½)): as
/// [`stripes_harmonics`] with Euclidean distances, F(u) = K̂(0)/2 +
/// (8/π²)Σ_{m,n odd} σ_mσ_n K̂(ω√(m² + n²))cos(2πmu_x)cos(2πnu_y)/(mn), harmonics inside the
/// disc √(m² + n²) ≤ `m_max`, (m, n) and (n, m) merged.
fn checker_harmonics(offsets: &[[f64; 2]], w: f64, m_max: usize) -> Vec<Harmonic> {
    let g = SAMPLED_POSITIONS_2D.max(2 * m_max + 2);
    let odd: Vec<usize> = (1..=m_max).step_by(2).collect();
    let no = odd.len();
    // Σ over positions of cos(2πm u*_x)cos(2πn u*_y) − the same at the minimum: rank-1
    // updates over odd m, n.
    let mut dw = vec![0.0f64; no * no];
    let mut tabs = [
        vec![0.0; m_max + 1],
        vec![0.0; m_max + 1],
        vec![0.0; m_max + 1],
        vec![0.0; m_max + 1],
    ];
    let (mut ax, mut ay, mut bx, mut by) =
        (vec![0.0; no], vec![0.0; no], vec![0.0; no], vec![0.0; no]);
    // disc[j]: one past the last l with √(m_j² + m_l²) ≤ m_max.
    let disc: Vec<usize> = odd
        .iter()
        .map(|&m| {
            odd.iter()
                .position(|&n| ((m * m + n * n) as f64).sqrt() > m_max as f64)
                .unwrap_or(no)
        })
        .collect();
    for iy in 0..g {
        for ix in 0..g {
            let x = [(ix as f64 + 0.5) / g as f64, (iy as f64 + 0.5) / g as f64];
            let (lit, dark) = extremes_2d(x, offsets);
            for (t, u) in tabs.iter_mut().zip([lit[0], lit[1], dark[0], dark[1]]) {
                cos_table(u, m_max, t);
            }
            for (j, &m) in odd.iter().enumerate() {
                ax[j] = tabs[0][m];
                ay[j] = tabs[1][m];
                bx[j] = tabs[2][m];
                by[j] = tabs[3][m];
            }
            // Only (m, n) inside the disc with n ≥ m are kept: both orders go into (j, l).
            for j in 0..no {
                let row = j * no;
                let (axj, ayj, bxj, byj) = (ax[j], ay[j], bx[j], by[j]);
                for l in j..disc[j] {
                    dw[row + l] += axj * ay[l] + ax[l] * ayj - bxj * by[l] - bx[l] * byj;
                }
            }
        }
    }
    let npos = (g * g) as f64;
    let mut out = Vec::new();
    for (j, &m) in odd.iter().enumerate() {
        for (l, &n) in odd.iter().enumerate().skip(j) {
            let r2 = (m * m + n * n) as f64;
            if r2.sqrt() > m_max as f64 {
                break;
            }
            let a = 8.0 / (PI * PI) * sigma_odd(m) * sigma_odd(n) / (m * n) as f64 / npos;
            // The diagonal got both orders of the same term.
            let d = if l == j {
                0.5 * dw[j * no + l]
            } else {
                dw[j * no + l]
            };
            out.push(Harmonic {
                k_per_mm: w * r2.sqrt(),
                direct_weight: a * d,
            });
        }
    }
    out
}

/// [`extremes_1d`] for the checker.
fn extremes_2d(x: [f64; 2], offsets: &[[f64; 2]]) -> ([f64; 2], [f64; 2]) {
    let (mut best_lit, mut best_dark) = ((f64::MAX, [0.0; 2]), (f64::MAX, [0.0; 2]));
    for o in offsets {
        let u = [x[0] - o[0], x[1] - o[1]];
        let d = |cx: f64, cy: f64| wrap(u[0] - cx).hypot(wrap(u[1] - cy));
        let dl = d(0.0, 0.0).min(d(0.5, 0.5));
        let dd = d(0.5, 0.0).min(d(0.0, 0.5));
        if dl < best_lit.0 {
            best_lit = (dl, u);
        }
        if dd < best_dark.0 {
            best_dark = (dd, u);
        }
    }
    (best_lit.1, best_dark.1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn gaussian_hat(sigma_mm: f64) -> impl Fn(f64) -> f64 {
        move |k| (-0.5 * (k * sigma_mm).powi(2)).exp()
    }

    /// Brute force: the rasterised pattern convolved with the Gaussian kernel K(r) =
    /// e^{−r²/2σ²}/(2πσ²) (separable), max minus min over a shift grid of the cell.
    fn brute_force(kind: PatternKind, period: f64, sigma: f64) -> f64 {
        // The separable Gaussian makes the 2D convolution a product of 1D ones. Midpoint rule
        // with dx = P/8000 on a window of whole periods covering ±8σ: every jump of the square
        // wave (at odd multiples of P/4, shifted by multiples of P/32) falls on a cell edge, so
        // the rule is exact for the steps and O(dx²) for the Gaussian.
        let g1 = |x: f64| (-0.5 * (x / sigma).powi(2)).exp() / (sigma * (2.0 * PI).sqrt());
        let s1 = |u: f64| {
            // u in quarter periods, an odd number of half cells from a jump.
            if (u.rem_euclid(4.0) - 2.0).abs() > 1.0 {
                1.0
            } else {
                -1.0
            }
        };
        let periods = (8.0 * sigma / period).ceil() + 1.0;
        let per_quarter = 2000usize;
        let dx = period / (4 * per_quarter) as f64;
        let n = (2.0 * periods * 4.0) as usize * per_quarter;
        let conv = |shift_quarters: f64| -> f64 {
            (0..n)
                .map(|i| {
                    let x = -periods * period + (i as f64 + 0.5) * dx;
                    g1(x) * s1(shift_quarters - x / (0.25 * period)) * dx
                })
                .sum()
        };
        // Shift grid (even, so both cell centres are on it): the extremes are searched, not
        // assumed at the centres.
        let shifts = 32;
        let vals: Vec<f64> = (0..shifts)
            .map(|i| conv(4.0 * i as f64 / shifts as f64))
            .collect();
        let (mx, mn) = vals
            .iter()
            .fold((f64::MIN, f64::MAX), |(a, b), &v| (a.max(v), b.min(v)));
        let d1 = 0.5 * (mx - mn);
        match kind {
            PatternKind::Stripes => d1,
            PatternKind::Checker => d1 * d1,
            PatternKind::Sinusoid => unreachable!(),
        }
    }

    #[test]
    fn gaussian_kernel_matches_a_rasterised_pattern() {
        for &(period, sigma) in &[(1.0, 0.1), (1.0, 0.3), (2.0, 0.2), (4.0, 0.1), (0.5, 0.2)] {
            for kind in [PatternKind::Stripes, PatternKind::Checker] {
                let r = SeparationResponse::new(kind, period).unwrap();
                let sp = r.split(gaussian_hat(sigma));
                let want = brute_force(kind, period, sigma);
                assert!(
                    (sp.direct - want).abs() < 2e-6,
                    "{kind:?} P {period} σ {sigma}: {} vs {want}",
                    sp.direct
                );
                assert!((sp.direct + sp.global - 1.0).abs() < 1e-15);
                assert!(sp.error_estimate < 1e-6, "{:e}", sp.error_estimate);
            }
        }
        // Sinusoid: closed form.
        let r = SeparationResponse::new(PatternKind::Sinusoid, 2.0).unwrap();
        let w: f64 = PI;
        assert_eq!(
            r.direct(gaussian_hat(0.2)).0,
            (-0.5 * (w * 0.2).powi(2)).exp()
        );
    }

    #[test]
    fn limits_delta_kernel_wide_and_fine_period() {
        for kind in [
            PatternKind::Checker,
            PatternKind::Stripes,
            PatternKind::Sinusoid,
        ] {
            // A delta kernel (K̂ ≡ 0.4) is all direct, at any period.
            for p in [0.01, 1.0, 100.0] {
                let r = SeparationResponse::new(kind, p).unwrap();
                let (d, e) = r.direct(|_| 0.4);
                assert!((d - 0.4).abs() < 1e-12, "{kind:?} P {p}: {d}");
                assert!(e < 1e-12);
            }
            // P ≫ width: D → K̂(0); P ≪ width: D → 0.
            let wide = SeparationResponse::new(kind, 1e4).unwrap();
            let (d, _) = wide.direct(gaussian_hat(0.2));
            assert!((d - 1.0).abs() < 1e-6, "{kind:?}: {d}");
            let fine = SeparationResponse::new(kind, 0.01).unwrap();
            let (d, _) = fine.direct(gaussian_hat(0.2));
            assert!(d.abs() < 1e-12, "{kind:?}: {d}");
        }
    }

    #[test]
    fn diffusion_like_kernel_agrees_with_a_long_plain_sum() {
        // K̂(k) = e^{−z√(k² + μ²)}·e^{zμ}: the dipole-like decay in k, wide relative to P.
        let (z, mu) = (0.05, 0.3);
        let f = |k: f64| (-z * (k.hypot(mu) - mu)).exp();
        for p in [0.5, 2.0, 10.0] {
            let w = 2.0 * PI / p;
            // Plain partial sum of the stripes series out to k·z = 60 (first omitted term e^{−60}).
            let mmax = (60.0 / (z * w)) as usize | 1;
            let mut plain = 0.0;
            let mut m = 1;
            while m <= mmax + 2 {
                let sgn = if (m / 2) % 2 == 0 { 1.0 } else { -1.0 };
                plain += sgn * f(w * m as f64) / m as f64;
                m += 2;
            }
            let r = SeparationResponse::new(PatternKind::Stripes, p).unwrap();
            let (d, e) = r.direct(f);
            assert!(((d - 4.0 / PI * plain) / d).abs() < 1e-4, "P {p}: {d}");
            assert!(e < 1e-6, "P {p}: estimate {e:e}");
        }
    }

    /// The shipped `nayar-checker` offsets (0, 3, 6, 10, 13 of 16 px), as fractions.
    fn nayar_offsets() -> Vec<[f64; 2]> {
        let o = [0.0, 3.0, 6.0, 10.0, 13.0];
        o.iter()
            .flat_map(|&y| o.iter().map(move |&x| [x / 16.0, y / 16.0]))
            .collect()
    }

    /// Brute force for a Gaussian kernel: the field of the checker is separable, F(u) =
    /// ½ + ½·g(u_x)·g(u_y) with g the Gaussian-blurred square wave (its Fourier series, to
    /// below 1e-15); the true max and min over the shifts at every position of a fine grid,
    /// averaged.
    fn brute_force_sampled(period: f64, sigma: f64, offsets: &[[f64; 2]]) -> (f64, f64) {
        let w = 2.0 * PI / period;
        let terms: Vec<(f64, f64)> = (0..200)
            .map(|j| {
                let m = (2 * j + 1) as f64;
                let a =
                    4.0 / PI * sigma_odd(2 * j + 1) / m * (-0.5 * (m * w * sigma).powi(2)).exp();
                (m * w, a)
            })
            .take_while(|&(_, a)| a.abs() > 1e-17)
            .collect();
        let g = |u: f64| -> f64 { terms.iter().map(|&(k, a)| a * (k * u).cos()).sum() };
        let n = 240;
        let (mut d, mut sum) = (0.0, 0.0);
        for iy in 0..n {
            for ix in 0..n {
                let x = [(ix as f64 + 0.5) / n as f64, (iy as f64 + 0.5) / n as f64];
                let (mut mx, mut mn) = (f64::MIN, f64::MAX);
                for o in offsets {
                    let v = 0.5 + 0.5 * g((x[0] - o[0]) * period) * g((x[1] - o[1]) * period);
                    mx = mx.max(v);
                    mn = mn.min(v);
                }
                d += mx - mn;
                sum += mx + mn;
            }
        }
        let np = (n * n) as f64;
        (d / np, sum / np)
    }

    #[test]
    fn sampled_checker_matches_the_max_and_min_over_its_shifts() {
        for &(period, sigma) in &[(1.6, 0.08), (1.6, 0.2), (1.0, 0.1), (3.2, 0.3)] {
            for offsets in [nayar_offsets(), vec![[0.0, 0.0], [0.5, 0.0], [0.2, 0.7]]] {
                let r =
                    SeparationResponse::sampled(PatternKind::Checker, period, &offsets, |_| 1.0)
                        .unwrap();
                let sp = r.split(gaussian_hat(sigma));
                let (d, sum) = brute_force_sampled(period, sigma, &offsets);
                // The harmonic weights fix each position's extremes by distance to the cell
                // centres; the true extremes can differ where two shifts nearly tie, which
                // costs a second-order amount.
                assert!(
                    (sp.direct - d).abs() < 2e-3 * d,
                    "P {period} σ {sigma} {} shifts: {} vs {d}",
                    offsets.len(),
                    sp.direct
                );
                assert!(
                    (sp.direct + sp.global - sum).abs() < 2e-3,
                    "sum {} vs {sum}",
                    sp.direct + sp.global
                );
                assert_eq!(r.sampled_shifts(), Some(offsets.len()));
            }
        }
    }

    #[test]
    fn sampled_shifts_lose_direct_light_and_blur_loses_more() {
        let k = gaussian_hat(0.08);
        let ideal = SeparationResponse::new(PatternKind::Checker, 1.6)
            .unwrap()
            .direct(&k)
            .0;
        let off = nayar_offsets();
        let sampled = SeparationResponse::sampled(PatternKind::Checker, 1.6, &off, |_| 1.0)
            .unwrap()
            .direct(&k)
            .0;
        let blurred =
            SeparationResponse::sampled(PatternKind::Checker, 1.6, &off, gaussian_hat(0.07))
                .unwrap()
                .direct(&k)
                .0;
        assert!(
            sampled < ideal && blurred < sampled,
            "{ideal} {sampled} {blurred}"
        );
    }

    #[test]
    fn dense_sampled_shifts_approach_the_ideal_series() {
        let k = gaussian_hat(0.15);
        for kind in [
            PatternKind::Checker,
            PatternKind::Stripes,
            PatternKind::Sinusoid,
        ] {
            let n = 32;
            let off: Vec<[f64; 2]> = (0..n * n)
                .map(|i| [(i % n) as f64 / n as f64, (i / n) as f64 / n as f64])
                .collect();
            let ideal = SeparationResponse::new(kind, 1.6).unwrap().direct(&k).0;
            let s = SeparationResponse::sampled(kind, 1.6, &off, |_| 1.0)
                .unwrap()
                .direct(&k)
                .0;
            assert!((s - ideal).abs() < 2e-3 * ideal, "{kind:?}: {s} vs {ideal}");
        }
        // The sinusoid's N-phase estimate sees only the blur.
        let s = SeparationResponse::sampled(
            PatternKind::Sinusoid,
            2.0,
            &[[0.0, 0.0], [1.0 / 3.0, 0.0], [2.0 / 3.0, 0.0]],
            gaussian_hat(0.1),
        )
        .unwrap()
        .direct(&k)
        .0;
        let w = PI;
        assert!((s - (gaussian_hat(0.15)(w) * gaussian_hat(0.1)(w))).abs() < 1e-15);
    }

    /// Regression (review): at wide periods the harmonics reach m = 127 and a 96-point grid of
    /// positions aliased m onto 96 − m (D off by 0.3–0.6 %, above K̂(0) for a delta kernel).
    #[test]
    fn wide_periods_keep_the_position_grid_above_twice_the_highest_harmonic() {
        let three = [[0.0, 0.0], [0.5, 0.0], [0.2, 0.7]];
        let r = SeparationResponse::sampled(PatternKind::Checker, 10.0, &three, |_| 1.0).unwrap();
        let d = r.direct(gaussian_hat(0.05)).0;
        let (want, _) = brute_force_sampled(10.0, 0.05, &three);
        assert!((d - want).abs() < 5e-4 * want, "{d} vs {want}");
        // A delta kernel is all direct, whatever the shifts (each position's extremes are a lit
        // and a dark cell's interior).
        let r = SeparationResponse::sampled(PatternKind::Checker, 5.0, &nayar_offsets(), |_| 1.0)
            .unwrap();
        let d = r.direct(|_| 1.0).0;
        assert!(d <= 1.0 + 1e-3 && d > 0.99, "{d}");
    }

    /// Kernels of the refinement: a two-layer model's R̂1(k) and Î(k) (the top-layer source
    /// depth sets the decay), and a slowly decaying one.
    fn test_kernels() -> Vec<Box<dyn Fn(f64) -> f64>> {
        use crate::model::{Boundary, Medium, TwoLayer};
        let mut out: Vec<Box<dyn Fn(f64) -> f64>> = Vec::new();
        for (a1, s1, a2, s2, b) in [
            (0.3, 4.0, 0.03, 1.5, Boundary::Classical),
            (0.05, 2.5, 0.005, 0.8, Boundary::PartialCurrent),
            (0.5, 6.0, 0.1, 3.0, Boundary::Classical),
        ] {
            let top = Medium::new(a1, s1, 1.4).unwrap();
            let bottom = Medium::new(a2, s2, 1.4).unwrap();
            let m = std::sync::Arc::new(TwoLayer::index_matched(top, 0.5, bottom, b).unwrap());
            let m2 = m.clone();
            out.push(Box::new(move |k| m.direct_hankel(k)));
            out.push(Box::new(move |k| m2.indirect_hankel(k)));
        }
        out.push(Box::new(|k| (-0.02 * (k.hypot(0.3) - 0.3)).exp()));
        out
    }

    /// The refinement's path (harmonics merged by |k|, stopped early, the ideal series as one
    /// linear form) equals the reference sums within 1e-12 relative: checker and stripes,
    /// sparse and dense shifts, with and without blur, and the ideal series.
    #[test]
    fn direct_fast_matches_the_reference_sums() {
        let three = vec![[0.0, 0.0], [0.5, 0.0], [0.2, 0.7]];
        let dense = SeparationResponse::equal_offsets(PatternKind::Checker, 32);
        let stripes_sparse = vec![[0.0, 0.0], [0.3, 0.0], [0.55, 0.0]];
        let stripes_dense = SeparationResponse::equal_offsets(PatternKind::Stripes, 32);
        let mut responses = Vec::new();
        for p in [0.8, 2.0, 6.0] {
            for (kind, offs) in [
                (PatternKind::Checker, &three),
                (PatternKind::Checker, &dense),
                (PatternKind::Stripes, &stripes_sparse),
                (PatternKind::Stripes, &stripes_dense),
            ] {
                let g = SampledGeometry::new(kind, p, offs).unwrap();
                responses.push(g.blurred(|_| 1.0).unwrap());
                responses.push(g.blurred(gaussian_hat(0.05)).unwrap());
            }
            responses.push(
                SeparationResponse::sampled(
                    PatternKind::Checker,
                    p,
                    &nayar_offsets(),
                    gaussian_hat(0.03),
                )
                .unwrap(),
            );
            for kind in [
                PatternKind::Checker,
                PatternKind::Stripes,
                PatternKind::Sinusoid,
            ] {
                responses.push(SeparationResponse::new(kind, p).unwrap());
            }
        }
        let mut worst = 0.0f64;
        for r in &responses {
            for (i, f) in test_kernels().iter().enumerate() {
                let want = r.direct(f).0;
                let evals = std::cell::Cell::new(0usize);
                let got = r.direct_fast(|k| {
                    evals.set(evals.get() + 1);
                    f(k)
                });
                let e = ((got - want) / want).abs();
                worst = worst.max(e);
                assert!(
                    e < 1e-12,
                    "{:?} P {} shifts {:?} kernel {i}: {got} vs {want} ({e:e})",
                    r.kind(),
                    r.period_mm(),
                    r.sampled_shifts()
                );
                assert!(evals.get() <= r.form.k_per_mm.len());
            }
        }
        println!("direct_fast vs direct: worst relative difference {worst:e}");
    }

    /// The geometry built once and blurred per channel is the separation `sampled` builds; the
    /// merged form has fewer distinct k than harmonics for the checker.
    #[test]
    fn geometry_once_then_blur_is_sampled() {
        let off = nayar_offsets();
        let g = SampledGeometry::new(PatternKind::Checker, 1.6, &off).unwrap();
        for sigma in [0.0, 0.03, 0.1] {
            let a = g.blurred(gaussian_hat(sigma)).unwrap();
            let b =
                SeparationResponse::sampled(PatternKind::Checker, 1.6, &off, gaussian_hat(sigma))
                    .unwrap();
            assert_eq!(a, b);
            assert_eq!(a.sampled_shifts(), Some(off.len()));
            let harmonics = a.sampled.as_ref().unwrap().harmonics.len();
            assert!(
                a.form.k_per_mm.len() < harmonics,
                "{} of {harmonics}",
                a.form.k_per_mm.len()
            );
            assert!(a.form.k_per_mm.windows(2).all(|w| w[0] < w[1]));
        }
        assert_eq!(
            (g.kind(), g.period_mm(), g.shifts()),
            (PatternKind::Checker, 1.6, off.len())
        );
        let e = g.blurred(|_| 0.5).unwrap_err();
        assert!(e.to_string().contains("blur_hat(0)"), "{e}");
        let e = g
            .blurred(|k| if k > 10.0 { f64::NAN } else { 1.0 })
            .unwrap_err();
        assert!(e.to_string().contains("blur_hat"), "{e}");
    }

    #[test]
    fn bad_sampling_is_refused() {
        let cases: [(&[[f64; 2]], f64, &str); 3] = [
            (&[], 1.0, "offsets"),
            (&[[f64::NAN, 0.0]], 1.0, "offsets"),
            (&[[0.0, 0.0]], 0.9, "blur_hat(0)"),
        ];
        for (off, b0, name) in cases {
            let e = SeparationResponse::sampled(PatternKind::Checker, 1.6, off, |k| {
                if k == 0.0 {
                    b0
                } else {
                    1.0
                }
            })
            .unwrap_err();
            assert!(e.to_string().contains(name), "{e}");
        }
        let e = SeparationResponse::sampled(PatternKind::Sinusoid, 1.6, &[[0.0, 0.0]], |_| 1.0)
            .unwrap_err();
        assert!(e.to_string().contains("3 phases"), "{e}");
    }

    #[test]
    fn bad_period_is_refused() {
        for p in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let e = SeparationResponse::new(PatternKind::Checker, p).unwrap_err();
            assert!(e.to_string().contains("period_mm"), "{e}");
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, .. ProptestConfig::default() })]

        /// For a positive, decreasing kernel the direct part lies in [0, K̂(0)] and grows with
        /// the period; the checker sees less direct light than stripes of the same period.
        #[test]
        fn direct_is_bounded_and_monotone_in_period(sigma in 0.01f64..2.0, p in 0.05f64..20.0) {
            let f = gaussian_hat(sigma);
            let s = SeparationResponse::new(PatternKind::Stripes, p).unwrap().direct(&f).0;
            let s2 = SeparationResponse::new(PatternKind::Stripes, 1.5 * p).unwrap().direct(&f).0;
            let c = SeparationResponse::new(PatternKind::Checker, p).unwrap().direct(&f).0;
            prop_assert!((-1e-9..=1.0 + 1e-9).contains(&s), "{}", s);
            prop_assert!((-1e-9..=1.0 + 1e-9).contains(&c), "{}", c);
            prop_assert!(s2 >= s - 1e-9);
            prop_assert!(c <= s + 1e-9);
        }
    }
}
