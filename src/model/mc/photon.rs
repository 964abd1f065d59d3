//! Transport of one photon packet through the layer stack (MCML: Wang, Jacques & Zheng 1995).
//!
//! Coordinates: `z` is depth below the top surface, the beam enters at the origin along `+z`.
//! The free path is sampled in optical depth (`s = −ln ξ`, dimensionless) and spent layer by
//! layer: a path that reaches an interface moves there, keeps its unspent optical depth and
//! continues with the next layer's σt, which makes layer crossings exact.

use super::config::McConfig;
use super::fresnel::{critical_cos, fresnel};
use super::rng::Xoshiro256pp;
use super::tally::{BatchTally, Binners};

/// Where a traced photon's events go: the run's binned tallies ([`Tallying`]), or a
/// path-resolved sink (`mc::ExitSink`, for the transport tables).
pub(crate) trait Sink {
    /// `dw` deposited in layer `layer`.
    fn absorb(&mut self, layer: usize, dw: f64);
    /// Weight `w` leaves through the top (`up`) or bottom surface at (`x`, `y`), after
    /// `path_mm[0]` mm in the top layer and `path_mm[1]` mm in the layers below it.
    fn exit(&mut self, up: bool, x: f64, y: f64, w: f64, scattered: bool, path_mm: [f64; 2]);
    /// Weight dropped by the step cap or a degenerate path.
    fn lose(&mut self, w: f64);
    /// The photon ended after `steps` steps.
    fn photon_done(&mut self, steps: u64);
}

/// The run's binned tallies as a [`Sink`].
pub(crate) struct Tallying<'a> {
    pub(crate) binners: &'a Binners,
    pub(crate) tally: &'a mut BatchTally,
}

impl Sink for Tallying<'_> {
    #[inline]
    fn absorb(&mut self, layer: usize, dw: f64) {
        self.tally.absorbed[layer] += dw;
    }

    #[inline]
    fn exit(&mut self, up: bool, x: f64, y: f64, w: f64, scattered: bool, _path_mm: [f64; 2]) {
        self.tally.exit(self.binners, up, x, y, w, scattered);
    }

    #[inline]
    fn lose(&mut self, w: f64) {
        self.tally.lost += w;
    }

    #[inline]
    fn photon_done(&mut self, steps: u64) {
        self.tally.steps += steps;
        self.tally.photons += 1;
    }
}

/// Weight below which Russian roulette is played (MCML's `WEIGHT`).
pub const ROULETTE_THRESHOLD: f64 = 1e-4;
/// Survival probability in Russian roulette; a survivor's weight is divided by it, which keeps
/// the estimator unbiased.
pub const ROULETTE_CHANCE: f64 = 0.1;
/// A photon still alive after this many steps is dropped and its weight counted as `lost`
/// (reported, so a run that hits the cap says so rather than silently losing energy).
pub const MAX_STEPS_PER_PHOTON: u64 = 100_000_000;

/// Direction cosines this close to ±1 take the polar branch of the direction update (MCML's
/// `COSZERO`), avoiding a division by `sqrt(1 − uz²) → 0`.
const COS_ZERO: f64 = 1.0 - 1e-12;

/// Optical data of one layer, in the form the inner loop wants.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LayerOptics {
    z_top: f64,
    /// `+∞` for a semi-infinite layer.
    z_bot: f64,
    mu_t: f64,
    inv_mu_t: f64,
    /// σa/σt: the share of weight deposited at each interaction (0 in a clear layer).
    absorb: f64,
    scatters: bool,
    g: f64,
    n: f64,
    n_up: f64,
    n_down: f64,
    cos_crit_up: f64,
    cos_crit_down: f64,
}

/// The stack prepared for transport.
#[derive(Debug, Clone)]
pub(crate) struct Medium {
    layers: Vec<LayerOptics>,
    /// Specular reflectance at entry (normal incidence, first surface).
    pub(crate) specular: f64,
}

