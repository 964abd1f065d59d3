//! Property tests of the numerical invariants over the full supported ranges:
//! σa ∈ [1e-6, 1e3] /mm, σ's ∈ [1e-3, 1e4] /mm, d ∈ [1e-4 mm, ∞], r ∈ [0, 1e3] mm, eta ∈ [1, 2].

use super::dipole::dipole_total_reflectance;
use super::inverse::{dipole_albedo, slab_transmittance_from_reflectance};
use super::*;
use proptest::prelude::*;

fn log_uniform(lo: f64, hi: f64) -> impl Strategy<Value = f64> {
    (lo.ln()..hi.ln()).prop_map(f64::exp)
}

fn boundary() -> impl Strategy<Value = Boundary> {
    prop_oneof![Just(Boundary::Classical), Just(Boundary::PartialCurrent)]
}

fn medium() -> impl Strategy<Value = Medium> {
    (log_uniform(1e-6, 1e3), log_uniform(1e-3, 1e4), 1.0..=2.0f64).prop_map(|(a, s, eta)| Medium {
        sigma_a_per_mm: a,
        sigma_s_prime_per_mm: s,
        eta,
    })
}

fn radius() -> impl Strategy<Value = f64> {
    prop_oneof![Just(0.0), log_uniform(1e-6, 1e3)]
}

