//! Validation of the Monte Carlo against exact and published results, and of its bookkeeping.
//!
//! Photon counts are sized for `cargo test --release`; debug builds run an eighth of them (the
//! tolerances are in standard errors, so the tests stay valid, only weaker).

use super::*;
use proptest::prelude::*;

fn photons(release: u64) -> u64 {
    if cfg!(debug_assertions) {
        (release / 8).max(1_000)
    } else {
        release
    }
}

fn config(layers: Vec<Layer>, n_photons: u64, seed: u64) -> McConfig {
    let mut c = McConfig::new(layers);
    c.photons = photons(n_photons);
    c.seed = seed;
    c
}

/// `|estimate − reference| ≤ k·stderr + slack`, with a message that shows the numbers.
fn assert_close(what: &str, e: Estimate, reference: f64, k: f64, slack: f64) {
    let d = (e.mean - reference).abs();
    assert!(
        d <= k * e.stderr + slack,
        "{what}: {:.6} ± {:.6} vs reference {reference:.6} ({:.1} standard errors)",
        e.mean,
        e.stderr,
        d / e.stderr
    );
}

// ----------------------------------------------------------------------------------------------
// Configuration errors

fn field_of(err: McError) -> String {
    match err {
        McError::Config { field, .. } => field,
        other => panic!("expected a config error, got {other:?}"),
    }
}

#[test]
fn bad_settings_are_rejected_with_the_field_name() {
    let good = config(vec![Layer::slab(0.1, 10.0, 0.9, 1.4, 1.0)], 1_000, 1);
    assert!(good.validate().is_ok());
    type Edit = fn(&mut McConfig);
    let cases: Vec<(Edit, &str)> = vec![
        (|c| c.layers.clear(), "layers"),
        (
            |c| c.layers[0].sigma_a_per_mm = -1.0,
            "layers[0].sigma_a_per_mm",
        ),
        (
            |c| c.layers[0].sigma_a_per_mm = f64::NAN,
            "layers[0].sigma_a_per_mm",
        ),
        (
            |c| c.layers[0].sigma_s_per_mm = f64::INFINITY,
            "layers[0].sigma_s_per_mm",
        ),
        (|c| c.layers[0].g = 1.0, "layers[0].g"),
        (|c| c.layers[0].g = -1.5, "layers[0].g"),
        (|c| c.layers[0].n = 0.0, "layers[0].n"),
        (
            |c| c.layers[0].thickness_mm = Some(0.0),
            "layers[0].thickness_mm",
        ),
        (
            |c| {
                c.layers[0].thickness_mm = None;
                c.layers.push(Layer::slab(0.1, 1.0, 0.0, 1.0, 1.0));
            },
            "layers[0].thickness_mm",
        ),
        (
            |c| {
                c.layers.push(Layer::semi_infinite(0.0, 1.0, 0.0, 1.4));
            },
            "layers[1].sigma_a_per_mm",
        ),
        (|c| c.n_above = -1.0, "n_above"),
        (|c| c.n_below = f64::NAN, "n_below"),
        (|c| c.batches = 8, "batches"),
        (|c| c.photons = 10, "photons"),
        (
            |c| {
                c.radial_grid = Grid::Linear {
                    max_mm: 0.0,
                    bins: 10,
                }
            },
            "radial_grid.max_mm",
        ),
        (
            |c| {
                c.radial_grid = Grid::Linear {
                    max_mm: 1.0,
                    bins: 0,
                }
            },
            "radial_grid.bins",
        ),
        (
            |c| {
                c.line_grid = Grid::Log {
                    first_edge_mm: 2.0,
                    max_mm: 1.0,
                    bins: 10,
                }
            },
            "line_grid.first_edge_mm",
        ),
        (
            |c| {
                c.line_grid = Grid::Log {
                    first_edge_mm: 0.1,
                    max_mm: 1.0,
                    bins: 1,
                }
            },
            "line_grid.bins",
        ),
    ];
    for (edit, field) in cases {
        let mut c = good.clone();
        edit(&mut c);
        let err = run(&c).expect_err(field);
        let msg = err.to_string();
        assert!(msg.contains(field), "message `{msg}` should name `{field}`");
        assert_eq!(field_of(err), field);
    }
    assert_eq!(
        field_of(Layer::from_reduced(0.1, 1.0, 1.0, 1.4, None).expect_err("g = 1")),
        "g"
    );
    let l = Layer::from_reduced(0.1, 1.0, 0.9, 1.4, None).expect("valid");
    assert!((l.sigma_s_per_mm - 10.0).abs() < 1e-12);
    assert!((l.sigma_s_prime_per_mm() - 1.0).abs() < 1e-12);
}