impl Medium {
    /// The stack of a validated configuration.
    pub(crate) fn new(cfg: &McConfig) -> Self {
        let nl = cfg.layers.len();
        let mut layers = Vec::with_capacity(nl);
        let mut z = 0.0;
        for (i, l) in cfg.layers.iter().enumerate() {
            let z_bot = match l.thickness_mm {
                Some(t) => z + t,
                None => f64::INFINITY,
            };
            let mu_t = l.sigma_a_per_mm + l.sigma_s_per_mm;
            let n_up = if i == 0 {
                cfg.n_above
            } else {
                cfg.layers[i - 1].n
            };
            let n_down = if i + 1 == nl {
                cfg.n_below
            } else {
                cfg.layers[i + 1].n
            };
            layers.push(LayerOptics {
                z_top: z,
                z_bot,
                mu_t,
                inv_mu_t: if mu_t > 0.0 {
                    1.0 / mu_t
                } else {
                    f64::INFINITY
                },
                absorb: if mu_t > 0.0 {
                    l.sigma_a_per_mm / mu_t
                } else {
                    0.0
                },
                scatters: l.sigma_s_per_mm > 0.0,
                g: l.g,
                n: l.n,
                n_up,
                n_down,
                cos_crit_up: critical_cos(l.n, n_up),
                cos_crit_down: critical_cos(l.n, n_down),
            });
            z = z_bot;
        }
        let specular = fresnel(cfg.n_above, cfg.layers[0].n, 1.0).0;
        Self { layers, specular }
    }

    /// Launches and follows one photon to its end, tallying into `t`; the photon is dropped
    /// (its weight `lost`) after `max_steps` steps. Returns the steps taken and whether the
    /// photon ended on its own.
    pub(crate) fn trace_capped(
        &self,
        rng: &mut Xoshiro256pp,
        b: &Binners,
        t: &mut BatchTally,
        max_steps: u64,
    ) -> (u64, bool) {
        self.trace_into(
            rng,
            &mut Tallying {
                binners: b,
                tally: t,
            },
            max_steps,
        )
    }

    /// [`Medium::trace_capped`] into any [`Sink`]; also tracks the path length spent in the
    /// top layer and below it.
    pub(crate) fn trace_into<S: Sink>(
        &self,
        rng: &mut Xoshiro256pp,
        t: &mut S,
        max_steps: u64,
    ) -> (u64, bool) {
        let mut ended = true;
        let last = self.layers.len() - 1;
        let mut w = 1.0 - self.specular;
        let (mut x, mut y, mut z) = (0.0f64, 0.0f64, 0.0f64);
        // Normal incidence: the refracted ray is still normal.
        let (mut ux, mut uy, mut uz) = (0.0f64, 0.0f64, 1.0f64);
        let mut li = 0usize;
        let mut s_left = 0.0f64;
        let mut scattered = false;
        let mut steps = 0u64;
        let mut path_mm = [0.0f64; 2];
        while w > 0.0 {
            steps += 1;
            if steps > max_steps {
                t.lose(w);
                ended = false;
                break;
            }
            let l = &self.layers[li];
            if s_left <= 0.0 {
                s_left = -rng.uniform_open0().ln();
            }
            let s = if l.mu_t > 0.0 {
                s_left * l.inv_mu_t
            } else {
                f64::INFINITY
            };
            let db = if uz > 0.0 {
                (l.z_bot - z) / uz
            } else if uz < 0.0 {
                (l.z_top - z) / uz
            } else {
                f64::INFINITY
            };
            if s < db {
                // Hop, drop, spin.
                x += s * ux;
                y += s * uy;
                z += s * uz;
                path_mm[usize::from(li > 0)] += s;
                s_left = 0.0;
                let dw = w * l.absorb;
                t.absorb(li, dw);
                w -= dw;
                if l.scatters {
                    let cos_t = hg_cos(l.g, rng.uniform());
                    let (cp, sp) = azimuth(rng);
                    (ux, uy, uz) = spin(ux, uy, uz, cos_t, cp, sp);
                    scattered = true;
                }
            } else {
                if !db.is_finite() {
                    // A clear layer travelled exactly parallel to its faces: cannot arise from
                    // the normal beam, but must not loop forever.
                    t.lose(w);
                    break;
                }
                x += db * ux;
                y += db * uy;
                path_mm[usize::from(li > 0)] += db;
                if l.mu_t > 0.0 {
                    s_left = (s_left - db * l.mu_t).max(0.0);
                }
                let up = uz < 0.0;
                let (n2, cos_crit) = if up {
                    z = l.z_top;
                    (l.n_up, l.cos_crit_up)
                } else {
                    z = l.z_bot;
                    (l.n_down, l.cos_crit_down)
                };
                let ca = uz.abs();
                let (r, cos_trans) = if ca <= cos_crit {
                    (1.0, 0.0)
                } else {
                    fresnel(l.n, n2, ca)
                };
                let to_ambient = if up { li == 0 } else { li == last };
                if to_ambient {
                    // Partial reflection: the transmitted share leaves now, the rest goes on.
                    // Unbiased and with less variance than an all-or-none choice.
                    let out = w * (1.0 - r);
                    if out > 0.0 {
                        t.exit(up, x, y, out, scattered, path_mm);
                    }
                    w *= r;
                    uz = -uz;
                } else if r > 0.0 && (r >= 1.0 || rng.uniform() < r) {
                    uz = -uz;
                } else {
                    if n2 != l.n {
                        let k = l.n / n2;
                        ux *= k;
                        uy *= k;
                        uz = cos_trans.copysign(uz);
                    }
                    li = if up { li - 1 } else { li + 1 };
                }
            }
            if w < ROULETTE_THRESHOLD {
                if w > 0.0 && rng.uniform() < ROULETTE_CHANCE {
                    w /= ROULETTE_CHANCE;
                } else {
                    break;
                }
            }
        }
        t.photon_done(steps);
        (steps, ended)
    }
}

