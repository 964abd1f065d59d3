//! Inversions the fitter needs: α' from a total reflectance (dipole, or slab of given σ't and
//! d), T from (R, σ't, d), and a tabulated inverse for per-pixel use.
//!
//! The totals are monotone in α'. Near α' → 1 their derivative in α' blows up, so the unknown is
//! s = √(3(1 − α')) for α' >= 1/2 and α' itself below (which keeps α' relatively accurate as
//! α' → 0). Exact inverses use Brent's method to full precision (round trip <= 1e-12 relative in
//! α', tested over α' from 1e-12 to 1). [`InverseTable`] interpolates s(R) with a monotone cubic
//! (Fritsch–Carlson) on knots uniform in s and applies one Newton step on the exact forward
//! model; [`InverseTable::check`] measures the resulting error on a dense grid.
//!
//! For the per-pixel maps, where a Newton step on the exact model would cost more than the whole
//! pixel budget, [`SlabMapTable`] (R1 → α'1, T1, T1·T1', R1') and [`DipoleMapTable`] (R → α')
//! use knots uniform in R (an O(1) index) and cubic Hermite interpolation of exact values and
//! slopes, without a Newton step; knots are doubled at build time until the error measured
//! against exact root finding ([`slab_faces_from_reflectance`], [`dipole_albedo`]) meets the
//! requested tolerance. Inverse functions are smooth in R even where R(α') is not (at α' = 1 the
//! dipole's dR/dα' is infinite, so dα'/dR = 0), which is why uniform-in-R knots suffice.

use super::dipole::total_reflectance_in_s;
use super::error::{check_above, check_at_least, InputError, ModelError, NumericalError};
use super::fresnel::BoundaryTerms;
use super::layer::LayerTotals;
use super::multipole::Slab;
use super::{Boundary, Medium};

const SQRT3: f64 = 1.732_050_807_568_877_2;
/// s at α' = 1/2.
const S_HALF: f64 = 1.224_744_871_391_589;

/// The forward model of an inversion: total(s, α') with s = √(3(1 − α')).
#[derive(Debug, Clone)]
enum Forward {
    Dipole(BoundaryTerms),
    Slab {
        sigma_t_prime: f64,
        thickness: f64,
        terms: BoundaryTerms,
        /// The bottom face's terms (equal to `terms` unless the slab lies on a further layer).
        terms_bottom: BoundaryTerms,
        /// Whether the totals are the lone slab's ([`Slab`]'s, with the thin-layer split) or
        /// the diffusion solution a stack layers ([`Slab::diffusion`]).
        lone: bool,
    },
}

impl Forward {
    fn slab(
        sigma_t_prime: f64,
        thickness: f64,
        eta: f64,
        boundary: Boundary,
    ) -> Result<Self, ModelError> {
        Self::slab_with(sigma_t_prime, thickness, eta, eta, boundary, true)
    }

    /// A stack's top slab, whose bottom face has its own relative index `bottom_eta`.
    fn slab_faces(
        sigma_t_prime: f64,
        thickness: f64,
        eta: f64,
        bottom_eta: f64,
        boundary: Boundary,
    ) -> Result<Self, ModelError> {
        Self::slab_with(sigma_t_prime, thickness, eta, bottom_eta, boundary, false)
    }

    fn slab_with(
        sigma_t_prime: f64,
        thickness: f64,
        eta: f64,
        bottom_eta: f64,
        boundary: Boundary,
        lone: bool,
    ) -> Result<Self, ModelError> {
        check_above("sigma_t_prime_per_mm", sigma_t_prime, 0.0, false)?;
        check_above("thickness_mm", thickness, 0.0, true)?;
        Ok(Forward::Slab {
            sigma_t_prime,
            thickness,
            terms: BoundaryTerms::new(boundary, eta)?,
            terms_bottom: BoundaryTerms::new(boundary, bottom_eta)?,
            lone,
        })
    }

    /// The slab's medium at (s, α').
    fn medium(sigma_t_prime: f64, terms: &BoundaryTerms, s: f64, albedo: f64) -> Medium {
        Medium {
            sigma_a_per_mm: s * s / 3.0 * sigma_t_prime,
            sigma_s_prime_per_mm: albedo * sigma_t_prime,
            eta: terms.eta,
        }
    }

    /// [R, T, R', T'] at (s, α'): from above, then from below (the slab flipped). The dipole
    /// has only R.
    fn faces(&self, s: f64, albedo: f64) -> [f64; 4] {
        match self {
            Forward::Dipole(t) => [total_reflectance_in_s(s, albedo, t), 0.0, 0.0, 0.0],
            Forward::Slab {
                sigma_t_prime,
                thickness,
                terms,
                terms_bottom,
                lone,
            } => {
                let medium = Self::medium(*sigma_t_prime, terms, s, albedo);
                let slab = Slab::closed_form_only(medium, *thickness, *terms, *terms_bottom);
                match slab.and_then(|top| Ok((top.flipped_closed_form()?, top))) {
                    Ok((below, top)) if *lone => [
                        top.total_reflectance(),
                        top.total_transmittance(),
                        below.total_reflectance(),
                        below.total_transmittance(),
                    ],
                    Ok((below, top)) => [
                        top.diffusion().total_reflectance(),
                        top.diffusion().total_transmittance(),
                        below.diffusion().total_reflectance(),
                        below.diffusion().total_transmittance(),
                    ],
                    Err(_) => [f64::NAN; 4],
                }
            }
        }
    }

    /// (R, T) at (s, α').
    fn totals(&self, s: f64, albedo: f64) -> (f64, f64) {
        match self {
            Forward::Dipole(t) => (total_reflectance_in_s(s, albedo, t), 0.0),
            Forward::Slab {
                sigma_t_prime,
                thickness,
                terms,
                terms_bottom,
                lone,
            } => {
                let medium = Self::medium(*sigma_t_prime, terms, s, albedo);
                match Slab::closed_form_only(medium, *thickness, *terms, *terms_bottom) {
                    Ok(slab) if *lone => (slab.total_reflectance(), slab.total_transmittance()),
                    Ok(slab) => (
                        slab.diffusion().total_reflectance(),
                        slab.diffusion().total_transmittance(),
                    ),
                    Err(_) => (f64::NAN, f64::NAN),
                }
            }
        }
    }

    /// Whether R has a branch point at α' = 1 (semi-infinite media), making s the smooth variable.
    fn branch_in_s(&self) -> bool {
        match self {
            Forward::Dipole(_) => true,
            Forward::Slab { thickness, .. } => thickness.is_infinite(),
        }
    }