// ----------------------------------------------------------------------------------------------
// Determinism

#[test]
fn bit_identical_for_a_seed_whatever_the_thread_count() {
    let mut c = config(
        vec![
            Layer::slab(0.2, 5.0, 0.8, 1.4, 0.3),
            Layer::semi_infinite(0.05, 3.0, 0.9, 1.37),
        ],
        20_000,
        42,
    );
    c.batches = 37; // not a multiple of any thread count, and photons % batches ≠ 0
    c.photons += 5;
    let one = run_with_threads(&c, 1).expect("1 thread");
    let three = run_with_threads(&c, 3).expect("3 threads");
    let default = run(&c).expect("default pool");
    assert_eq!(one, three);
    assert_eq!(one, default);
    let mut other = c.clone();
    other.seed = 43;
    let diff = run(&other).expect("seed 43");
    assert_ne!(one.diffuse_reflectance, diff.diffuse_reflectance);
}

// ----------------------------------------------------------------------------------------------
// Energy conservation and bookkeeping

#[test]
fn without_absorption_or_index_steps_every_photon_leaves_exactly() {
    // No absorption and matched indices: weight stays 1 until the photon leaves whole, roulette
    // never plays, so R + T = 1 to rounding for every batch.
    let c = config(vec![Layer::slab(0.0, 10.0, 0.7, 1.0, 0.5)], 20_000, 3);
    let r = run(&c).expect("run");
    let s = r.diffuse_reflectance.mean + r.transmittance.mean;
    assert!((s - 1.0).abs() < 1e-12, "R + T = {s}");
    assert!((r.balance.mean - 1.0).abs() < 1e-12);
    assert!(r.balance.stderr < 1e-12);
    assert_eq!(r.absorbed.mean, 0.0);
    assert_eq!(r.specular, 0.0);
}

#[test]
fn energy_is_conserved_in_expectation_with_index_steps_and_roulette() {
    let mut c = config(
        vec![
            Layer::slab(0.5, 20.0, 0.9, 1.5, 0.1),
            Layer::slab(0.05, 8.0, 0.8, 1.33, 0.4),
            Layer::slab(0.3, 0.0, 0.0, 1.45, 0.2),
            Layer::slab(0.02, 15.0, -0.3, 1.4, 0.5),
        ],
        40_000,
        9,
    );
    c.n_below = 1.2;
    let r = run(&c).expect("run");
    assert!((r.specular - 0.04).abs() < 1e-15);
    assert_close("balance", r.balance, 1.0, 4.0, 1e-12);
    // Roulette noise is small next to the tallies themselves.
    assert!(r.balance.stderr < 2e-3, "{:?}", r.balance);
    assert_eq!(r.lost.mean, 0.0);
    let a: f64 = r.absorbed_by_layer.iter().map(|e| e.mean).sum();
    assert!((a - r.absorbed.mean).abs() < 1e-12);
    // Every layer absorbs, the non-scattering third one included.
    assert!(r.absorbed_by_layer.iter().all(|e| e.mean > 0.0));
}

