use super::eval::stencil;
use super::*;

#[test]
fn stencil_is_exact_for_cubics_in_the_log() {
    let nodes = log_nodes(0.01, 10.0, 9);
    let p = |u: f64| 0.3 + 1.7 * u - 0.4 * u * u + 0.05 * u * u * u;
    for &x in &[0.01, 0.013, 0.2, 1.0, 3.3, 9.99, 10.0] {
        let (first, w, m) = stencil(&nodes, x).expect("inside");
        assert_eq!(m, 4);
        let got: f64 = (0..m).map(|a| w[a] * p(nodes[first + a].ln())).sum();
        assert!(
            (got - p(x.ln())).abs() < 1e-12,
            "x = {x}: {got} vs {}",
            p(x.ln())
        );
    }
    assert!(stencil(&nodes, 0.0099).is_none());
    assert!(stencil(&nodes, 10.1).is_none());
    assert!(stencil(&nodes, f64::NAN).is_none());
    // Short axes use what they have.
    let (_, w, m) = stencil(&[1.0, 2.0], 1.5).expect("inside");
    assert_eq!(m, 2);
    assert!((w[0] + w[1] - 1.0).abs() < 1e-15);
}

#[test]
fn settings_are_checked() {
    assert!(TableSettings::default().validate().is_ok());
    let s = TableSettings {
        g: 1.0,
        ..TableSettings::default()
    };
    assert!(s.validate().is_err());
    let s = TableSettings {
        b1: vec![0.1, 0.05, 0.2, 0.3],
        ..TableSettings::default()
    };
    assert!(s.validate().is_err());
    let mut s = TableSettings::default();
    s.k[0] = 0.1;
    assert!(s.validate().is_err());
    let s = TableSettings {
        tau1: log_nodes(0.1, 1.0, 64),
        tau2: log_nodes(0.1, 1.0, 64),
        b1: log_nodes(0.1, 1.0, 64),
        b2: log_nodes(0.1, 1.0, 64),
        ..TableSettings::default()
    };
    assert!(s.validate().is_err(), "2^24 × k values is over the cap");
}

use super::test_table::{small, small_settings};
use crate::model::mc::{self, Layer, McConfig};

#[test]
fn a_table_round_trips_through_its_file_format() {
    let t = small();
    let bytes = t.to_bytes();
    let back = TransportTable::from_bytes(&bytes).expect("read back");
    assert_eq!(back.settings(), t.settings());
    assert_eq!(back.quality(), t.quality());
    let k0 = t.kernel(0.5, 3.0, 0.3, 1.5, 0.1).expect("kernel");
    let k1 = back.kernel(0.5, 3.0, 0.3, 1.5, 0.1).expect("kernel");
    for k in [0.0, 0.3, 3.0, 30.0] {
        let (a, b) = (k0.hankel(k), k1.hankel(k));
        assert!(
            (a - b).abs() <= 1e-6 * a.abs(),
            "k {k}: {a} vs {b} (f32 storage)"
        );
    }
    // Damaged files say what is wrong, never panic.
    assert!(TransportTable::from_bytes(b"nonsense").is_err());
    assert!(TransportTable::from_bytes(&bytes[..bytes.len() - 4]).is_err());
    assert!(TransportTable::from_bytes(&bytes[..40]).is_err());
    let mut huge = bytes.clone();
    let at = MAGIC.len() + 4;
    huge[at..at + 8].copy_from_slice(&u64::MAX.to_le_bytes());
    let err = TransportTable::from_bytes(&huge).unwrap_err().to_string();
    assert!(err.contains("header of"), "{err}");
    let mut v2 = bytes.clone();
    v2[MAGIC.len()] = 9;
    let err = TransportTable::from_bytes(&v2).unwrap_err().to_string();
    assert!(err.contains("format version 9"), "{err}");
}

#[test]
fn a_node_rebuilt_alone_gives_the_tables_values() {
    let s = small_settings();
    let t = small();
    // Node (1, 0): its own seed is seed + 1·2 + 0.
    let run = build_node(&s, s.tau1[1], s.tau2[0], s.seed + 2).expect("node");
    let nk = s.k.len();
    let (n1, n2) = (s.b1.len(), s.b2.len());
    for i1 in 0..n1 {
        for i2 in 0..n2 {
            let row = t.indirect_row(1, 0, i1, i2);
            let want = &run.indirect[(i1 * n2 + i2) * nk..(i1 * n2 + i2 + 1) * nk];
            for (a, b) in row.iter().zip(want) {
                assert_eq!(*a, *b);
            }
        }
    }
}

/// A direct Monte Carlo of the two-layer medium and of its top layer over a non-returning
/// index-matched half-space: (R total, R1) with standard errors.
fn direct_mc(d: f64, top: (f64, f64), bottom: (f64, f64), photons: u64) -> [(f64, f64); 2] {
    let g = 0.9;
    let mut cfg = McConfig::new(vec![
        Layer::slab(top.0, top.1 / (1.0 - g), g, 1.4, d),
        Layer::semi_infinite(bottom.0, bottom.1 / (1.0 - g), g, 1.4),
    ]);
    cfg.n_below = 1.4;
    cfg.photons = photons;
    cfg.seed = 4242;
    let two = mc::run(&cfg).expect("two-layer run");
    cfg.layers[1] = Layer::semi_infinite(1.0, 0.0, g, 1.4);
    let one = mc::run(&cfg).expect("top-layer run");
    [
        (two.diffuse_reflectance.mean, two.diffuse_reflectance.stderr),
        (one.diffuse_reflectance.mean, one.diffuse_reflectance.stderr),
    ]
}