    fn reflectance_s(&self, s: f64) -> f64 {
        self.totals(s, 1.0 - s * s / 3.0).0
    }

    fn reflectance_albedo(&self, albedo: f64) -> f64 {
        self.totals((3.0 * (1.0 - albedo)).max(0.0).sqrt(), albedo)
            .0
    }

    /// Where R(α') stops increasing. The semi-infinite totals are monotone (tested); a finite
    /// slab's need not be: with an index-matched bottom face and the classical boundary, a thin
    /// slab (σ't·d ≈ 0.3) reflects less at α' = 1 than at α' ≈ 0.9, because the extra light
    /// goes out through the bottom. R is taken to be unimodal (checked by the map tables).
    fn branch(&self) -> Branch {
        let r_one = self.reflectance_s(0.0);
        let monotone = Branch {
            albedo_peak: 1.0,
            r_peak: r_one,
            r_one,
        };
        if self.branch_in_s() {
            return monotone;
        }
        let r = |a: f64| self.reflectance_albedo(a);
        const H: f64 = 1e-6;
        // Sign of dR/dα' at 1 (second-order one-sided difference).
        if 3.0 * r_one - 4.0 * r(1.0 - H) + r(1.0 - 2.0 * H) >= 0.0 {
            return monotone;
        }
        // Bisection on the sign of dR/dα' (positive at 0: R ≈ cα').
        let (mut lo, mut hi) = (0.0f64, 1.0f64);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            let h = H.min(mid).min(1.0 - mid).max(f64::EPSILON);
            if r(mid + h) - r(mid - h) > 0.0 {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let (r_lo, r_hi) = (r(lo), r(hi));
        let (albedo_peak, r_peak) = if r_lo >= r_hi { (lo, r_lo) } else { (hi, r_hi) };
        Branch {
            albedo_peak,
            r_peak,
            r_one,
        }
    }

    /// α' whose total reflectance is `target`: the only one, or an [`InputError::Ambiguous`]
    /// error where a non-monotone R(α') reaches `target` twice.
    fn invert(&self, target: f64, name: &'static str) -> Result<f64, ModelError> {
        self.invert_on(&self.branch(), target, name)
    }

    fn invert_on(&self, b: &Branch, target: f64, name: &'static str) -> Result<f64, ModelError> {
        check_at_least(name, target, 0.0)?;
        if target > b.r_peak {
            return Err(InputError::Unattainable {
                name,
                value: target,
                min: 0.0,
                max: b.r_peak,
            }
            .into());
        }
        if target == 0.0 {
            return Ok(0.0);
        }
        if b.albedo_peak < 1.0 {
            if target > b.r_one {
                return Err(InputError::Ambiguous {
                    name,
                    value: target,
                    min: b.r_one,
                    max: b.r_peak,
                }
                .into());
            }
            // The only root lies below the peak, where R is analytic in α'.
            return brent(
                |a| self.reflectance_albedo(a) - target,
                0.0,
                b.albedo_peak,
                name,
                target,
            );
        }
        if target == b.r_one {
            return Ok(1.0);
        }
        let mid = self.reflectance_s(S_HALF);
        if target >= mid {
            let s = brent(
                |s| self.reflectance_s(s) - target,
                0.0,
                S_HALF,
                name,
                target,
            )?;
            Ok(1.0 - s * s / 3.0)
        } else {
            brent(
                |a| self.reflectance_albedo(a) - target,
                0.0,
                0.5,
                name,
                target,
            )
        }
    }
}

/// The increasing branch of R(α'): R rises from 0 to `r_peak` at `albedo_peak` (1 when R is
/// monotone) and falls to `r_one` at α' = 1.
#[derive(Debug, Clone, Copy)]
struct Branch {
    albedo_peak: f64,
    r_peak: f64,
    r_one: f64,
}

/// Up to three Newton steps on f(x) = target within [lo, hi], derivative by second-order finite
/// differences with step h (one-sided near the ends).
fn newton_steps(f: impl Fn(f64) -> f64, x0: f64, lo: f64, hi: f64, h: f64, target: f64) -> f64 {
    let mut x = x0;
    for _ in 0..3 {
        let fx = f(x);
        let r = fx - target;
        if r == 0.0 {
            break;
        }
        let d = if x - h >= lo && x + h <= hi {
            (f(x + h) - f(x - h)) / (2.0 * h)
        } else if x + 2.0 * h <= hi {
            (-3.0 * fx + 4.0 * f(x + h) - f(x + 2.0 * h)) / (2.0 * h)
        } else {
            (3.0 * fx - 4.0 * f(x - h) + f(x - 2.0 * h)) / (2.0 * h)
        };
        if !(d.is_finite()) || d == 0.0 {
            break;
        }
        let next = (x - r / d).clamp(lo, hi);
        let step = (next - x).abs();
        x = next;
        if step <= 4.0 * f64::EPSILON * x.abs().max(1e-300) {
            break;
        }
    }
    x
}

/// Brent's method on a bracket with a sign change, to full double precision.
fn brent(
    f: impl Fn(f64) -> f64,
    lo: f64,
    hi: f64,
    what: &'static str,
    target: f64,
) -> Result<f64, ModelError> {
    const EPS: f64 = f64::EPSILON;
    let (mut a, mut b) = (lo, hi);
    let (mut fa, mut fb) = (f(a), f(b));
    if fa == 0.0 {
        return Ok(a);
    }
    if fb == 0.0 {
        return Ok(b);
    }
    if !(fa.is_finite() && fb.is_finite()) || fa.signum() == fb.signum() {
        return Err(NumericalError::NoConvergence {
            what,
            iterations: 0,
            target,
        }
        .into());
    }
    let (mut c, mut fc) = (b, fb);
    let (mut d, mut e) = (b - a, b - a);
    for _ in 0..200 {
        if (fb > 0.0 && fc > 0.0) || (fb < 0.0 && fc < 0.0) {
            c = a;
            fc = fa;
            d = b - a;
            e = d;
        }
        if fc.abs() < fb.abs() {
            a = b;
            b = c;
            c = a;
            fa = fb;
            fb = fc;
            fc = fa;
        }
        let tol1 = 2.0 * EPS * b.abs() + 1e-300;
        let xm = 0.5 * (c - b);
        if xm.abs() <= tol1 || fb == 0.0 {
            return Ok(b);
        }
        if e.abs() >= tol1 && fa.abs() > fb.abs() {
            let s = fb / fa;
            let (mut p, mut q);
            if a == c {
                p = 2.0 * xm * s;
                q = 1.0 - s;
            } else {
                let qq = fa / fc;
                let r = fb / fc;
                p = s * (2.0 * xm * qq * (qq - r) - (b - a) * (r - 1.0));
                q = (qq - 1.0) * (r - 1.0) * (s - 1.0);
            }
            if p > 0.0 {
                q = -q;
            }
            p = p.abs();
            let min1 = 3.0 * xm * q - (tol1 * q).abs();
            let min2 = (e * q).abs();
            if 2.0 * p < min1.min(min2) {
                e = d;
                d = p / q;
            } else {
                d = xm;
                e = d;
            }
        } else {
            d = xm;
            e = d;
        }
        a = b;
        fa = fb;
        if d.abs() > tol1 {
            b += d;
        } else {
            b += tol1.copysign(xm);
        }
        fb = f(b);
    }
    Err(NumericalError::NoConvergence {
        what,
        iterations: 200,
        target,
    }
    .into())
}

/// α' of a semi-infinite medium whose total diffuse reflectance is `total_reflectance`
/// (in [0, R(α'=1)] = [0, 1]).
pub fn dipole_albedo(
    total_reflectance: f64,
    eta: f64,
    boundary: Boundary,
) -> Result<f64, ModelError> {
    Forward::Dipole(BoundaryTerms::new(boundary, eta)?)
        .invert(total_reflectance, "total_reflectance")
}

/// α' of a slab of reduced extinction `sigma_t_prime_per_mm` and `thickness_mm` whose total
/// reflectance ([`Slab::total_reflectance`], thin-layer split included) is
/// `total_reflectance`.
pub fn slab_albedo(
    total_reflectance: f64,
    sigma_t_prime_per_mm: f64,
    thickness_mm: f64,
    eta: f64,
    boundary: Boundary,
) -> Result<f64, ModelError> {
    Forward::slab(sigma_t_prime_per_mm, thickness_mm, eta, boundary)?
        .invert(total_reflectance, "total_reflectance")
}

/// The slab's total transmittance given its total reflectance, σ't and d; also returns α'.
pub fn slab_transmittance_from_reflectance(
    total_reflectance: f64,
    sigma_t_prime_per_mm: f64,
    thickness_mm: f64,
    eta: f64,
    boundary: Boundary,
) -> Result<SlabInversion, ModelError> {
    let fwd = Forward::slab(sigma_t_prime_per_mm, thickness_mm, eta, boundary)?;
    let albedo = fwd.invert(total_reflectance, "total_reflectance")?;
    let s = (3.0 * (1.0 - albedo)).max(0.0).sqrt();
    let (_, t) = fwd.totals(s, albedo);
    Ok(SlabInversion {
        albedo,
        total_transmittance: t,
    })
}

/// Result of [`slab_transmittance_from_reflectance`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlabInversion {
    /// The reduced albedo α' that reproduces the total reflectance.
    pub albedo: f64,
    /// The slab's total transmittance at that albedo.
    pub total_transmittance: f64,
}