/// Cosine of a Henyey–Greenstein deflection for uniform `xi ∈ [0, 1)`, by inversion.
///
/// The textbook form `(1 + g² − ((1 − g²)/(1 − g + 2gξ))²)/(2g)` divides by `g` and needs a
/// special case at `g = 0` and loses digits for small `|g|`. With `u = 2ξ − 1` it is exactly
/// `[(u + g)(1 + gu) + g(1 − g²)(1 − u²)/2] / (1 + gu)²`, which reduces to `u` (isotropic) at
/// `g = 0`, has no cancellation for small `|g|`, and stays finite as `|g| → 1` because
/// `1 + gu ≥ 1 − |g| > 0`.
#[inline]
pub(crate) fn hg_cos(g: f64, xi: f64) -> f64 {
    let u = 2.0 * xi - 1.0;
    let d = 1.0 + g * u;
    let c = ((u + g) * d + 0.5 * g * (1.0 - g * g) * (1.0 - u * u)) / (d * d);
    c.clamp(-1.0, 1.0)
}

/// `(cos φ, sin φ)` of a uniform azimuth, by rejection from the unit disc and angle doubling:
/// no trigonometric call.
#[inline]
pub(crate) fn azimuth(rng: &mut Xoshiro256pp) -> (f64, f64) {
    loop {
        let a = 2.0 * rng.uniform() - 1.0;
        let b = 2.0 * rng.uniform() - 1.0;
        let s = a * a + b * b;
        if s <= 1.0 && s > 0.0 {
            let inv = 1.0 / s;
            return ((a * a - b * b) * inv, 2.0 * a * b * inv);
        }
    }
}