#[test]
fn profiles_integrate_to_the_totals() {
    let mut c = config(vec![Layer::slab(0.1, 5.0, 0.8, 1.4, 2.0)], 20_000, 5);
    c.radial_grid = Grid::Log {
        first_edge_mm: 0.01,
        max_mm: 3.0,
        bins: 40,
    };
    let r = run(&c).expect("run");
    let rt = r.diffuse_reflectance.mean;
    let tt = r.transmittance.mean;
    assert!((r.reflectance_profile.integral() - rt).abs() < 1e-12 * rt.max(1.0));
    assert!((r.transmittance_profile.integral() - tt).abs() < 1e-12);
    assert!((r.reflectance_line.integral() - rt).abs() < 1e-12);
    assert!((r.transmittance_line.integral() - tt).abs() < 1e-12);
    // Some light leaves beyond 3 mm of a 2 mm slab, and it is accounted for.
    assert!(r.reflectance_profile.beyond.mean > 0.0);
    assert!(r.transmittance_profile.value.iter().all(|v| *v >= 0.0));
}

#[test]
fn line_profile_is_the_projection_of_the_radial_profile() {
    // Azimuthal symmetry: a line source along y sees L(x) = ∫ R(√(x² + y²)) dy. The two
    // tallies bin the same exits differently, so this checks both normalisations.
    let mut c = config(vec![Layer::semi_infinite(0.1, 1.0, 0.0, 1.0)], 200_000, 17);
    let grid = Grid::Linear {
        max_mm: 20.0,
        bins: 400,
    };
    c.radial_grid = grid;
    c.line_grid = grid;
    let r = run(&c).expect("run");
    let rp = &r.reflectance_profile;
    let lp = &r.reflectance_line;
    for j in [10usize, 20, 40, 60] {
        let x = lp.mid_mm[j];
        let (mut p, mut var) = (0.0, 0.0);
        for i in 0..rp.value.len() {
            let (lo, hi) = (rp.lo_mm[i].max(x), rp.hi_mm[i]);
            if hi <= x {
                continue;
            }
            let chord = 2.0 * ((hi * hi - x * x).sqrt() - (lo * lo - x * x).sqrt());
            p += rp.value[i] * chord;
            var += (rp.stderr[i] * chord).powi(2);
        }
        let tol = 4.0 * (var + lp.stderr[j].powi(2)).sqrt() + 0.03 * p;
        assert!(
            (lp.value[j] - p).abs() < tol,
            "x = {x}: L = {} ± {}, projection = {p}",
            lp.value[j],
            lp.stderr[j]
        );
    }
}

// ----------------------------------------------------------------------------------------------
// Exact references

/// Reflection and transmission of a stack element at normal incidence, seen from above (`f`)
/// and from below (`b`).
#[derive(Clone, Copy)]
struct Rt {
    rf: f64,
    tf: f64,
    rb: f64,
    tb: f64,
}

fn interface(n1: f64, n2: f64) -> Rt {
    let r = ((n1 - n2) / (n1 + n2)).powi(2);
    Rt {
        rf: r,
        tf: 1.0 - r,
        rb: r,
        tb: 1.0 - r,
    }
}

fn absorbing_slab(tau: f64) -> Rt {
    let t = (-tau).exp();
    Rt {
        rf: 0.0,
        tf: t,
        rb: 0.0,
        tb: t,
    }
}

/// The adding method for scalar (normal-incidence) elements, `a` above `b`.
fn add(a: Rt, b: Rt) -> Rt {
    let d = 1.0 - a.rb * b.rf;
    Rt {
        rf: a.rf + a.tf * b.rf * a.tb / d,
        tf: a.tf * b.tf / d,
        rb: b.rb + b.tb * a.rb * b.tf / d,
        tb: b.tb * a.tb / d,
    }
}

/// Exact R and T of a non-scattering stack: the photons never leave the normal, so the stack is
/// a sequence of Fresnel interfaces and Beer–Lambert slabs.
fn clear_stack(c: &McConfig) -> Rt {
    let mut n_prev = c.n_above;
    let mut acc: Option<Rt> = None;
    for l in &c.layers {
        let step = add(
            interface(n_prev, l.n),
            absorbing_slab(l.sigma_a_per_mm * l.thickness_mm.unwrap_or(f64::INFINITY)),
        );
        acc = Some(acc.map_or(step, |a| add(a, step)));
        n_prev = l.n;
    }
    let last = interface(n_prev, c.n_below);
    acc.map_or(last, |a| add(a, last))
}