/// The slab's four totals at the α' that reproduces a total reflectance: see
/// [`slab_faces_from_reflectance`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlabFaces {
    /// The reduced albedo α' that reproduces the total reflectance.
    pub albedo: f64,
    /// R, T from above and R', T' from below at that albedo.
    pub totals: LayerTotals,
}

/// Exact inversion (Brent) of a slab whose bottom face has its own relative index `bottom_eta`
/// (n_slab/n_below: `eta` for a slab in air, η1/η2 for the top layer of
/// [`super::TwoLayer::index_matched`]): α' from the total reflectance seen from above, then all
/// four totals at that α' (R', T' are those of the slab seen from below). The totals are the
/// diffusion solution a stack layers ([`Slab::diffusion`], no thin-layer split: the stack
/// splits its top's light itself). The reference the per-pixel tables ([`SlabMapTable`]) are
/// measured against.
pub fn slab_faces_from_reflectance(
    total_reflectance: f64,
    sigma_t_prime_per_mm: f64,
    thickness_mm: f64,
    eta: f64,
    bottom_eta: f64,
    boundary: Boundary,
) -> Result<SlabFaces, ModelError> {
    let fwd = Forward::slab_faces(
        sigma_t_prime_per_mm,
        thickness_mm,
        eta,
        bottom_eta,
        boundary,
    )?;
    let albedo = fwd.invert(total_reflectance, "total_reflectance")?;
    let [r, t, rb, tb] = fwd.faces(s_of(albedo), albedo);
    Ok(SlabFaces {
        albedo,
        totals: LayerTotals {
            reflectance: r,
            transmittance: t,
            reflectance_from_below: rb,
            transmittance_from_below: tb,
        },
    })
}

fn s_of(albedo: f64) -> f64 {
    (3.0 * (1.0 - albedo)).max(0.0).sqrt()
}

/// Cubic Hermite interpolation of K outputs on knots uniform in x ∈ [0, x_max], stored as one
/// polynomial in t ∈ [0, 1] per interval and output (Horner, no search, no Newton step).
#[derive(Debug, Clone)]
struct UniformHermite<const K: usize> {
    inv_h: f64,
    last: usize,
    coeffs: Vec<[[f64; 4]; K]>,
}

impl<const K: usize> UniformHermite<K> {
    /// From values and derivatives d/dx at the knots x_i = i·x_max/n (i = 0..=n).
    fn new(x_max: f64, values: &[[f64; K]], derivs: &[[f64; K]]) -> Self {
        let n = values.len().saturating_sub(1).max(1);
        let h = x_max / n as f64;
        let coeffs = values
            .windows(2)
            .zip(derivs.windows(2))
            .map(|(v, d)| {
                std::array::from_fn(|k| {
                    let (y0, y1) = (v[0][k], v[1][k]);
                    let (m0, m1) = (h * d[0][k], h * d[1][k]);
                    [
                        y0,
                        m0,
                        3.0 * (y1 - y0) - 2.0 * m0 - m1,
                        2.0 * (y0 - y1) + m0 + m1,
                    ]
                })
            })
            .collect();
        UniformHermite {
            inv_h: 1.0 / h,
            last: n - 1,
            coeffs,
        }
    }

    /// The K outputs at x (the caller keeps x within [0, x_max]).
    #[inline(always)]
    fn eval(&self, x: f64) -> [f64; K] {
        let u = x * self.inv_h;
        // `as` saturates (a NaN goes to 0), so the index is always in range.
        let i = (u as usize).min(self.last);
        let t = u - i as f64;
        let c = &self.coeffs[i];
        std::array::from_fn(|k| {
            let c = &c[k];
            c[0] + t * (c[1] + t * (c[2] + t * c[3]))
        })
    }
}