fn thickness() -> impl Strategy<Value = f64> {
    prop_oneof![4 => log_uniform(1e-4, 1e2), 1 => Just(f64::INFINITY)]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn dipole_values_are_finite_positive_and_decreasing(
        m in medium(), b in boundary(), r in radius(), dr in log_uniform(1e-9, 1e2), k in log_uniform(1e-6, 1e4)
    ) {
        let d = Dipole::new(m, b).unwrap();
        let tot = d.total_reflectance();
        prop_assert!((0.0..=1.0).contains(&tot), "total {}", tot);
        let r1 = d.reflectance_r(r);
        let r2 = d.reflectance_r(r + dr);
        prop_assert!(r1.is_finite() && r1 >= 0.0, "R({}) = {}", r, r1);
        prop_assert!(r2 <= r1 * (1.0 + 1e-12), "R not decreasing: {} -> {}", r1, r2);
        let l = d.line_profile(r);
        prop_assert!(l.is_finite() && l >= 0.0, "L({}) = {}", r, l);
        prop_assert!(d.line_profile(r + dr) <= l * (1.0 + 1e-12));
        let h = d.hankel(k);
        prop_assert!(h.is_finite() && h >= 0.0 && h <= tot * (1.0 + 1e-12));
        prop_assert!((d.hankel(0.0) - tot).abs() <= 1e-14 * tot);
    }

    #[test]
    fn slab_values_are_finite_and_totals_bounded(
        m in medium(), b in boundary(), dd in thickness(), r in radius(), k in log_uniform(1e-6, 1e4)
    ) {
        let s = Slab::new(m, dd, b).unwrap();
        let (rt, tt) = (s.total_reflectance(), s.total_transmittance());
        prop_assert!((0.0..=1.0).contains(&rt) && (0.0..=1.0).contains(&tt));
        prop_assert!(rt + tt <= 1.0 + 1e-12, "R + T = {}", rt + tt);
        let raw = s.hankel_reflectance(0.0) + s.hankel_transmittance(0.0);
        prop_assert!(raw <= 1.0 + 1e-12);
        let rv = s.reflectance_r(r);
        prop_assert!(rv.is_finite(), "R({}) = {}", r, rv);
        prop_assert!(rv >= -s.truncation_bound(), "R({}) = {} < −bound {}", r, rv, s.truncation_bound());
        let tr = r.max(1e-6);
        let tv = s.transmittance_r(tr);
        prop_assert!(tv.is_finite(), "T({}) = {}", tr, tv);
        prop_assert!(tv >= -s.truncation_bound(), "T({}) = {}", tr, tv);
        let hr = s.hankel_reflectance(k);
        let ht = s.hankel_transmittance(k);
        prop_assert!(hr.is_finite() && hr >= 0.0 && hr <= rt * (1.0 + 1e-12) + 1e-300);
        prop_assert!(ht.is_finite() && ht >= 0.0);
    }

    #[test]
    fn no_absorption_means_r_plus_t_is_one(
        ss in log_uniform(1e-3, 1e4), dd in log_uniform(1e-4, 1e2), eta in 1.0..=2.0f64, b in boundary()
    ) {
        let s = Slab::new(Medium::new(0.0, ss, eta).unwrap(), dd, b).unwrap();
        let sum = s.total_reflectance() + s.total_transmittance();
        prop_assert!((sum - 1.0).abs() < 1e-12, "R + T = {}", sum);
        // And the limit is approached continuously.
        let s = Slab::new(Medium::new(1e-12 * ss, ss, eta).unwrap(), dd, b).unwrap();
        let sum = s.total_reflectance() + s.total_transmittance();
        prop_assert!((sum - 1.0).abs() < 1e-4, "R + T = {} at σa = 1e-12 σ's", sum);
    }

    #[test]
    fn the_thin_split_scales_the_diffusion_solution_and_is_continuous(
        m in medium(), b in boundary(), f in log_uniform(1e-9, 1e3), k in log_uniform(1e-6, 1e4),
        x in log_uniform(1e-6, 1e2)
    ) {
        let l = m.mean_free_path_mm();
        let s = Slab::new(m, f * l, b).unwrap();
        let rho = s.interacting_fraction();
        prop_assert!((rho - f.min(1.0)).abs() <= 4.0 * f64::EPSILON, "ρ {} at σ't·d {}", rho, f);
        let dif = s.diffusion();
        prop_assert_eq!(s.hankel_reflectance(k), rho * dif.hankel_reflectance(k));
        prop_assert_eq!(s.hankel_transmittance(k), rho * dif.hankel_transmittance(k) + (1.0 - rho));
        prop_assert_eq!(s.line_transmittance(x), rho * dif.line_transmittance(x));
        if f < 1e-6 {
            prop_assert!(s.total_reflectance() <= 1e-6 && s.total_transmittance() >= 1.0 - 1e-6);
        }
        // Continuous where the split starts (σ't·d = 1): a slab just thinner and just thicker.
        // Any jump would be of the order of the split itself; a step of 2e-10·l moves a smooth
        // value by up to ~1e-8 (strongly absorbing media), and T̂(k) by about k·Δd more (the
        // source is within Δd of the bottom face); the unscattered share 1 − ρ moves by 1e-10,
        // absolute.
        let below = Slab::new(m, l * (1.0 - 1e-10), b).unwrap();
        let above = Slab::new(m, l * (1.0 + 1e-10), b).unwrap();
        let allowed = 1e-6 + 1e-9 * k * l;
        for (u, v) in [
            (below.total_reflectance(), above.total_reflectance()),
            (below.total_transmittance(), above.total_transmittance()),
            (below.hankel_reflectance(k), above.hankel_reflectance(k)),
            (below.hankel_transmittance(k), above.hankel_transmittance(k)),
        ] {
            prop_assert!((u - v).abs() <= allowed * u.abs().max(v.abs()) + 1e-9, "{} vs {}", u, v);
        }
    }

    #[test]
    fn thick_slab_is_the_dipole(m in medium(), b in boundary()) {
        let dip = Dipole::new(m, b).unwrap();
        // Thick compared with both the source depth and the diffusion length.
        let l = m.mean_free_path_mm().max(1.0 / m.sigma_tr_per_mm().max(1e-300));
        let thick = 60.0 * l.max(dip.z_v_mm());
        prop_assume!(thick.is_finite());
        let s = Slab::new(m, thick, b).unwrap();
        let (a, c) = (s.total_reflectance(), dip.total_reflectance());
        prop_assert!((a - c).abs() <= 1e-6 * c + 1e-300, "{} vs {}", a, c);
    }

    #[test]
    fn inverses_round_trip(a in 0.0..=1.0f64, eta in 1.0..=2.0f64, b in boundary(),
                           stp in log_uniform(1e-2, 1e3), dd in log_uniform(1e-3, 1e1)) {
        let rd = dipole_total_reflectance(a, eta, b).unwrap();
        let back = dipole_albedo(rd, eta, b).unwrap();
        prop_assert!((back - a).abs() <= 1e-12 * a.max(1e-300) + 1e-300 || a == 0.0 && back == 0.0,
            "dipole α' {} -> R {} -> {}", a, rd, back);
        let m = Medium::from_albedo(a, stp, eta).unwrap();
        let s = Slab::new(m, dd, b).unwrap();
        let rt = s.total_reflectance();
        let inv = slab_transmittance_from_reflectance(rt, stp, dd, eta, b).unwrap();
        // Compare in R where R is flat in α' to working precision.
        let again = Slab::new(Medium::from_albedo(inv.albedo, stp, eta).unwrap(), dd, b).unwrap();
        let ok_albedo = (inv.albedo - a).abs() <= 1e-12 * a.max(1e-300);
        let ok_r = (again.total_reflectance() - rt).abs() <= 4.0 * f64::EPSILON * rt;
        prop_assert!(ok_albedo || ok_r, "slab α' {} -> R {} -> {}", a, rt, inv.albedo);
        prop_assert!((inv.total_transmittance - s.total_transmittance()).abs() <= 1e-10 * s.total_transmittance() + 1e-14);
    }

    #[test]
    fn invalid_parameters_name_themselves(v in prop_oneof![Just(f64::NAN), Just(f64::INFINITY), -1e3..-1e-9f64]) {
        let e = Medium::new(v, 1.0, 1.4).unwrap_err().to_string();
        prop_assert!(e.contains("sigma_a_per_mm"), "{}", e);
        let e = Medium::new(0.1, v, 1.4).unwrap_err().to_string();
        prop_assert!(e.contains("sigma_s_prime_per_mm"), "{}", e);
        let e = Medium::new(0.1, 1.0, v).unwrap_err().to_string();
        prop_assert!(e.contains("eta"), "{}", e);
        let m = Medium::new(0.1, 1.0, 1.4).unwrap();
        if !(v == f64::INFINITY) {
            // +∞ is a valid thickness (the semi-infinite limit).
            let e = Slab::new(m, v, Boundary::Classical).unwrap_err().to_string();
            prop_assert!(e.contains("thickness_mm"), "{}", e);
        }
    }

    /// The invariants `model stress` finds holding over its grid, off the grid: two-layer
    /// totals in [0, 1] for both stacks, the thick-top limit, and the exact model's thin-top
    /// limit (docs/models.md, "Invariants").
    #[test]
    fn two_layer_totals_and_limits_hold_off_the_grid(
        top in medium(), (sa2, ss2) in (log_uniform(1e-6, 1e3), log_uniform(1e-3, 1e4)),
        b in boundary(), d in log_uniform(1e-4, 1e2)
    ) {
        let bottom = Medium { sigma_a_per_mm: sa2, sigma_s_prime_per_mm: ss2, eta: top.eta };
        let km = TwoLayer::index_matched(top, d, bottom, b).unwrap();
        for v in [km.hankel(0.0), km.direct_reflectance(), km.indirect_reflectance()] {
            prop_assert!(v.is_finite() && (0.0..=1.0).contains(&v), "KM total {}", v);
        }
        let exact = TwoLayerDiffusion::new(top, d, bottom, b).unwrap();
        let r = exact.hankel(0.0);
        prop_assert!(r.is_finite() && (0.0..=1.0).contains(&r), "exact total {}", r);
        let alone = Dipole::new(bottom, b).unwrap().total_reflectance();
        let thin = TwoLayerDiffusion::new(top, 1e-9 * top.mean_free_path_mm(), bottom, b).unwrap();
        // The scattered share ρ = 1e-9 keeps its own reflectance: at most ~ρ off, absolutely.
        prop_assert!((thin.total_reflectance() - alone).abs() <= 1e-6 * alone + 2e-9,
            "exact thin {} vs bottom {}", thin.total_reflectance(), alone);
        let top_alone = Dipole::new(top, b).unwrap().total_reflectance();
        let deep = 40.0 * (top.mean_free_path_mm() + 1.0 / top.sigma_tr_per_mm());
        if deep.is_finite() {
            let km = TwoLayer::index_matched(top, deep, bottom, b).unwrap();
            let ex = TwoLayerDiffusion::new(top, deep, bottom, b).unwrap();
            for v in [km.total_reflectance(), ex.total_reflectance()] {
                prop_assert!((v - top_alone).abs() <= 1e-6 * top_alone + 1e-300,
                    "thick {} vs top {}", v, top_alone);
            }
        }
    }
}