#[test]
fn non_scattering_stack_matches_the_adding_method_both_ways() {
    let mut c = config(
        vec![
            Layer::slab(1.0, 0.0, 0.0, 1.5, 0.5),
            Layer::slab(0.5, 0.0, 0.0, 1.3, 0.3),
            Layer::slab(0.2, 0.0, 0.0, 1.8, 0.4),
        ],
        100_000,
        21,
    );
    c.n_below = 1.33;
    let exact = clear_stack(&c);
    let fwd = run(&c).expect("forward");
    assert_close(
        "R forward",
        fwd.diffuse_reflectance,
        exact.rf - fwd.specular,
        4.0,
        1e-12,
    );
    assert_close("T forward", fwd.transmittance, exact.tf, 4.0, 1e-12);
    assert_eq!(fwd.unscattered_reflectance, fwd.diffuse_reflectance);
    assert_eq!(fwd.unscattered_transmittance, fwd.transmittance);

    // Reciprocity: the reversed stack transmits the same, though it reflects differently.
    let mut rev = c.clone();
    rev.layers.reverse();
    std::mem::swap(&mut rev.n_above, &mut rev.n_below);
    rev.seed = 22;
    let bwd = run(&rev).expect("backward");
    let exact_b = clear_stack(&rev);
    assert!((exact_b.tf - exact.tf).abs() < 1e-14);
    assert!((exact_b.rf - exact.rb).abs() < 1e-14);
    let dt = (fwd.transmittance.mean - bwd.transmittance.mean).abs();
    let se = fwd.transmittance.stderr.hypot(bwd.transmittance.stderr);
    assert!(
        dt < 4.0 * se,
        "T forward {:?} vs backward {:?}",
        fwd.transmittance,
        bwd.transmittance
    );
    assert_close(
        "R backward",
        bwd.diffuse_reflectance,
        exact_b.rf - bwd.specular,
        4.0,
        1e-12,
    );
}

#[test]
fn matched_slab_reproduces_van_de_hulst() {
    // The MCML validation case (Wang, Jacques & Zheng 1995, and sample1a of the MCML 2.0
    // distribution): μa = 10/cm, μs = 90/cm, g = 0.75, d = 0.02 cm (optical thickness 2),
    // n = 1 everywhere. Van de Hulst's (1980) tables: Rd = 0.09739, Tt = 0.66096.
    let mut c = config(vec![Layer::slab(1.0, 9.0, 0.75, 1.0, 0.2)], 400_000, 1995);
    c.batches = 32;
    let r = run(&c).expect("run");
    assert_close("Rd", r.diffuse_reflectance, 0.09739, 4.0, 1e-5);
    assert_close("Tt", r.transmittance, 0.66096, 4.0, 1e-5);
    // Ballistic transmission e^−τ, and nothing else unscattered.
    assert_close(
        "Tb",
        r.unscattered_transmittance,
        (-2.0f64).exp(),
        4.0,
        1e-12,
    );
    assert_eq!(r.unscattered_reflectance.mean, 0.0);
    assert_close("balance", r.balance, 1.0, 4.0, 1e-12);
    // The errors are small enough for the comparison to mean something.
    assert!(r.diffuse_reflectance.stderr < 3e-3 && r.transmittance.stderr < 3e-3);
}

#[test]
fn mismatched_half_space_reproduces_giovanelli() {
    // MCML's second validation case: semi-infinite, n = 1.5 under air, isotropic scattering,
    // μa = 10/cm, μs = 90/cm. Total reflectance (specular 0.04 included) 0.2600 (Giovanelli
    // 1955, as quoted by Wang et al. 1995; MCML 2.0's sample1b gives 0.04 + 0.2203 ± 0.0009).
    // The published value has four digits and came from an approximate solution, hence the
    // extra 0.002 of slack beside the statistical tolerance.
    let c = config(
        vec![Layer::semi_infinite(1.0, 9.0, 0.0, 1.5)],
        100_000,
        1955,
    );
    let r = run(&c).expect("run");
    assert!((r.specular - 0.04).abs() < 1e-15);
    let total = Estimate {
        mean: r.specular + r.diffuse_reflectance.mean,
        stderr: r.diffuse_reflectance.stderr,
    };
    assert_close("Rsp + Rd", total, 0.2600, 4.0, 2e-3);
    assert_eq!(r.transmittance.mean, 0.0);
}