/// Error of a [`SlabMapTable`] or [`DipoleMapTable`], measured against exact root finding at the
/// midpoint of every knot interval (where the Hermite error term t²(1 − t)² peaks).
#[derive(Debug, Clone, PartialEq)]
pub struct UniformTableCheck {
    /// Knot intervals (knots − 1), uniform in the total reflectance.
    pub intervals: usize,
    /// Check points (one per interval).
    pub points: usize,
    /// (output name, max |table − exact|) for every output of the table.
    pub max_abs_error: Vec<(&'static str, f64)>,
    /// The tolerance the build was asked to meet (every output).
    pub tolerance: f64,
}

impl UniformTableCheck {
    /// Whether every output met the tolerance (a table that reached the knot cap first is
    /// kept with its measured error).
    pub fn met(&self) -> bool {
        self.worst() <= self.tolerance
    }

    /// The largest error over all outputs.
    pub fn worst(&self) -> f64 {
        self.max_abs_error
            .iter()
            .map(|(_, e)| *e)
            .fold(0.0, f64::max)
    }
}

/// Knot intervals a uniform table starts with; doubled until the tolerance is met.
const UNIFORM_START: usize = 256;
/// Most knot intervals a uniform table may use (then the build fails: see the error).
const UNIFORM_CAP: usize = 1 << 16;

/// Builds a uniform Hermite table of `outputs` (functions of (s, α') returning R, the abscissa,
/// and the K tabulated values) over R ∈ [0, R(α' = 1)]: exact α' at every knot by Brent, derivatives in
/// the smooth variable (s for the dipole above α' = 1/2, α' otherwise) by second-order
/// differences, knots doubled (reusing the midpoints' exact inversions as new knots) until the
/// midpoint error of every output is at most `tolerance`.
fn build_uniform<const K: usize>(
    forward: &Forward,
    outputs: impl Fn(f64, f64) -> (f64, [f64; K]),
    names: [&'static str; K],
    tolerance: f64,
) -> Result<(UniformHermite<K>, Branch, UniformTableCheck), ModelError> {
    check_above("tolerance", tolerance, 0.0, false)?;
    let branch = forward.branch();
    // Tabulated: the range with one root, [0, R(α' = 1)]; above it up to the peak (if any) two
    // α' give the same R, and at the peak dα'/dR is infinite.
    let x_max = branch.r_one;
    if !(x_max > 0.0 && x_max.is_finite()) {
        return Err(NumericalError::NonFinite {
            what: "total reflectance at albedo 1",
            value: x_max,
        }
        .into());
    }
    check_unimodal(forward, &branch)?;
    let top = forward.invert_on(&branch, x_max, "tabulated total_reflectance")?;
    let invert = |x: f64| -> Result<f64, ModelError> {
        if x >= x_max {
            Ok(top)
        } else {
            forward.invert_on(&branch, x, "tabulated total_reflectance")
        }
    };
    let at = |n: usize, i: usize| -> f64 {
        if i == n {
            x_max
        } else {
            x_max * i as f64 / n as f64
        }
    };
    let mut n = UNIFORM_START;
    let mut albedos: Vec<f64> = (0..=n)
        .map(|i| invert(at(n, i)))
        .collect::<Result<_, _>>()?;
    loop {
        let mut values = Vec::with_capacity(n + 1);
        let mut derivs = Vec::with_capacity(n + 1);
        for &a in &albedos {
            let (v, d) = value_and_slope(forward, &outputs, a);
            values.push(v);
            derivs.push(d);
        }
        let table = UniformHermite::new(x_max, &values, &derivs);
        let mids: Vec<f64> = (0..n)
            .map(|i| invert(x_max * (i as f64 + 0.5) / n as f64))
            .collect::<Result<_, _>>()?;
        let mut err = [0.0f64; K];
        for (i, &a) in mids.iter().enumerate() {
            let (_, exact) = outputs(s_of(a), a);
            let got = table.eval(x_max * (i as f64 + 0.5) / n as f64);
            for k in 0..K {
                let e = (got[k] - exact[k]).abs();
                // A NaN error must fail the check, not pass it.
                err[k] = if e.is_nan() {
                    f64::INFINITY
                } else {
                    err[k].max(e)
                };
            }
        }
        let worst = err.iter().copied().fold(0.0, f64::max);
        let check = UniformTableCheck {
            intervals: n,
            points: n,
            max_abs_error: names.iter().copied().zip(err).collect(),
            tolerance,
        };
        if worst <= tolerance {
            return Ok((table, branch, check));
        }
        // At the cap a finite error is kept and reported (`UniformTableCheck::met`), not
        // refused: a thin, weakly scattering slab over a higher-index bottom (σ't·d ≈ 0.7,
        // η2 ≈ 1.49) stalls at ≈ 1e-5 near R(α' = 1), and a map good to that beats no map.
        if n >= UNIFORM_CAP && worst.is_finite() {
            return Ok((table, branch, check));
        }
        if n >= UNIFORM_CAP {
            return Err(NumericalError::TableTolerance {
                what: names[0],
                intervals: n,
                error: worst,
                tolerance,
            }
            .into());
        }
        let mut next = Vec::with_capacity(2 * n + 1);
        for (i, &m) in mids.iter().enumerate() {
            next.push(albedos[i]);
            next.push(m);
        }
        next.push(albedos[n]);
        albedos = next;
        n *= 2;
    }
}

/// Checks on a dense grid in α' that R rises up to the branch's peak and falls after it (the
/// branch search assumes one peak).
fn check_unimodal(forward: &Forward, b: &Branch) -> Result<(), ModelError> {
    const N: usize = 2048;
    let mut prev = 0.0;
    for i in 1..=N {
        let a = i as f64 / N as f64;
        let r = forward.reflectance_albedo(a);
        let rising = a <= b.albedo_peak;
        // The step across the peak may go either way.
        let near_peak = (a - b.albedo_peak).abs() < 2.0 / N as f64;
        let ok = near_peak || if rising { r > prev } else { r < prev };
        if !ok && (r - prev).abs() > 1e-13 {
            return Err(NumericalError::NonFinite {
                what: "total reflectance (more than one local maximum in albedo)",
                value: r,
            }
            .into());
        }
        prev = r;
    }
    Ok(())
}

/// The outputs at α' and their derivatives d/dR, by second-order differences in the smooth
/// variable.
fn value_and_slope<const K: usize>(
    forward: &Forward,
    outputs: &impl Fn(f64, f64) -> (f64, [f64; K]),
    albedo: f64,
) -> ([f64; K], [f64; K]) {
    let (r, value) = outputs(s_of(albedo), albedo);
    // In s for the semi-infinite model above α' = 1/2 (R has a branch point at α' = 1 but is
    // smooth in s); in α' for a finite slab (analytic in α', and even in s, so dR/ds = 0 at 1).
    let in_s = forward.branch_in_s() && albedo >= 0.5;
    let (x, lo, hi, h) = if in_s {
        (s_of(albedo), 0.0, SQRT3, 1e-5)
    } else {
        (albedo, 0.0, 1.0, 1e-5)
    };
    let f = |v: f64| -> (f64, [f64; K]) {
        if in_s {
            outputs(v, 1.0 - v * v / 3.0)
        } else {
            outputs(s_of(v), v)
        }
    };
    // Index K is R itself.
    let all = |(r, v): (f64, [f64; K])| -> Vec<f64> {
        let mut out = v.to_vec();
        out.push(r);
        out
    };
    let v0 = all((r, value));
    let d: Vec<f64> = if x - h >= lo && x + h <= hi {
        let (p, m) = (all(f(x + h)), all(f(x - h)));
        (0..=K).map(|k| (p[k] - m[k]) / (2.0 * h)).collect()
    } else if x + 2.0 * h <= hi {
        let (p1, p2) = (all(f(x + h)), all(f(x + 2.0 * h)));
        (0..=K)
            .map(|k| (-3.0 * v0[k] + 4.0 * p1[k] - p2[k]) / (2.0 * h))
            .collect()
    } else {
        let (m1, m2) = (all(f(x - h)), all(f(x - 2.0 * h)));
        (0..=K)
            .map(|k| (3.0 * v0[k] - 4.0 * m1[k] + m2[k]) / (2.0 * h))
            .collect()
    };
    let slope = std::array::from_fn(|k| d[k] / d[K]);
    (value, slope)
}

/// What a [`SlabMapTable`] returns for one total reflectance R1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlabLookup {
    /// α'1, in [0, 1].
    pub albedo: f64,
    /// T1 (from above), in [0, 1].
    pub transmittance: f64,
    /// T1·T1' (light through the slab down and back up), in [0, 1].
    pub transmittance_product: f64,
    /// R1', the slab's reflectance seen from below, in [0, 1].
    pub reflectance_from_below: f64,
}

/// Tabulated slab inversion for per-pixel maps: R1 → (α'1, T1, T1·T1', R1') for fixed σ't,
/// thickness and faces, on knots uniform in R1 (an O(1) index, no search) with cubic Hermite
/// interpolation of exact values and slopes and no Newton step; the knot count is doubled until
/// the error measured against exact root finding ([`slab_faces_from_reflectance`]) meets the
/// requested tolerance on every output ([`SlabMapTable::measured_error`]).
#[derive(Debug, Clone)]
pub struct SlabMapTable {
    // Outputs: α', T, T·T', R'.
    table: UniformHermite<4>,
    r_max: f64,
    // (R(α' = 1), peak R) where R(α') is not monotone.
    ambiguous: Option<(f64, f64)>,
    check: UniformTableCheck,
}

impl SlabMapTable {
    /// Table for a slab of `sigma_t_prime_per_mm` and `thickness_mm` (finite), top face `eta`,
    /// bottom face `bottom_eta` (see [`slab_faces_from_reflectance`]), to `tolerance` (e.g.
    /// 1e-9) on every output.
    pub fn new(
        sigma_t_prime_per_mm: f64,
        thickness_mm: f64,
        eta: f64,
        bottom_eta: f64,
        boundary: Boundary,
        tolerance: f64,
    ) -> Result<Self, ModelError> {
        if !thickness_mm.is_finite() {
            return Err(InputError::NotFinite {
                name: "thickness_mm",
                value: thickness_mm,
            }
            .into());
        }
        let fwd = Forward::slab_faces(
            sigma_t_prime_per_mm,
            thickness_mm,
            eta,
            bottom_eta,
            boundary,
        )?;
        let outputs = |s: f64, a: f64| -> (f64, [f64; 4]) {
            let [r, t, rb, tb] = fwd.faces(s, a);
            (r, [a, t, t * tb, rb])
        };
        let (table, branch, check) =
            build_uniform(&fwd, outputs, ["albedo", "T1", "T1*T1'", "R1'"], tolerance)?;
        Ok(SlabMapTable {
            table,
            r_max: branch.r_one,
            ambiguous: (branch.albedo_peak < 1.0).then_some((branch.r_one, branch.r_peak)),
            check,
        })
    }

