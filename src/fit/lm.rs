//! A small Levenberg–Marquardt least-squares solver for a few (≤ [`MAX_PARAMS`]) parameters
//! with box bounds.
//!
//! The problem is a residual vector r(p) (already weighted: r_i = (model_i − data_i)/σ_i), the
//! cost ½‖r‖². Each parameter is fitted in a transformed coordinate t (its own value, or its
//! natural logarithm for scale parameters such as σ't, [`Scale`]); the box [lower, upper] is
//! enforced by projecting every trial point onto it (projected LM), so the Jacobian stays
//! well-conditioned next to a bound and a parameter that ends on a bound is reported as such.
//! The Jacobian is taken by central differences in t. The damping follows Nielsen's rule
//! (λ scaled by max(1/3, 1 − (2ρ − 1)³) after a good step, doubled-and-doubling after a bad
//! one) on Marquardt's diagonal scaling.
//!
//! Not converging is a result: [`FitOutcome::stop`] says why the solver stopped. A residual
//! evaluation that fails (the model rejected the parameters, or produced a non-finite value)
//! counts as an infinite cost, so the trial step is rejected; nothing NaN escapes.
//!
//! Uncertainties are the square roots of the diagonal of (JᵀJ)⁻¹ at the solution (the residuals
//! carry the weights), multiplied by the reduced χ² = 2·cost/(m − n) when the data had no
//! uncertainties of their own ([`LmSettings::absolute_weights`] false).

use serde::Serialize;

/// Most parameters the solver handles (the normal equations are solved densely).
pub const MAX_PARAMS: usize = 6;

/// The gradient cosine below which a step shrunk by rejections still counts as converged.
const LOOSE_GTOL: f64 = 1e-3;

/// The coordinate a parameter is fitted in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Scale {
    /// t = p.
    Linear,
    /// t = ln p (p > 0): for coefficients and lengths, whose relative error matters.
    #[default]
    Log,
}

/// One free parameter: its start and its box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamSpec {
    /// The parameter's name, with its unit (`sigma_t_prime_per_mm`).
    pub name: &'static str,
    /// Starting value (projected into the box).
    pub initial: f64,
    /// Lower bound (> 0 for [`Scale::Log`]).
    pub lower: f64,
    /// Upper bound.
    pub upper: f64,
    /// The fitted coordinate.
    pub scale: Scale,
}

impl ParamSpec {
    /// A log-scaled parameter in [lower, upper].
    pub fn log(name: &'static str, initial: f64, lower: f64, upper: f64) -> Self {
        Self {
            name,
            initial,
            lower,
            upper,
            scale: Scale::Log,
        }
    }

    fn t_of(self, p: f64) -> f64 {
        match self.scale {
            Scale::Linear => p,
            Scale::Log => p.ln(),
        }
    }

    fn p_of(self, t: f64) -> f64 {
        match self.scale {
            Scale::Linear => t,
            Scale::Log => t.exp(),
        }
    }

    /// dp/dt at t.
    fn dp_dt(self, t: f64) -> f64 {
        match self.scale {
            Scale::Linear => 1.0,
            Scale::Log => t.exp(),
        }
    }

    fn t_bounds(self) -> (f64, f64) {
        (self.t_of(self.lower), self.t_of(self.upper))
    }
}

/// Solver settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LmSettings {
    /// Most iterations (accepted or rejected Jacobian updates).
    pub max_iterations: usize,
    /// Gradient test: stop when every |(Jᵀr)_j| ≤ gtol·‖J_j‖·‖r‖ (the cosine between the
    /// residual and each Jacobian column).
    pub gtol: f64,
    /// Step test: stop when ‖Δt‖ ≤ xtol·(‖t‖ + xtol).
    pub xtol: f64,
    /// Cost test: stop when an accepted step lowers the cost by less than ftol relative, and
    /// the model predicted no more.
    pub ftol: f64,
    /// Central-difference step in t (for a log-scaled parameter, a relative step in p).
    pub diff_step: f64,
    /// Initial damping relative to the largest diagonal of JᵀJ.
    pub initial_damping: f64,
    /// Whether the residuals' weights are absolute (the data had their own uncertainties); if
    /// not, the covariance is scaled by the reduced χ².
    pub absolute_weights: bool,
}