/// Gauss–Legendre nodes and weights on [0, 1].
fn gauss_legendre_01(m: usize) -> (Vec<f64>, Vec<f64>) {
    let mut x = Vec::with_capacity(m);
    let mut w = Vec::with_capacity(m);
    for i in 1..=m {
        let mut t = (std::f64::consts::PI * (i as f64 - 0.25) / (m as f64 + 0.5)).cos();
        let mut dp = 1.0;
        for _ in 0..100 {
            let (mut p0, mut p1) = (1.0, t);
            for k in 2..=m {
                let p2 = ((2 * k - 1) as f64 * t * p1 - (k - 1) as f64 * p0) / k as f64;
                p0 = p1;
                p1 = p2;
            }
            dp = m as f64 * (t * p1 - p0) / (t * t - 1.0);
            let dt = p1 / dp;
            t -= dt;
            if dt.abs() < 1e-15 {
                break;
            }
        }
        x.push(0.5 * (t + 1.0));
        w.push(1.0 / ((1.0 - t * t) * dp * dp));
    }
    (x, w)
}

/// Chandrasekhar's H function for isotropic scattering with albedo `a < 1`, at the quadrature
/// nodes and at μ = 1, from `H(μ) = 1 / (1 − (a/2) μ ∫₀¹ H(μ')/(μ + μ') dμ')` by fixed-point
/// iteration from H = 1 (monotone and convergent for a < 1).
struct HFunction {
    mu: Vec<f64>,
    w: Vec<f64>,
    h: Vec<f64>,
    a: f64,
}

impl HFunction {
    fn solve(a: f64) -> Self {
        let (mu, w) = gauss_legendre_01(96);
        let mut hf = HFunction {
            h: vec![1.0; mu.len()],
            mu,
            w,
            a,
        };
        for _ in 0..10_000 {
            let next: Vec<f64> = hf.mu.iter().map(|&m| hf.at(m)).collect();
            let delta = next
                .iter()
                .zip(&hf.h)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0, f64::max);
            hf.h = next;
            if delta < 1e-14 {
                break;
            }
        }
        hf
    }

    /// H(μ) from the nodes through the defining equation (Nyström interpolation).
    fn at(&self, m: f64) -> f64 {
        let i: f64 = self
            .mu
            .iter()
            .zip(&self.w)
            .zip(&self.h)
            .map(|((&u, &wt), &hv)| wt * hv / (m + u))
            .sum();
        1.0 / (1.0 - 0.5 * self.a * m * i)
    }

    /// H(μ) from the other classical form, `1/H(μ) = √(1 − a) + (a/2) ∫ μ' H(μ')/(μ + μ') dμ'`.
    fn at_alternative(&self, m: f64) -> f64 {
        let i: f64 = self
            .mu
            .iter()
            .zip(&self.w)
            .zip(&self.h)
            .map(|((&u, &wt), &hv)| wt * u * hv / (m + u))
            .sum();
        1.0 / ((1.0 - self.a).sqrt() + 0.5 * self.a * i)
    }

    /// ∫₀¹ H(μ) dμ.
    fn moment0(&self) -> f64 {
        self.w.iter().zip(&self.h).map(|(w, h)| w * h).sum()
    }
}

#[test]
fn h_function_satisfies_its_exact_identities() {
    for a in [0.5, 0.9, 0.99] {
        let hf = HFunction::solve(a);
        // Zeroth moment, exact: ∫ H dμ = (2/a)(1 − √(1 − a)) (Chandrasekhar 1950, ch. V).
        let want = 2.0 / a * (1.0 - (1.0 - a).sqrt());
        assert!(
            (hf.moment0() - want).abs() < 1e-10,
            "a = {a}: {} vs {want}",
            hf.moment0()
        );
        // The two classical forms of the H equation agree on the same solution.
        let (h1, h1b) = (hf.at(1.0), hf.at_alternative(1.0));
        assert!((h1 - h1b).abs() < 1e-10, "a = {a}: H(1) = {h1} vs {h1b}");
    }
    // Single-scattering limit.
    assert!((HFunction::solve(1e-9).at(1.0) - 1.0).abs() < 1e-9);
}