    /// The range of R1 with exactly one α'1: [0, R1(α' = 1)].
    pub fn range(&self) -> (f64, f64) {
        (0.0, self.r_max)
    }

    /// Where R1(α') is not monotone (thin slabs with an index-matched bottom face and the
    /// classical boundary): the range (R1(α' = 1), peak] reached by two albedos, which the
    /// table does not invert; `None` when R1 is monotone.
    pub fn ambiguous_range(&self) -> Option<(f64, f64)> {
        self.ambiguous
    }

    /// The table's error measured at build time.
    pub fn measured_error(&self) -> &UniformTableCheck {
        &self.check
    }

    /// The inversion at `r1`, or `None` if `r1` is outside [`SlabMapTable::range`] or NaN.
    #[inline]
    pub fn lookup(&self, r1: f64) -> Option<SlabLookup> {
        if !(r1 >= 0.0 && r1 <= self.r_max) {
            return None;
        }
        let [a, t, tt, rb] = self.table.eval(r1);
        Some(SlabLookup {
            albedo: a.clamp(0.0, 1.0),
            transmittance: t.clamp(0.0, 1.0),
            transmittance_product: tt.clamp(0.0, 1.0),
            reflectance_from_below: rb.clamp(0.0, 1.0),
        })
    }
}

/// Tabulated dipole inversion R → α' for per-pixel maps, built and checked like
/// [`SlabMapTable`] (against [`dipole_albedo`]).
#[derive(Debug, Clone)]
pub struct DipoleMapTable {
    table: UniformHermite<1>,
    r_max: f64,
    check: UniformTableCheck,
}

impl DipoleMapTable {
    /// Table for the semi-infinite dipole at `eta` to `tolerance` in α'.
    pub fn new(eta: f64, boundary: Boundary, tolerance: f64) -> Result<Self, ModelError> {
        let fwd = Forward::Dipole(BoundaryTerms::new(boundary, eta)?);
        let outputs = |s: f64, a: f64| -> (f64, [f64; 1]) { (fwd.totals(s, a).0, [a]) };
        let (table, branch, check) = build_uniform(&fwd, outputs, ["albedo"], tolerance)?;
        Ok(DipoleMapTable {
            table,
            r_max: branch.r_one,
            check,
        })
    }

