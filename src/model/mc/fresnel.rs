//! Exact unpolarised Fresnel reflectance at a plane interface (private to the Monte Carlo; the
//! analytic models keep their own public one).

/// Cosines within this of 1 are treated as normal incidence, where the general formula is 0/0.
const NORMAL_EPS: f64 = 1e-12;

/// Reflectance of unpolarised light going from index `n1` into index `n2` with incidence cosine
/// `cos_i ∈ [0, 1]`, and the cosine of the transmitted ray (0 under total internal reflection).
///
/// `R = (Rs + Rp)/2` with `Rs = ((n1 cosi − n2 cost)/(n1 cosi + n2 cost))²` and
/// `Rp = ((n1 cost − n2 cosi)/(n1 cost + n2 cosi))²`; this cosine form equals the textbook
/// `sin²(θi−θt)/sin²(θi+θt)`, `tan²(θi−θt)/tan²(θi+θt)` form but has no 0/0 at normal incidence.
/// Beyond the critical angle (`n1 sinθi ≥ n2`) it returns 1.
#[inline]
pub(crate) fn fresnel(n1: f64, n2: f64, cos_i: f64) -> (f64, f64) {
    let cos_i = cos_i.clamp(0.0, 1.0);
    if n1 == n2 {
        return (0.0, cos_i);
    }
    if cos_i > 1.0 - NORMAL_EPS {
        let r = (n1 - n2) / (n1 + n2);
        return (r * r, cos_i);
    }
    let sin_i2 = 1.0 - cos_i * cos_i;
    let ratio = n1 / n2;
    let sin_t2 = ratio * ratio * sin_i2;
    if sin_t2 >= 1.0 {
        return (1.0, 0.0);
    }
    let cos_t = (1.0 - sin_t2).sqrt();
    let rs = (n1 * cos_i - n2 * cos_t) / (n1 * cos_i + n2 * cos_t);
    let rp = (n1 * cos_t - n2 * cos_i) / (n1 * cos_t + n2 * cos_i);
    (0.5 * (rs * rs + rp * rp), cos_t)
}

/// Cosine of the critical angle going from `n1` into `n2`: incidence cosines at or below it are
/// totally reflected. 0 when `n1 ≤ n2` (no total internal reflection).
pub(crate) fn critical_cos(n1: f64, n2: f64) -> f64 {
    if n1 > n2 {
        let s = n2 / n1;
        (1.0 - s * s).sqrt()
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The textbook angle form, used only as an independent check.
    fn fresnel_angles(n1: f64, n2: f64, theta_i: f64) -> f64 {
        let st = n1 * theta_i.sin() / n2;
        if st >= 1.0 {
            return 1.0;
        }
        let theta_t = st.asin();
        let (d, s) = (theta_i - theta_t, theta_i + theta_t);
        let rs = (d.sin() / s.sin()).powi(2);
        let rp = (d.tan() / s.tan()).powi(2);
        0.5 * (rs + rp)
    }

    #[test]
    fn normal_incidence_is_the_squared_index_contrast() {
        for (n1, n2) in [(1.0f64, 1.5f64), (1.5, 1.0), (1.0, 1.4), (1.33, 1.45)] {
            let want = ((n1 - n2) / (n1 + n2)).powi(2);
            let (r, ct) = fresnel(n1, n2, 1.0);
            assert!((r - want).abs() < 1e-15, "{n1}->{n2}: {r} vs {want}");
            assert_eq!(ct, 1.0);
        }
        assert!((fresnel(1.0, 1.5, 1.0).0 - 0.04).abs() < 1e-15);
        // Just off normal the general branch must agree with the special case.
        let (r, _) = fresnel(1.0, 1.5, 1.0 - 1e-9);
        assert!((r - 0.04).abs() < 1e-9, "{r}");
    }

    #[test]
    fn matched_indices_reflect_nothing() {
        for c in [0.0, 0.3, 1.0] {
            assert_eq!(fresnel(1.4, 1.4, c), (0.0, c));
        }
    }

    #[test]
    fn total_internal_reflection_beyond_the_critical_angle() {
        let (n1, n2) = (1.5, 1.0);
        let cc = critical_cos(n1, n2);
        assert!((cc - (1.0f64 - 1.0 / 2.25).sqrt()).abs() < 1e-15);
        assert_eq!(fresnel(n1, n2, cc * 0.999).0, 1.0);
        assert_eq!(fresnel(n1, n2, 0.0).0, 1.0);
        // R → 1 continuously as the critical angle is approached from inside the cone.
        let (r, ct) = fresnel(n1, n2, cc + 1e-10);
        assert!(r > 0.999, "{r}");
        assert!(ct < 1e-3, "{ct}");
        assert_eq!(critical_cos(1.0, 1.5), 0.0);
        // Grazing incidence from the rare side also tends to 1.
        assert!(fresnel(1.0, 1.5, 1e-8).0 > 0.9999);
    }

    #[test]
    fn brewster_angle_leaves_only_s_polarisation() {
        for (n1, n2) in [(1.0f64, 1.5f64), (1.4, 1.0)] {
            let theta_b = (n2 / n1).atan();
            let (r, _) = fresnel(n1, n2, theta_b.cos());
            let rs = ((n1 * n1 - n2 * n2) / (n1 * n1 + n2 * n2)).powi(2);
            assert!(
                (r - 0.5 * rs).abs() < 1e-14,
                "{n1}->{n2}: {r} vs {}",
                0.5 * rs
            );
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]

        #[test]
        fn cosine_form_matches_angle_form(
            n1 in 1.0f64..2.0, n2 in 1.0f64..2.0, theta in 0.01f64..1.56
        ) {
            prop_assume!((n1 - n2).abs() > 1e-3);
            let (r, _) = fresnel(n1, n2, theta.cos());
            let want = fresnel_angles(n1, n2, theta);
            prop_assert!((0.0..=1.0).contains(&r));
            prop_assert!((r - want).abs() < 1e-9, "{} vs {}", r, want);
        }

        #[test]
        fn reflectance_is_the_same_both_ways_through_an_interface(
            n1 in 1.0f64..2.0, n2 in 1.0f64..2.0, cos_i in 0.0f64..1.0
        ) {
            let (r12, cos_t) = fresnel(n1, n2, cos_i);
            prop_assume!(r12 < 1.0);
            // Stokes reciprocity: the transmitted ray reversed sees the same reflectance.
            let (r21, back) = fresnel(n2, n1, cos_t);
            prop_assert!((r12 - r21).abs() < 1e-9, "{} vs {}", r12, r21);
            prop_assert!((back - cos_i).abs() < 1e-9);
        }
    }
}