/// The direction after a deflection by `θ` (`cos_t`) at azimuth `φ` (`cp`, `sp`) from the unit
/// vector `(ux, uy, uz)` (MCML's `Spin`).
#[inline]
pub(crate) fn spin(ux: f64, uy: f64, uz: f64, cos_t: f64, cp: f64, sp: f64) -> (f64, f64, f64) {
    let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
    if uz.abs() > COS_ZERO {
        // `copysign` would take |cos θ|: the deflection must keep its sign.
        (sin_t * cp, sin_t * sp, cos_t * uz.signum())
    } else {
        let tmp = (1.0 - uz * uz).sqrt();
        let k = sin_t / tmp;
        (
            k * (ux * uz * cp - uy * sp) + ux * cos_t,
            k * (uy * uz * cp + ux * sp) + uy * cos_t,
            -sin_t * cp * tmp + uz * cos_t,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn hg_matches_the_textbook_inversion() {
        for &g in &[0.3, 0.5, -0.6, 0.9] {
            for i in 0..=20 {
                let xi = i as f64 / 20.0 * 0.999_999;
                let t = (1.0 - g * g) / (1.0 - g + 2.0 * g * xi);
                let want = (1.0 + g * g - t * t) / (2.0 * g);
                let got = hg_cos(g, xi);
                assert!((got - want).abs() < 1e-12, "g={g} xi={xi}: {got} vs {want}");
            }
        }
        assert_eq!(hg_cos(0.0, 0.25), -0.5);
        assert_eq!(hg_cos(0.9, 0.0), -1.0);
        assert!((hg_cos(0.99999, 0.999_999_999) - 1.0).abs() < 1e-9);
    }

    #[test]
    fn hg_moments_are_g_and_its_square() {
        // For HG, ⟨P_l(cos θ)⟩ = g^l: ⟨cos θ⟩ = g, ⟨cos² θ⟩ = (1 + 2g²)/3.
        let mut rng = Xoshiro256pp::from_seed(11);
        let n = 400_000;
        for &g in &[0.0, 1e-9, 0.5, -0.7, 0.9, 0.99, 0.999_99] {
            let (mut m1, mut m2) = (0.0, 0.0);
            for _ in 0..n {
                let c = hg_cos(g, rng.uniform());
                assert!((-1.0..=1.0).contains(&c));
                m1 += c;
                m2 += c * c;
            }
            m1 /= n as f64;
            m2 /= n as f64;
            let var = (1.0 + 2.0 * g * g) / 3.0 - g * g;
            let se = (var / n as f64).sqrt().max(1e-7);
            assert!((m1 - g).abs() < 5.0 * se, "g={g}: <cos> = {m1}");
            // The variance of cos² is at most 1/4 of its range squared.
            let want2 = (1.0 + 2.0 * g * g) / 3.0;
            assert!(
                (m2 - want2).abs() < 5.0 * (0.25 / n as f64).sqrt(),
                "g={g}: <cos²> = {m2}"
            );
        }
    }

    #[test]
    fn azimuth_is_uniform() {
        let mut rng = Xoshiro256pp::from_seed(3);
        let n = 200_000;
        let (mut c, mut s, mut c2, mut q) = (0.0, 0.0, 0.0, 0usize);
        for _ in 0..n {
            let (cp, sp) = azimuth(&mut rng);
            assert!((cp * cp + sp * sp - 1.0).abs() < 1e-12);
            c += cp;
            s += sp;
            c2 += cp * cp;
            // First quadrant.
            q += usize::from(cp > 0.0 && sp > 0.0);
        }
        let nf = n as f64;
        let se = (0.5 / nf).sqrt();
        assert!((c / nf).abs() < 5.0 * se);
        assert!((s / nf).abs() < 5.0 * se);
        assert!((c2 / nf - 0.5).abs() < 5.0 * (0.125 / nf).sqrt());
        assert!((q as f64 / nf - 0.25).abs() < 5.0 * (0.1875 / nf).sqrt());
    }

    #[test]
    fn spin_along_the_axis_keeps_the_sign_of_the_deflection() {
        // The launch direction is exactly +z: a backward deflection must point up. (A first
        // version took |cos θ| here, so every first scattering went forward.)
        let (_, _, uz) = spin(0.0, 0.0, 1.0, -0.5, 1.0, 0.0);
        assert_eq!(uz, -0.5);
        let (_, _, uz) = spin(0.0, 0.0, -1.0, -0.5, 1.0, 0.0);
        assert_eq!(uz, 0.5);
        let (_, _, uz) = spin(0.0, 0.0, -1.0, 0.8, 0.0, 1.0);
        assert_eq!(uz, -0.8);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]

        #[test]
        fn spin_keeps_unit_length_and_deflects_by_theta(
            theta0 in 0.0f64..std::f64::consts::PI,
            phi0 in 0.0f64..std::f64::consts::TAU,
            cos_t in -1.0f64..1.0,
            phi in 0.0f64..std::f64::consts::TAU,
            polar in any::<bool>(),
        ) {
            // Half the cases start (almost) along the axis, to exercise the polar branch.
            let th = if polar { theta0 * 1e-7 } else { theta0 };
            let (ux, uy, uz) = (th.sin() * phi0.cos(), th.sin() * phi0.sin(), th.cos());
            let (vx, vy, vz) = spin(ux, uy, uz, cos_t, phi.cos(), phi.sin());
            let norm = (vx * vx + vy * vy + vz * vz).sqrt();
            prop_assert!((norm - 1.0).abs() < 1e-9, "|v| = {}", norm);
            let dot = ux * vx + uy * vy + uz * vz;
            prop_assert!((dot - cos_t).abs() < 1e-6, "u·v = {} vs {}", dot, cos_t);
        }
    }
}