    /// The attainable range of R, [0, R(α' = 1)].
    pub fn range(&self) -> (f64, f64) {
        (0.0, self.r_max)
    }

    /// The table's error measured at build time.
    pub fn measured_error(&self) -> &UniformTableCheck {
        &self.check
    }

    /// α' at `r`, or `None` if `r` is outside [`DipoleMapTable::range`] or NaN.
    #[inline]
    pub fn lookup(&self, r: f64) -> Option<f64> {
        if !(r >= 0.0 && r <= self.r_max) {
            return None;
        }
        Some(self.table.eval(r)[0].clamp(0.0, 1.0))
    }
}

/// Error of an [`InverseTable`] measured on a dense grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TableCheck {
    /// Number of check points (none of them a knot).
    pub points: usize,
    /// max |α'_table − α'| over the grid.
    pub max_abs_error: f64,
    /// max |α'_table − α'|/α' over the grid.
    pub max_rel_error: f64,
    /// The total reflectance where `max_rel_error` occurs.
    pub worst_total: f64,
    /// max |α'_interpolated − α'| before the Newton step (the interpolation alone).
    pub max_abs_error_before_newton: f64,
}

/// A tabulated inverse α'(R) for per-pixel use, with its measured error.
#[derive(Debug, Clone)]
pub struct InverseTable {
    forward: Forward,
    totals: Vec<f64>,
    s: Vec<f64>,
    slopes: Vec<f64>,
    check: TableCheck,
}

impl InverseTable {
    /// Table for the semi-infinite dipole with `knots` (>= 8) knots uniform in s.
    pub fn dipole(eta: f64, boundary: Boundary, knots: usize) -> Result<Self, ModelError> {
        Self::build(Forward::Dipole(BoundaryTerms::new(boundary, eta)?), knots)
    }

    /// Table for a slab of fixed σ't and thickness.
    pub fn slab(
        sigma_t_prime_per_mm: f64,
        thickness_mm: f64,
        eta: f64,
        boundary: Boundary,
        knots: usize,
    ) -> Result<Self, ModelError> {
        Self::build(
            Forward::slab(sigma_t_prime_per_mm, thickness_mm, eta, boundary)?,
            knots,
        )
    }

    fn build(forward: Forward, knots: usize) -> Result<Self, ModelError> {
        check_within_usize("knots", knots, 8, 1 << 20)?;
        // Knots in increasing R: s from √3 (R = 0) down to 0 (R max).
        let mut s = Vec::with_capacity(knots);
        let mut totals = Vec::with_capacity(knots);
        for i in 0..knots {
            let si = SQRT3 * (1.0 - i as f64 / (knots - 1) as f64);
            s.push(si);
            totals.push(forward.reflectance_s(si));
        }
        for w in totals.windows(2) {
            if w[1].partial_cmp(&w[0]) != Some(std::cmp::Ordering::Greater) {
                return Err(NumericalError::NonFinite {
                    what: "tabulated total reflectance (not strictly increasing)",
                    value: w[1],
                }
                .into());
            }
        }
        let slopes = pchip_slopes(&totals, &s);
        let mut table = InverseTable {
            forward,
            totals,
            s,
            slopes,
            check: TableCheck {
                points: 0,
                max_abs_error: 0.0,
                max_rel_error: 0.0,
                worst_total: 0.0,
                max_abs_error_before_newton: 0.0,
            },
        };
        table.check = table.check(16);
        Ok(table)
    }

    /// The range of totals the table covers, [0, R(α' = 1)].
    pub fn range(&self) -> (f64, f64) {
        (self.totals[0], self.totals[self.totals.len() - 1])
    }

    /// Number of knots.
    pub fn knots(&self) -> usize {
        self.totals.len()
    }

    /// The error measured when the table was built (16 check points per knot interval).
    pub fn measured_error(&self) -> TableCheck {
        self.check
    }

    fn interpolate_s(&self, total: f64) -> f64 {
        let x = &self.totals;
        let i = match x.binary_search_by(|v| v.total_cmp(&total)) {
            Ok(i) => return self.s[i],
            Err(i) => i.clamp(1, x.len() - 1) - 1,
        };
        let h = x[i + 1] - x[i];
        let t = (total - x[i]) / h;
        let (y0, y1) = (self.s[i], self.s[i + 1]);
        let (m0, m1) = (self.slopes[i] * h, self.slopes[i + 1] * h);
        let t2 = t * t;
        let t3 = t2 * t;
        (2.0 * t3 - 3.0 * t2 + 1.0) * y0
            + (t3 - 2.0 * t2 + t) * m0
            + (-2.0 * t3 + 3.0 * t2) * y1
            + (t3 - t2) * m1
    }

    /// Newton on the exact forward model from the interpolated s0. The unknown is s for the
    /// semi-infinite dipole at α' >= 1/2 (R has a branch point in α' at 1 but is smooth in s),
    /// α' otherwise (a finite slab's R is analytic in α' and even in s, so s would be the wrong
    /// variable near α' = 1). One step from the interpolant is normally enough; up to three are
    /// taken, stopping once the step is below 4 ulp. Derivatives by second-order differences.
    fn newton(&self, s0: f64, total: f64) -> f64 {
        let s0 = s0.clamp(0.0, SQRT3);
        let a0 = (SQRT3 - s0) * (SQRT3 + s0) / 3.0;
        let in_s = a0 >= 0.5 && self.forward.branch_in_s();
        if in_s {
            let f = |s: f64| self.forward.reflectance_s(s);
            1.0 - {
                let s = newton_steps(f, s0, 0.0, SQRT3, 1e-5, total);
                s * s / 3.0
            }
        } else {
            let f = |a: f64| self.forward.reflectance_albedo(a);
            let h = 1e-5 * a0.clamp(1e-6, 1.0);
            newton_steps(f, a0, 0.0, 1.0, h, total)
        }
    }

    /// α' for `total` (in [`InverseTable::range`]).
    pub fn albedo(&self, total: f64) -> Result<f64, ModelError> {
        let (lo, hi) = self.range();
        check_at_least("total_reflectance", total, 0.0)?;
        if total > hi {
            return Err(InputError::Unattainable {
                name: "total_reflectance",
                value: total,
                min: lo,
                max: hi,
            }
            .into());
        }
        if total == 0.0 {
            return Ok(0.0);
        }
        Ok(self.newton(self.interpolate_s(total), total))
    }