impl Default for LmSettings {
    fn default() -> Self {
        Self {
            max_iterations: 60,
            gtol: 1e-10,
            xtol: 1e-10,
            ftol: 1e-14,
            diff_step: 1e-4,
            initial_damping: 1e-3,
            absolute_weights: false,
        }
    }
}

/// Which convergence test was met.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Criterion {
    /// The gradient test (`gtol`).
    Gradient,
    /// The step test (`xtol`).
    Step,
    /// The cost test (`ftol`), or a zero residual.
    Cost,
}

/// Why the solver stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// A convergence test was met.
    Converged(Criterion),
    /// `max_iterations` ran out first.
    MaxIterations,
    /// No step lowered the cost even with very strong damping (a bound, a kink, or noise in
    /// the model at the scale of the finite-difference step).
    Stalled,
    /// The model could not be evaluated at the start.
    InvalidStart,
}

impl StopReason {
    /// Whether a convergence test was met.
    pub fn converged(&self) -> bool {
        matches!(self, StopReason::Converged(_))
    }
}

/// The result of [`minimize`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FitOutcome {
    /// Parameter names, in order.
    pub names: Vec<&'static str>,
    /// The parameters at the end (the start if the start could not be evaluated).
    pub params: Vec<f64>,
    /// One-sigma uncertainties of `params`; `None` where JᵀJ is singular or the cost is
    /// infinite.
    pub uncertainties: Option<Vec<f64>>,
    /// Covariance of `params` (row-major, n × n); `None` with `uncertainties`.
    pub covariance: Option<Vec<Vec<f64>>>,
    /// ½‖r‖² at the end (`f64::INFINITY` only for [`StopReason::InvalidStart`]; serialised as
    /// null then).
    pub cost: f64,
    /// ½‖r‖² at the start.
    pub initial_cost: f64,
    /// 2·cost/(m − n), the reduced χ² (0 when m ≤ n).
    pub reduced_chi2: f64,
    /// Iterations taken.
    pub iterations: usize,
    /// Residual evaluations, including those of the Jacobian.
    pub evaluations: usize,
    /// Why it stopped.
    pub stop: StopReason,
    /// Per parameter: whether it ended on a bound of its box.
    pub at_bound: Vec<bool>,
    /// Number of residuals (m).
    pub residuals: usize,
}