#[test]
fn the_table_agrees_with_a_direct_monte_carlo_between_its_nodes() {
    let t = small();
    // Off every node: τ1 = 1.5, τ2 = 0.75, b1 = 0.1, b2 = 0.08 at d = 0.5 mm.
    let (d, top, bottom) = (0.5, (0.3, 3.0), (0.12, 1.5));
    let k = t
        .kernel(d, top.1, top.0, bottom.1, bottom.0)
        .expect("kernel");
    let [(r, r_se), (r1, r1_se)] = direct_mc(d, top, bottom, 20_000);
    let total = k.direct_reflectance() + k.indirect_reflectance();
    // The table's own noise (6000 photons a node) is about twice the direct run's.
    let z = (total - r) / (r_se * 2.5);
    assert!(z.abs() < 4.0, "R: table {total:.5}, MC {r:.5} ± {r_se:.5}");
    let z1 = (k.direct_reflectance() - r1) / (r1_se * 2.5);
    assert!(
        z1.abs() < 4.0,
        "R1: table {:.5}, MC {r1:.5} ± {r1_se:.5}",
        k.direct_reflectance()
    );
}

#[test]
fn the_totals_invert_to_the_absorptions_that_made_them() {
    let t = small();
    let (d, s1, a1, s2, a2) = (0.5, 2.8, 0.25, 1.4, 0.09);
    let k = t.kernel(d, s1, a1, s2, a2).expect("kernel");
    let a1_back = t.sigma_a1_for(d, s1, k.direct_reflectance()).expect("σa1");
    assert!((a1_back / a1 - 1.0).abs() < 1e-9, "{a1_back} vs {a1}");
    let a2_back = t
        .sigma_a2_for(d, s1, a1, s2, k.indirect_reflectance())
        .expect("σa2");
    assert!((a2_back / a2 - 1.0).abs() < 1e-9, "{a2_back} vs {a2}");
    // More light than the least absorbing medium gives is not attainable, and says so.
    let err = t.sigma_a1_for(d, s1, 0.99).unwrap_err().to_string();
    assert!(err.contains("R1 = 0.99 is not attainable"), "{err}");
}

#[test]
fn media_outside_the_table_are_refused_by_name() {
    let t = small();
    let err = t.kernel(0.5, 10.0, 0.3, 1.5, 0.1).unwrap_err().to_string();
    assert!(err.contains("σ's1 = 10 is outside"), "{err}");
    assert!(err.contains("/mm at this thickness"), "{err}");
    let err = t.kernel(0.5, 3.0, 2.9, 1.5, 0.1).unwrap_err().to_string();
    assert!(err.contains("σa1/σ's1"), "{err}");
    assert!(t.kernel(0.0, 3.0, 0.3, 1.5, 0.1).is_err());
    assert!(t.kernel(0.5, f64::NAN, 0.3, 1.5, 0.1).is_err());
    assert!(t.check_medium(0.9, 1.4).is_ok());
    assert!(t.check_medium(0.8, 1.4).is_err());
    assert!(t.check_medium(0.9, 1.33).is_err());
}

#[test]
fn the_kernel_is_positive_and_decreasing_in_k_and_continued_beyond_the_table() {
    let t = small();
    let k = t.kernel(0.5, 3.0, 0.3, 1.5, 0.1).expect("kernel");
    let mut last = f64::INFINITY;
    for i in 0..200 {
        let q = 0.01 * 1.05f64.powi(i);
        let v = k.hankel(q);
        assert!(v > 0.0 && v.is_finite(), "k {q}: {v}");
        assert!(v <= last * (1.0 + 1e-3), "k {q}: {v} after {last}");
        last = v;
    }
    let kmax = k.k_max_per_mm();
    let ratio = k.hankel(4.0 * kmax) / k.hankel(kmax);
    assert!((ratio - 0.25).abs() < 1e-9, "1/k beyond the table: {ratio}");
}

#[test]
fn the_built_in_skin_table_reads_and_covers_the_skin_grid() {
    let t = skin_table().expect("built-in table");
    let s = t.settings();
    assert_eq!((s.g, s.eta), (0.9, 1.4));
    assert_eq!(
        s,
        &TableSettings {
            photons_per_node: 40_000,
            ..TableSettings::skin(0.9, 1.4)
        }
    );
    // The skin grid of docs/transport.md at both ends of the thickness range.
    for d in [0.1, 0.5] {
        for (s1, a1, s2, a2) in [
            (1.0, 0.02, 0.5, 0.005),
            (5.0, 1.0, 3.0, 0.5),
            (1.0, 1.0, 3.0, 0.005),
            (5.0, 0.02, 0.5, 0.5),
        ] {
            let k = t
                .kernel(d, s1, a1, s2, a2)
                .unwrap_or_else(|e| panic!("d {d}: {e}"));
            let r = k.direct_reflectance() + k.indirect_reflectance();
            assert!(r > 0.0 && r < 1.0, "d {d}: R = {r}");
        }
    }
}