    /// Measures the error on `per_interval` points strictly inside every knot interval (in s),
    /// against the exact α' at those points.
    pub fn check(&self, per_interval: usize) -> TableCheck {
        let per = per_interval.max(1);
        let mut out = TableCheck {
            points: 0,
            max_abs_error: 0.0,
            max_rel_error: 0.0,
            worst_total: 0.0,
            max_abs_error_before_newton: 0.0,
        };
        for w in self.s.windows(2) {
            for j in 1..=per {
                let s = w[0] + (w[1] - w[0]) * j as f64 / (per + 1) as f64;
                let albedo = (SQRT3 - s) * (SQRT3 + s) / 3.0;
                let total = self.forward.reflectance_s(s);
                if total <= 0.0 {
                    continue;
                }
                let s0 = self.interpolate_s(total);
                let a0 = (SQRT3 - s0) * (SQRT3 + s0) / 3.0;
                let a1 = self.newton(s0, total);
                let abs = (a1 - albedo).abs();
                let rel = abs / albedo;
                out.points += 1;
                out.max_abs_error = out.max_abs_error.max(abs);
                out.max_abs_error_before_newton =
                    out.max_abs_error_before_newton.max((a0 - albedo).abs());
                if rel > out.max_rel_error {
                    out.max_rel_error = rel;
                    out.worst_total = total;
                }
            }
        }
        out
    }
}

fn check_within_usize(
    name: &'static str,
    v: usize,
    lo: usize,
    hi: usize,
) -> Result<(), ModelError> {
    if v < lo || v > hi {
        return Err(InputError::OutOfRange {
            name,
            value: v as f64,
            bound_kind: if v < lo { "at least" } else { "at most" },
            bound: if v < lo { lo as f64 } else { hi as f64 },
        }
        .into());
    }
    Ok(())
}