#[test]
fn matched_half_space_reproduces_the_exact_isotropic_albedo() {
    // For isotropic scattering in an index-matched half-space, the exact diffuse reflectance of
    // a normally incident beam is r = 1 − H(1)·√(1 − a) (Chandrasekhar 1950): 0.41495 at
    // a = 0.9 and 0.75272 at a = 0.99, which the dipole misses by −7.1 % and −0.8 %, as
    // the project notes on diffusion state (a cross-check of this solver).
    for (a, n) in [(0.9, 100_000u64), (0.99, 60_000)] {
        let exact = 1.0 - HFunction::solve(a).at(1.0) * (1.0 - a).sqrt();
        let c = config(
            vec![Layer::semi_infinite(1.0 - a, a, 0.0, 1.0)],
            n,
            (a * 1000.0) as u64,
        );
        let r = run(&c).expect("run");
        assert_close(
            &format!("Rd(a = {a})"),
            r.diffuse_reflectance,
            exact,
            4.0,
            1e-4,
        );
    }
}

#[test]
fn splitting_a_layer_changes_nothing() {
    // Two identical halves must transport exactly like the whole: checks that a path crossing
    // an interface keeps its unspent optical depth.
    let whole = config(vec![Layer::slab(0.3, 6.0, 0.85, 1.4, 1.0)], 60_000, 31);
    let mut halves = whole.clone();
    halves.layers = vec![
        Layer::slab(0.3, 6.0, 0.85, 1.4, 0.4),
        Layer::slab(0.3, 6.0, 0.85, 1.4, 0.6),
    ];
    halves.seed = 32;
    let a = run(&whole).expect("whole");
    let b = run(&halves).expect("halves");
    for (what, x, y) in [
        ("R", a.diffuse_reflectance, b.diffuse_reflectance),
        ("T", a.transmittance, b.transmittance),
        ("A", a.absorbed, b.absorbed),
    ] {
        let se = x.stderr.hypot(y.stderr);
        assert!((x.mean - y.mean).abs() < 4.0 * se, "{what}: {x:?} vs {y:?}");
    }
    // Unequal halves with different σt: light spends optical depth in each at its own rate.
    let mut mixed = whole.clone();
    mixed.layers = vec![
        Layer::slab(0.6, 12.0, 0.85, 1.4, 0.1),
        Layer::slab(0.3, 6.0, 0.85, 1.4, 0.8),
    ];
    let mut stretched = whole.clone();
    // Same optical depth: 0.1 mm at twice σt = 0.2 mm at σt.
    stretched.layers = vec![Layer::slab(0.3, 6.0, 0.85, 1.4, 1.0)];
    stretched.seed = 33;
    let m = run(&mixed).expect("mixed");
    let s = run(&stretched).expect("stretched");
    // Total R, T, A depend on optical depths only (no lateral tally): equal in expectation.
    for (what, x, y) in [
        ("R", m.diffuse_reflectance, s.diffuse_reflectance),
        ("T", m.transmittance, s.transmittance),
    ] {
        let se = x.stderr.hypot(y.stderr);
        assert!((x.mean - y.mean).abs() < 4.0 * se, "{what}: {x:?} vs {y:?}");
    }
}

#[test]
fn throughput_reports_consistent_rates() {
    let c = skin_like(photons(4_000), 7);
    let t = throughput(&c, 2).expect("throughput");
    assert_eq!(t.threads, 2);
    assert_eq!(t.photons, c.photons);
    assert!(t.steps > t.photons);
    assert!(t.photons_per_second_per_thread > 0.0);
    let ratio = t.steps_per_second_per_thread / t.photons_per_second_per_thread;
    assert!((ratio - t.steps as f64 / t.photons as f64).abs() < 1e-6 * ratio);
    // A skin-like half-space under air reflects roughly half the light.
    let rd = t.result.diffuse_reflectance.mean;
    assert!(rd > 0.3 && rd < 0.7, "Rd = {rd}");
}