/// Minimises ½‖r(p)‖² over the box of `params`. `residuals(p, out)` fills `out` (length
/// `m`, cleared by the caller's closure or overwritten) and returns false when the model cannot
/// be evaluated at p. Parameters beyond [`MAX_PARAMS`] or an empty list give
/// [`StopReason::InvalidStart`].
pub fn minimize<F>(
    params: &[ParamSpec],
    m: usize,
    settings: &LmSettings,
    mut residuals: F,
) -> FitOutcome
where
    F: FnMut(&[f64], &mut [f64]) -> bool,
{
    let n = params.len();
    let names: Vec<&'static str> = params.iter().map(|p| p.name).collect();
    let bounds: Vec<(f64, f64)> = params.iter().map(|p| p.t_bounds()).collect();
    let clamp = |t: &mut [f64]| {
        for (x, &(lo, hi)) in t.iter_mut().zip(&bounds) {
            *x = if x.is_nan() { lo } else { x.clamp(lo, hi) };
        }
    };
    let mut t: Vec<f64> = params.iter().map(|p| p.t_of(p.initial)).collect();
    clamp(&mut t);
    let to_p = |t: &[f64]| -> Vec<f64> { params.iter().zip(t).map(|(s, &x)| s.p_of(x)).collect() };
    let mut evaluations = 0usize;
    let mut eval = |t: &[f64], out: &mut [f64], evaluations: &mut usize| -> f64 {
        *evaluations += 1;
        let p = to_p(t);
        if !residuals(&p, out) {
            return f64::INFINITY;
        }
        let c = 0.5 * out.iter().map(|r| r * r).sum::<f64>();
        if c.is_finite() {
            c
        } else {
            f64::INFINITY
        }
    };
    let bad_box = n == 0
        || n > MAX_PARAMS
        || m == 0
        || bounds
            .iter()
            .any(|&(lo, hi)| !(lo.is_finite() && hi.is_finite() && lo <= hi));
    let mut r = vec![0.0; m];
    let initial_cost = if bad_box {
        f64::INFINITY
    } else {
        eval(&t, &mut r, &mut evaluations)
    };
    let finish =
        |t: &[f64], cost: f64, iterations, evaluations, stop, cov: Option<Vec<Vec<f64>>>| {
            let p = to_p(t);
            let at_bound = t
                .iter()
                .zip(&bounds)
                .map(|(&x, &(lo, hi))| x <= lo || x >= hi)
                .collect();
            let reduced_chi2 = if m > n && cost.is_finite() {
                2.0 * cost / (m - n) as f64
            } else {
                0.0
            };
            let uncertainties = cov.as_ref().map(|c| {
                (0..c.len())
                    .map(|i| c[i][i].max(0.0).sqrt())
                    .collect::<Vec<f64>>()
            });
            FitOutcome {
                names: names.clone(),
                params: p,
                uncertainties,
                covariance: cov,
                cost,
                initial_cost,
                reduced_chi2,
                iterations,
                evaluations,
                stop,
                at_bound,
                residuals: m,
            }
        };
    if !initial_cost.is_finite() {
        return finish(
            &t,
            f64::INFINITY,
            0,
            evaluations,
            StopReason::InvalidStart,
            None,
        );
    }
    let mut cost = initial_cost;
    let mut jac = vec![vec![0.0; m]; n];
    let mut scratch_p = vec![0.0; m];
    let mut scratch_m = vec![0.0; m];
    let mut r_new = vec![0.0; m];
    let mut lambda = -1.0f64;
    let mut nu = 2.0;
    let mut stop = StopReason::MaxIterations;
    let mut iterations = 0;
    'outer: while iterations < settings.max_iterations {
        iterations += 1;
        jacobian(
            &t,
            &bounds,
            settings.diff_step,
            &r,
            &mut jac,
            &mut scratch_p,
            &mut scratch_m,
            &mut |t, out| eval(t, out, &mut evaluations),
        );
        let (a, g) = normal_equations(&jac, &r);
        if cost == 0.0 {
            stop = StopReason::Converged(Criterion::Cost);
            break;
        }
        let rnorm = (2.0 * cost).sqrt();
        // The projected gradient: a component pushing against an active bound does not count.
        let grad_small = (0..n).all(|j| {
            let (lo, hi) = bounds[j];
            let blocked = (t[j] <= lo && g[j] > 0.0) || (t[j] >= hi && g[j] < 0.0);
            blocked || g[j].abs() <= settings.gtol * a[j][j].sqrt() * rnorm
        });
        if grad_small {
            stop = StopReason::Converged(Criterion::Gradient);
            break;
        }
        let max_diag = (0..n).map(|j| a[j][j]).fold(0.0f64, f64::max);
        if max_diag == 0.0 {
            stop = StopReason::Stalled;
            break;
        }
        if lambda < 0.0 {
            lambda = settings.initial_damping * max_diag;
        }
        let mut rejected = 0usize;
        loop {
            let mut mtx = a.clone();
            for (j, row) in mtx.iter_mut().enumerate() {
                row[j] += lambda * a[j][j].max(1e-12 * max_diag);
            }
            let neg_g: Vec<f64> = g.iter().map(|x| -x).collect();
            let Some(step) = cholesky_solve(&mtx, &neg_g) else {
                lambda *= nu;
                nu *= 2.0;
                if lambda > 1e20 * max_diag {
                    stop = StopReason::Stalled;
                    break 'outer;
                }
                continue;
            };
            let mut t_new: Vec<f64> = t.iter().zip(&step).map(|(x, d)| x + d).collect();
            clamp(&mut t_new);
            let delta: Vec<f64> = t_new.iter().zip(&t).map(|(a, b)| a - b).collect();
            let dnorm = norm(&delta);
            if dnorm <= settings.xtol * (norm(&t) + settings.xtol) {
                // A step that is small only because rejections raised the damping is no sign
                // of a minimum (an infeasible region next to the point does the same), unless
                // the gradient is nearly orthogonal to the residual anyway.
                let nearly_flat = (0..n).all(|j| g[j].abs() <= LOOSE_GTOL * a[j][j].sqrt() * rnorm);
                stop = if rejected == 0 || nearly_flat {
                    StopReason::Converged(Criterion::Step)
                } else {
                    StopReason::Stalled
                };
                break 'outer;
            }
            let c_new = eval(&t_new, &mut r_new, &mut evaluations);
            // Predicted reduction of the linear model along the projected step.
            let ad = matvec(&a, &delta);
            let pred = -(dot(&g, &delta) + 0.5 * dot(&delta, &ad));
            if c_new < cost {
                let actual = cost - c_new;
                let rho = if pred > 0.0 { actual / pred } else { 1.0 };
                let small = actual <= settings.ftol * cost && pred.abs() <= settings.ftol * cost;
                t = t_new;
                cost = c_new;
                std::mem::swap(&mut r, &mut r_new);
                lambda *= (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0);
                nu = 2.0;
                if small {
                    stop = StopReason::Converged(Criterion::Cost);
                    break 'outer;
                }
                break;
            }
            rejected += 1;
            lambda *= nu;
            nu *= 2.0;
            if lambda > 1e20 * max_diag {
                stop = StopReason::Stalled;
                break 'outer;
            }
        }
    }
    // Covariance at the final point, with a fresh Jacobian.
    jacobian(
        &t,
        &bounds,
        settings.diff_step,
        &r,
        &mut jac,
        &mut scratch_p,
        &mut scratch_m,
        &mut |t, out| eval(t, out, &mut evaluations),
    );
    let (a, _) = normal_equations(&jac, &r);
    let cov = invert_spd(&a).and_then(|ct| {
        let s2 = if settings.absolute_weights {
            1.0
        } else if m > n {
            2.0 * cost / (m - n) as f64
        } else {
            return None;
        };
        let d: Vec<f64> = params.iter().zip(&t).map(|(s, &x)| s.dp_dt(x)).collect();
        let c: Vec<Vec<f64>> = (0..n)
            .map(|i| (0..n).map(|j| ct[i][j] * s2 * d[i] * d[j]).collect())
            .collect();
        c.iter().flatten().all(|v| v.is_finite()).then_some(c)
    });
    finish(&t, cost, iterations, evaluations, stop, cov)
}