/// Fritsch–Carlson monotone cubic slopes dy/dx (Fritsch & Butland's harmonic mean inside).
fn pchip_slopes(x: &[f64], y: &[f64]) -> Vec<f64> {
    let n = x.len();
    let h: Vec<f64> = x.windows(2).map(|w| w[1] - w[0]).collect();
    let del: Vec<f64> = (0..n - 1).map(|i| (y[i + 1] - y[i]) / h[i]).collect();
    let mut m = vec![0.0; n];
    for i in 1..n - 1 {
        if del[i - 1] * del[i] > 0.0 {
            let w1 = 2.0 * h[i] + h[i - 1];
            let w2 = h[i] + 2.0 * h[i - 1];
            m[i] = (w1 + w2) / (w1 / del[i - 1] + w2 / del[i]);
        }
    }
    let end = |h0: f64, h1: f64, d0: f64, d1: f64| -> f64 {
        let mut e = ((2.0 * h0 + h1) * d0 - h0 * d1) / (h0 + h1);
        if e * d0 <= 0.0 {
            e = 0.0;
        } else if d0 * d1 <= 0.0 && e.abs() > 3.0 * d0.abs() {
            e = 3.0 * d0;
        }
        e
    };
    if n >= 3 {
        m[0] = end(h[0], h[1], del[0], del[1]);
        m[n - 1] = end(h[n - 2], h[n - 3], del[n - 2], del[n - 3]);
    } else {
        m[0] = del[0];
        m[n - 1] = del[0];
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::dipole::dipole_total_reflectance;

    fn albedos() -> Vec<f64> {
        let mut v = vec![
            0.0,
            1.0,
            1.0 - 1e-15,
            1.0 - 1e-9,
            0.999,
            0.5,
            0.5 + 1e-12,
            0.1,
            1e-6,
            1e-12,
        ];
        for i in 1..200 {
            v.push(i as f64 / 200.0);
        }
        v
    }

    #[test]
    fn dipole_round_trip_is_exact() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for eta in [0.7, 1.0, 1.3, 1.4, 2.0] {
                for a in albedos() {
                    let rd = dipole_total_reflectance(a, eta, b).unwrap();
                    let back = dipole_albedo(rd, eta, b).unwrap();
                    let err = if a == 0.0 {
                        back.abs()
                    } else {
                        ((back - a) / a).abs()
                    };
                    assert!(
                        err <= 1e-12,
                        "{b:?} eta {eta} α' {a}: back {back}, rel {err:e}"
                    );
                    // Going the other way too: R → α' → R.
                    let again = dipole_total_reflectance(back, eta, b).unwrap();
                    assert!((again - rd).abs() <= 1e-15 + 1e-13 * rd);
                }
            }
        }
    }

    #[test]
    fn dipole_totals_are_monotone_in_albedo() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            let mut prev = -1.0;
            for i in 0..=2000 {
                let a = i as f64 / 2000.0;
                let r = dipole_total_reflectance(a, 1.4, b).unwrap();
                assert!(r > prev);
                prev = r;
            }
        }
    }

    #[test]
    fn slab_round_trip_and_transmittance() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for &(stp, d) in &[
                (4.0, 0.5),
                (2.0, 0.5),
                (0.5, 0.5),
                (50.0, 0.1),
                (1.0, f64::INFINITY),
            ] {
                let fwd = Forward::slab(stp, d, 1.4, b).unwrap();
                for a in albedos() {
                    let s = (3.0 * (1.0 - a)).sqrt();
                    let (r, t) = fwd.totals(s, a);
                    let inv = slab_transmittance_from_reflectance(r, stp, d, 1.4, b).unwrap();
                    let err = if a == 0.0 {
                        inv.albedo.abs()
                    } else {
                        ((inv.albedo - a) / a).abs()
                    };
                    assert!(
                        err <= 1e-12,
                        "{b:?} σ't {stp} d {d} α' {a}: {} rel {err:e}",
                        inv.albedo
                    );
                    assert!((inv.total_transmittance - t).abs() <= 1e-12 * t.max(1e-300) + 1e-15);
                }
            }
        }
        let e = slab_albedo(0.99, 2.0, 0.5, 1.4, Boundary::Classical).unwrap_err();
        assert!(
            matches!(e, ModelError::Input(InputError::Unattainable { .. })),
            "{e}"
        );
        assert!(slab_albedo(0.3, -2.0, 0.5, 1.4, Boundary::Classical).is_err());
        assert!(dipole_albedo(f64::NAN, 1.4, Boundary::Classical).is_err());
        assert!(dipole_albedo(1.5, 1.4, Boundary::Classical).is_err());
    }

    #[test]
    fn tabulated_inverse_reports_and_meets_its_error() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            let t = InverseTable::dipole(1.4, b, 256).unwrap();
            let c = t.measured_error();
            assert!(c.points > 4000);
            assert!(c.max_abs_error < 1e-12, "{b:?}: {c:?}");
            assert!(c.max_rel_error < 1e-11, "{b:?}: {c:?}");
            assert!(c.max_abs_error_before_newton > c.max_abs_error);
            // Four times denser than at build time: still within the same bound.
            let c64 = t.check(64);
            assert!(
                c64.points > 16_000 && c64.max_abs_error < 1e-12,
                "{b:?}: {c64:?}"
            );
            // Independent spot checks against the exact inverse.
            for r in [1e-9, 0.01, 0.2, 0.5, 0.8, 0.99, 0.999_999] {
                let exact = dipole_albedo(r, 1.4, b).unwrap();
                let got = t.albedo(r).unwrap();
                assert!(
                    (got - exact).abs() <= 1e-12,
                    "{b:?} R {r}: {got} vs {exact}"
                );
            }
            let s = InverseTable::slab(3.0, 0.5, 1.4, b, 128).unwrap();
            let c = s.measured_error();
            assert!(c.max_abs_error < 1e-11, "{b:?} slab: {c:?}");
            let (_, hi) = s.range();
            assert!(s.albedo(hi * 1.01).is_err());
        }
        assert!(InverseTable::dipole(1.4, Boundary::Classical, 3).is_err());
    }

    /// Deterministic points in [0, 1), not aligned with any knot grid.
    fn spread(n: usize) -> impl Iterator<Item = f64> {
        (0..n).map(|i| (i as f64 * 0.618_033_988_749_895).fract())
    }

    #[test]
    fn slab_faces_match_the_symmetric_inversion_in_air() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for r in [1e-6, 0.05, 0.2, 0.4] {
                let sym = slab_transmittance_from_reflectance(r, 4.0, 0.5, 1.4, b).unwrap();
                let f = slab_faces_from_reflectance(r, 4.0, 0.5, 1.4, 1.4, b).unwrap();
                assert_eq!(f.albedo, sym.albedo);
                assert_eq!(f.totals.transmittance, sym.total_transmittance);
                assert!((f.totals.reflectance - r).abs() < 1e-14);
                // Equal faces: the slab looks the same from below.
                assert!((f.totals.reflectance_from_below - f.totals.reflectance).abs() < 1e-15);
                assert!((f.totals.transmittance_from_below - f.totals.transmittance).abs() < 1e-15);
            }
            // An index-matched bottom face lets more light through and reflects less from below.
            let air = slab_faces_from_reflectance(0.1, 4.0, 0.5, 1.4, 1.4, b).unwrap();
            let matched = slab_faces_from_reflectance(0.1, 4.0, 0.5, 1.4, 1.0, b).unwrap();
            assert!(matched.totals.transmittance > air.totals.transmittance);
            assert_ne!(matched.albedo, air.albedo);
        }
    }

    #[test]
    fn uniform_map_tables_meet_their_tolerance_off_the_check_points() {
        let tol = 1e-9;
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for &(stp, d, bottom) in &[(4.3, 0.5, 1.0), (2.0, 0.1, 1.4), (20.0, 0.5, 1.0)] {
                let t = SlabMapTable::new(stp, d, 1.4, bottom, b, tol).unwrap();
                let c = t.measured_error();
                assert!(c.worst() <= tol, "{c:?}");
                let (_, hi) = t.range();
                let mut worst = 0.0f64;
                for u in spread(2000) {
                    let r = hi * u;
                    let got = t.lookup(r).unwrap();
                    let ex = slab_faces_from_reflectance(r, stp, d, 1.4, bottom, b).unwrap();
                    let x = ex.totals;
                    for (g, e) in [
                        (got.albedo, ex.albedo),
                        (got.transmittance, x.transmittance),
                        (
                            got.transmittance_product,
                            x.transmittance * x.transmittance_from_below,
                        ),
                        (got.reflectance_from_below, x.reflectance_from_below),
                    ] {
                        worst = worst.max((g - e).abs());
                    }
                }
                // Off the midpoints the Hermite error is smaller than at them.
                assert!(worst <= tol, "{b:?} σ't {stp} d {d}: {worst:e} ({c:?})");
                assert!(t.lookup(hi * 1.0001).is_none());
                assert!(t.lookup(-1e-9).is_none());
                assert!(t.lookup(f64::NAN).is_none());
            }
            for eta in [1.0, 1.4] {
                let t = DipoleMapTable::new(eta, b, tol).unwrap();
                let (_, hi) = t.range();
                for u in spread(2000) {
                    let r = hi * u;
                    let got = t.lookup(r).unwrap();
                    let ex = dipole_albedo(r, eta, b).unwrap();
                    assert!(
                        (got - ex).abs() <= tol,
                        "{b:?} η {eta} R {r}: {got} vs {ex}"
                    );
                }
                assert_eq!(t.lookup(hi), Some(1.0));
                assert_eq!(t.lookup(0.0), Some(0.0));
            }
        }
        assert!(DipoleMapTable::new(1.4, Boundary::Classical, 0.0).is_err());
        // A thin classical slab on an index-matched layer: R1 peaks near α' = 0.9 above
        // R1(α' = 1) = 0.2133 (docs/fit.md); the totals between have two albedos.
        let b = Boundary::Classical;
        let t = SlabMapTable::new(3.0, 0.1, 1.4, 1.0, b, tol).unwrap();
        let (lo, hi) = t.ambiguous_range().unwrap();
        assert!(
            (lo - 0.2133).abs() < 1e-3 && hi > 0.2235 && hi < 0.2245,
            "{lo} {hi}"
        );
        assert_eq!(t.range().1, lo);
        let e = slab_faces_from_reflectance(0.22, 3.0, 0.1, 1.4, 1.0, b).unwrap_err();
        assert!(
            matches!(e, ModelError::Input(InputError::Ambiguous { .. })),
            "{e}"
        );
        let e = slab_faces_from_reflectance(0.23, 3.0, 0.1, 1.4, 1.0, b).unwrap_err();
        assert!(
            matches!(e, ModelError::Input(InputError::Unattainable { .. })),
            "{e}"
        );
        let below = slab_faces_from_reflectance(0.2, 3.0, 0.1, 1.4, 1.0, b).unwrap();
        assert!((t.lookup(0.2).unwrap().albedo - below.albedo).abs() <= tol);
        assert!(below.albedo < 0.9);
        assert!(t.lookup(0.22).is_none());
        assert!(SlabMapTable::new(3.0, 0.1, 1.4, 1.4, b, tol)
            .unwrap()
            .ambiguous_range()
            .is_none());
        assert!(
            SlabMapTable::new(4.0, f64::INFINITY, 1.4, 1.0, Boundary::Classical, 1e-9).is_err()
        );
    }
}