/// The validation table of docs/mc.md at 10⁶ photons a case, run by hand:
/// `cargo test --release --lib model::mc::tests::validation_report -- --ignored --nocapture`.
#[test]
#[ignore = "slow: 4 × 10⁶ photons"]
fn validation_report() {
    type Case = (&'static str, Layer, f64, fn(&McResult) -> Estimate);
    let cases: [Case; 6] = [
        (
            "van de Hulst slab R",
            Layer::slab(1.0, 9.0, 0.75, 1.0, 0.2),
            0.09739,
            |r| r.diffuse_reflectance,
        ),
        (
            "van de Hulst slab T",
            Layer::slab(1.0, 9.0, 0.75, 1.0, 0.2),
            0.66096,
            |r| r.transmittance,
        ),
        (
            "van de Hulst slab T ballistic",
            Layer::slab(1.0, 9.0, 0.75, 1.0, 0.2),
            (-2.0f64).exp(),
            |r| r.unscattered_transmittance,
        ),
        (
            "Giovanelli half-space Rsp + R",
            Layer::semi_infinite(1.0, 9.0, 0.0, 1.5),
            0.2600,
            |r| Estimate {
                mean: r.specular + r.diffuse_reflectance.mean,
                stderr: r.diffuse_reflectance.stderr,
            },
        ),
        (
            "isotropic half-space a = 0.9 R",
            Layer::semi_infinite(0.1, 0.9, 0.0, 1.0),
            1.0 - HFunction::solve(0.9).at(1.0) * 0.1f64.sqrt(),
            |r| r.diffuse_reflectance,
        ),
        (
            "isotropic half-space a = 0.99 R",
            Layer::semi_infinite(0.01, 0.99, 0.0, 1.0),
            1.0 - HFunction::solve(0.99).at(1.0) * 0.01f64.sqrt(),
            |r| r.diffuse_reflectance,
        ),
    ];
    let mut last: Option<(Layer, McResult)> = None;
    for (name, layer, reference, pick) in cases {
        let r = match &last {
            Some((l, r)) if *l == layer => r.clone(),
            _ => {
                let mut c = McConfig::new(vec![layer]);
                c.photons = 1_000_000;
                c.seed = 2024;
                run(&c).expect("run")
            }
        };
        let e = pick(&r);
        println!(
            "{name}: {:.5} ± {:.5} vs {reference:.5} ({:.1} SE)",
            e.mean,
            e.stderr,
            e.z_score(reference)
        );
        // Giovanelli's four digits are not exact: allow them their rounding and method error.
        assert_close(
            name,
            e,
            reference,
            4.0,
            if name.starts_with("Giovanelli") {
                2e-3
            } else {
                1e-5
            },
        );
        last = Some((layer, r));
    }
}

/// The speed figure of docs/mc.md, run by hand on an otherwise idle machine:
/// `cargo test --release --lib model::mc::tests::speed_report -- --ignored --nocapture`.
#[test]
#[ignore = "benchmark: slow, and only meaningful on an idle machine"]
fn speed_report() {
    let c = skin_like(100_000, 1);
    let t = throughput(&c, 1).expect("throughput");
    println!(
        "skin-like half-space, 1 thread: {} photons, {} steps in {:.2} s: {:.0} photons/s, \
         {:.3e} steps/s, {:.0} steps/photon; Rd = {:.4} ± {:.4}",
        t.photons,
        t.steps,
        t.seconds,
        t.photons_per_second_per_thread,
        t.steps_per_second_per_thread,
        t.steps as f64 / t.photons as f64,
        t.result.diffuse_reflectance.mean,
        t.result.diffuse_reflectance.stderr
    );
    // The target of issue 3: at least a million transport steps per second per core.
    assert!(t.steps_per_second_per_thread > 1e6);
}

// ----------------------------------------------------------------------------------------------
// Invariants over random stacks

fn layer_strategy(last: bool) -> impl Strategy<Value = Layer> {
    (
        0.05f64..2.0,
        0.0f64..10.0,
        -0.9f64..0.99,
        1.0f64..1.6,
        0.01f64..1.0,
        any::<bool>(),
    )
        .prop_map(move |(sa, ss, g, n, d, semi)| Layer {
            sigma_a_per_mm: sa,
            sigma_s_per_mm: ss,
            g,
            n,
            thickness_mm: if last && semi { None } else { Some(d) },
        })
}

fn stack_strategy() -> impl Strategy<Value = McConfig> {
    (
        prop::collection::vec(layer_strategy(false), 0..3),
        layer_strategy(true),
        1.0f64..1.5,
        1.0f64..1.5,
        any::<u64>(),
    )
        .prop_map(|(mut layers, last, n_above, n_below, seed)| {
            layers.push(last);
            let mut c = McConfig::new(layers);
            c.n_above = n_above;
            c.n_below = n_below;
            c.photons = 320;
            c.batches = 16;
            c.seed = seed;
            c
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]

    #[test]
    fn random_stacks_give_sane_tallies(c in stack_strategy()) {
        let r = run(&c).expect("valid config");
        for e in [r.diffuse_reflectance, r.transmittance, r.absorbed, r.balance] {
            prop_assert!(e.mean.is_finite() && e.stderr.is_finite() && e.mean >= 0.0);
            prop_assert!(e.stderr >= 0.0);
        }
        prop_assert!(r.unscattered_reflectance.mean <= r.diffuse_reflectance.mean + 1e-15);
        prop_assert!(r.unscattered_transmittance.mean <= r.transmittance.mean + 1e-15);
        prop_assert!(r.reflectance_profile.value.iter().all(|v| *v >= 0.0 && v.is_finite()));
        prop_assert!((r.reflectance_line.integral() - r.diffuse_reflectance.mean).abs() < 1e-12);
        prop_assert_eq!(r.lost.mean, 0.0);
        let d = (r.balance.mean - 1.0).abs();
        prop_assert!(d <= 8.0 * r.balance.stderr + 1e-12, "balance {:?}", r.balance);
        if c.layers.last().is_some_and(|l| l.thickness_mm.is_none()) {
            prop_assert_eq!(r.transmittance.mean, 0.0);
        }
    }
}

/// Regression: g = 0.999999 with 200 photons ran past a minute (σs = 10⁶ σ's, so ~10⁸ steps
/// per photon); the pilot refuses it up front, in about a second.
#[test]
fn a_run_over_its_step_budget_is_refused_up_front() {
    let layer = Layer::from_reduced(0.032, 0.74, 0.999999, 1.4, None).unwrap();
    let mut c = McConfig::new(vec![layer]);
    c.photons = 200;
    let err = run(&c).unwrap_err();
    assert!(matches!(err, McError::Budget { .. }), "{err}");
    assert!(err.to_string().contains("max_steps"), "{err}");
}

/// A budget the pilot underestimates still holds: the run stops at it, at the same point
/// whatever the number of threads.
#[test]
fn a_run_stops_at_its_step_budget() {
    let mut c = config(vec![Layer::semi_infinite(0.032, 7.4, 0.9, 1.4)], 1_000, 3);
    let full = run(&c).unwrap();
    c.max_steps = full.steps / 2;
    let on = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| run_planned(&c))
    };
    let (one, two) = (on(1).unwrap_err(), on(2).unwrap_err());
    assert!(matches!(one, McError::Budget { .. }), "{one}");
    assert_eq!(one, two);
    // Each batch may spend its share, max_steps / batches: twice the need leaves every batch
    // room.
    c.max_steps = full.steps * 2;
    assert_eq!(
        run(&c).unwrap(),
        full,
        "a budget the run fits changes nothing"
    );
}

#[test]
fn absurd_photon_counts_are_refused() {
    let mut c = McConfig::new(vec![Layer::semi_infinite(0.032, 7.4, 0.9, 1.4)]);
    c.photons = 1_000_000_000_000;
    let err = run(&c).unwrap_err();
    assert!(err.to_string().contains("photons"), "{err}");
}