/// Central differences in t (one-sided at a bound or where one side cannot be evaluated; a
/// column is zero where neither side can).
#[allow(clippy::too_many_arguments)]
fn jacobian(
    t: &[f64],
    bounds: &[(f64, f64)],
    h: f64,
    r0: &[f64],
    jac: &mut [Vec<f64>],
    rp: &mut [f64],
    rm: &mut [f64],
    eval: &mut dyn FnMut(&[f64], &mut [f64]) -> f64,
) {
    let mut tt = t.to_vec();
    for (j, col) in jac.iter_mut().enumerate() {
        let (lo, hi) = bounds[j];
        let up = (t[j] + h).min(hi);
        let dn = (t[j] - h).max(lo);
        tt[j] = up;
        let ok_p = up > t[j] && eval(&tt, rp).is_finite();
        tt[j] = dn;
        let ok_m = dn < t[j] && eval(&tt, rm).is_finite();
        tt[j] = t[j];
        match (ok_p, ok_m) {
            (true, true) => {
                for i in 0..col.len() {
                    col[i] = (rp[i] - rm[i]) / (up - dn);
                }
            }
            (true, false) => {
                for i in 0..col.len() {
                    col[i] = (rp[i] - r0[i]) / (up - t[j]);
                }
            }
            (false, true) => {
                for i in 0..col.len() {
                    col[i] = (r0[i] - rm[i]) / (t[j] - dn);
                }
            }
            (false, false) => col.iter_mut().for_each(|c| *c = 0.0),
        }
    }
}

fn normal_equations(jac: &[Vec<f64>], r: &[f64]) -> (Vec<Vec<f64>>, Vec<f64>) {
    let n = jac.len();
    let a = (0..n)
        .map(|i| (0..n).map(|j| dot(&jac[i], &jac[j])).collect())
        .collect();
    let g = (0..n).map(|i| dot(&jac[i], r)).collect();
    (a, g)
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn norm(a: &[f64]) -> f64 {
    dot(a, a).sqrt()
}

fn matvec(a: &[Vec<f64>], x: &[f64]) -> Vec<f64> {
    a.iter().map(|row| dot(row, x)).collect()
}

/// Lower-triangular Cholesky factor of a symmetric positive definite matrix.
fn cholesky(a: &[Vec<f64>]) -> Option<Vec<Vec<f64>>> {
    let n = a.len();
    let mut l = vec![vec![0.0; n]; n];
    for i in 0..n {
        for j in 0..=i {
            let s: f64 = (0..j).map(|k| l[i][k] * l[j][k]).sum();
            if i == j {
                let d = a[i][i] - s;
                if !(d > 0.0 && d.is_finite()) {
                    return None;
                }
                l[i][i] = d.sqrt();
            } else {
                l[i][j] = (a[i][j] - s) / l[j][j];
            }
        }
    }
    Some(l)
}

fn cholesky_solve(a: &[Vec<f64>], b: &[f64]) -> Option<Vec<f64>> {
    let l = cholesky(a)?;
    let n = b.len();
    let mut y = vec![0.0; n];
    for i in 0..n {
        let s: f64 = (0..i).map(|k| l[i][k] * y[k]).sum();
        y[i] = (b[i] - s) / l[i][i];
    }
    let mut x = vec![0.0; n];
    for i in (0..n).rev() {
        let s: f64 = (i + 1..n).map(|k| l[k][i] * x[k]).sum();
        x[i] = (y[i] - s) / l[i][i];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// Inverse of a symmetric positive definite matrix (None if it is not, numerically). The
/// matrix is equilibrated first so that a badly scaled but well-posed problem is not refused.
fn invert_spd(a: &[Vec<f64>]) -> Option<Vec<Vec<f64>>> {
    let n = a.len();
    let d: Vec<f64> = (0..n).map(|i| a[i][i].sqrt()).collect();
    if d.iter().any(|&x| !(x > 0.0 && x.is_finite())) {
        return None;
    }
    let s: Vec<Vec<f64>> = (0..n)
        .map(|i| (0..n).map(|j| a[i][j] / (d[i] * d[j])).collect())
        .collect();
    // A condition number beyond ~1e12 means the parameters are not separately identifiable.
    let l = cholesky(&s)?;
    let min_pivot = (0..n).map(|i| l[i][i]).fold(f64::INFINITY, f64::min);
    if min_pivot < 1e-6 {
        return None;
    }
    let mut inv = vec![vec![0.0; n]; n];
    for k in 0..n {
        let mut e = vec![0.0; n];
        e[k] = 1.0;
        let x = cholesky_solve(&s, &e)?;
        for i in 0..n {
            inv[i][k] = x[i] / (d[i] * d[k]);
        }
    }
    Some(inv)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// y = a·e^{−b x} sampled without noise: recovered to the solver's precision.
    #[test]
    fn exponential_is_recovered() {
        let xs: Vec<f64> = (0..30).map(|i| i as f64 * 0.2).collect();
        let (a0, b0) = (3.0, 0.7);
        let ys: Vec<f64> = xs.iter().map(|x| a0 * (-b0 * x).exp()).collect();
        let specs = [
            ParamSpec::log("a", 1.0, 1e-3, 1e3),
            ParamSpec::log("b", 3.0, 1e-3, 1e3),
        ];
        let out = minimize(&specs, xs.len(), &LmSettings::default(), |p, r| {
            for ((ri, x), y) in r.iter_mut().zip(&xs).zip(&ys) {
                *ri = (p[0] * (-p[1] * x).exp()).ln() - y.ln();
            }
            true
        });
        assert!(out.stop.converged(), "{:?}", out.stop);
        assert!((out.params[0] / a0 - 1.0).abs() < 1e-8, "{:?}", out.params);
        assert!((out.params[1] / b0 - 1.0).abs() < 1e-8, "{:?}", out.params);
        assert!(out.cost < 1e-16);
    }

    /// Rosenbrock as residuals (10(y − x²), 1 − x): a curved valley from a far start.
    #[test]
    fn rosenbrock_from_a_far_start() {
        let specs = [
            ParamSpec {
                name: "x",
                initial: -1.2,
                lower: -5.0,
                upper: 5.0,
                scale: Scale::Linear,
            },
            ParamSpec {
                name: "y",
                initial: 1.0,
                lower: -5.0,
                upper: 5.0,
                scale: Scale::Linear,
            },
        ];
        let settings = LmSettings {
            max_iterations: 200,
            ..LmSettings::default()
        };
        let out = minimize(&specs, 2, &settings, |p, r| {
            r[0] = 10.0 * (p[1] - p[0] * p[0]);
            r[1] = 1.0 - p[0];
            true
        });
        assert!(out.stop.converged(), "{:?}", out.stop);
        assert!((out.params[0] - 1.0).abs() < 1e-6 && (out.params[1] - 1.0).abs() < 1e-6);
    }

    /// A model that fails on half the domain: the failing steps are rejected, never NaN.
    #[test]
    fn failing_evaluations_are_rejected_not_propagated() {
        let specs = [ParamSpec {
            name: "x",
            initial: 3.0,
            lower: -10.0,
            upper: 10.0,
            scale: Scale::Linear,
        }];
        let out = minimize(&specs, 1, &LmSettings::default(), |p, r| {
            if p[0] < 0.5 {
                return false;
            }
            r[0] = p[0] - 0.2; // the minimum lies in the failing region
            true
        });
        assert!(out.params[0] >= 0.5 && out.params[0].is_finite());
        assert!(out.cost.is_finite());
        assert!(!out.params.iter().any(|v| v.is_nan()));
    }

    #[test]
    fn invalid_start_is_reported() {
        let specs = [ParamSpec::log("a", 1.0, 0.1, 10.0)];
        let out = minimize(&specs, 3, &LmSettings::default(), |_, _| false);
        assert_eq!(out.stop, StopReason::InvalidStart);
        assert!(out.uncertainties.is_none());
    }

    #[test]
    fn bound_is_respected_and_reported() {
        let specs = [ParamSpec::log("a", 1.0, 0.5, 2.0)];
        let out = minimize(&specs, 1, &LmSettings::default(), |p, r| {
            r[0] = p[0] - 5.0;
            true
        });
        assert!((out.params[0] - 2.0).abs() < 1e-12, "{:?}", out.params);
        assert_eq!(out.at_bound, vec![true]);
        assert!(out.stop.converged(), "{:?}", out.stop);
    }

    /// Linear regression with known σ: the covariance is the textbook (XᵀWX)⁻¹.
    #[test]
    fn covariance_matches_linear_regression() {
        let xs: Vec<f64> = (0..10).map(|i| i as f64).collect();
        let sigma = 0.5;
        // Exact line plus a fixed alternating perturbation.
        let ys: Vec<f64> = xs
            .iter()
            .enumerate()
            .map(|(i, x)| 1.0 + 2.0 * x + if i % 2 == 0 { 0.1 } else { -0.1 })
            .collect();
        let mk = |name, initial| ParamSpec {
            name,
            initial,
            lower: -100.0,
            upper: 100.0,
            scale: Scale::Linear,
        };
        let settings = LmSettings {
            absolute_weights: true,
            ..LmSettings::default()
        };
        let out = minimize(&[mk("c", 0.0), mk("m", 0.0)], 10, &settings, |p, r| {
            for ((ri, x), y) in r.iter_mut().zip(&xs).zip(&ys) {
                *ri = (p[0] + p[1] * x - y) / sigma;
            }
            true
        });
        let n = xs.len() as f64;
        let sx: f64 = xs.iter().sum();
        let sxx: f64 = xs.iter().map(|x| x * x).sum();
        let det = n * sxx - sx * sx;
        let var_m = sigma * sigma * n / det;
        let var_c = sigma * sigma * sxx / det;
        let u = out.uncertainties.unwrap();
        assert!((u[0] / var_c.sqrt() - 1.0).abs() < 1e-6, "{u:?}");
        assert!((u[1] / var_m.sqrt() - 1.0).abs() < 1e-6, "{u:?}");
    }

    #[test]
    fn unidentifiable_parameters_have_no_uncertainty() {
        let specs = [
            ParamSpec::log("a", 1.0, 1e-3, 1e3),
            ParamSpec::log("b", 1.0, 1e-3, 1e3),
        ];
        // Only the product a·b enters.
        let out = minimize(&specs, 3, &LmSettings::default(), |p, r| {
            for (i, ri) in r.iter_mut().enumerate() {
                *ri = (p[0] * p[1]).ln() - (2.0 + i as f64 * 0.01).ln();
            }
            true
        });
        assert!(out.uncertainties.is_none(), "{:?}", out.uncertainties);
        assert!(out.params.iter().all(|v| v.is_finite()));
    }
}
