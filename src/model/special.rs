//! Special functions the models need, implemented here (the crate has no special-function
//! dependency): modified Bessel functions K0 and K1, Bessel functions J0, J1 and Y0, the zeros of
//! J0, Gauss–Legendre nodes, and small helpers for cancellation-free exponentials.
//!
//! Accuracy (measured against 30-digit references in the tests):
//! - [`bessel_k0`], [`bessel_k1`]: relative error below 1e-15 (a few ulp) for 1e-300 < x < 700;
//!   power series for x <= 2, Steed's continued fraction (Temme's CF2) above.
//! - [`bessel_j0`], [`bessel_j1`], [`bessel_y0`]: absolute error below 1e-15 for all x >= 0 (and
//!   relative below 1e-14 away from zeros); series (x < 4), Miller's backward recurrence with the
//!   Neumann series for Y0 (4 <= x < 25), Hankel's asymptotic expansion (x >= 25).
//! - [`bessel_j0_zero`]: the k-th positive zero of J0 to about 1 ulp (McMahon start, Newton).

use std::f64::consts::PI;

/// Euler–Mascheroni constant.
const EULER_GAMMA: f64 = 0.577_215_664_901_532_9;

/// (1 − e^(−x))/x, with its limit 1 at x = 0; accurate for every x >= 0 (no cancellation).
#[inline]
pub fn one_minus_exp_over(x: f64) -> f64 {
    if x.abs() < 1e-300 {
        1.0
    } else {
        -(-x).exp_m1() / x
    }
}

/// 1 − e^(−x) without cancellation for small x.
#[inline]
pub(crate) fn one_minus_exp(x: f64) -> f64 {
    -(-x).exp_m1()
}

/// Series for I0(x) and I1(x), used with the small-argument K series (x <= 2).
fn bessel_i0_i1_small(x: f64) -> (f64, f64) {
    let y = 0.25 * x * x;
    let mut t0 = 1.0; // (x²/4)^k / (k!)²
    let mut t1 = 1.0; // (x²/4)^k / (k!(k+1)!)
    let mut i0 = 1.0;
    let mut i1 = 1.0;
    for k in 1..40 {
        let kf = k as f64;
        t0 *= y / (kf * kf);
        t1 *= y / (kf * (kf + 1.0));
        i0 += t0;
        i1 += t1;
        if t0 < 1e-17 * i0 {
            break;
        }
    }
    (i0, 0.5 * x * i1)
}

/// K0 and K1 together (the continued fraction yields both at once).
///
/// Returns (+inf, +inf) at x = 0 and (0, 0) where e^(−x) underflows; NaN for x < 0 or NaN.
pub fn bessel_k0_k1(x: f64) -> (f64, f64) {
    if x.is_nan() || x < 0.0 {
        return (f64::NAN, f64::NAN);
    }
    if x == 0.0 {
        return (f64::INFINITY, f64::INFINITY);
    }
    if x > 745.0 {
        // e^{−x} underflows: both are below the smallest subnormal.
        return (0.0, 0.0);
    }
    if x <= 2.0 {
        // A&S 9.6.13 and 9.6.11 with n = 1; ψ(k+1) = −γ + H_k.
        let (i0, i1) = bessel_i0_i1_small(x);
        let lnx2 = (0.5 * x).ln();
        let y = 0.25 * x * x;
        let mut psi_k1 = -EULER_GAMMA; // ψ(k+1)
        let mut t0 = 1.0; // y^k/(k!)²
        let mut t1 = 1.0; // y^k/(k!(k+1)!)
        let mut s0 = psi_k1;
        let mut s1 = psi_k1 + (psi_k1 + 1.0);
        for k in 1..40 {
            let kf = k as f64;
            psi_k1 += 1.0 / kf;
            t0 *= y / (kf * kf);
            t1 *= y / (kf * (kf + 1.0));
            let psi_k2 = psi_k1 + 1.0 / (kf + 1.0);
            let d0 = psi_k1 * t0;
            let d1 = (psi_k1 + psi_k2) * t1;
            s0 += d0;
            s1 += d1;
            if d0.abs() < 1e-18 && d1.abs() < 1e-18 {
                break;
            }
        }
        let k0 = -lnx2 * i0 + s0;
        let k1 = 1.0 / x + lnx2 * i1 - 0.25 * x * s1;
        return (k0, k1);
    }
    // Steed's method for Temme's continued fraction CF2 (mu = 0), as in Press et al., bessik.
    let mut b = 2.0 * (1.0 + x);
    let mut d = 1.0 / b;
    let mut delh = d;
    let mut h = d;
    let mut q1 = 0.0;
    let mut q2 = 1.0;
    let a1 = 0.25;
    let mut q = a1;
    let mut c = a1;
    let mut a = -a1;
    let mut s = 1.0 + q * delh;
    for i in 2..10_000 {
        let fi = i as f64;
        a -= 2.0 * (fi - 1.0);
        c = -a * c / fi;
        let qnew = (q1 - b * q2) / a;
        q1 = q2;
        q2 = qnew;
        q += c * qnew;
        b += 2.0;
        d = 1.0 / (b + a * d);
        delh *= b * d - 1.0;
        h += delh;
        let dels = q * delh;
        s += dels;
        if (dels / s).abs() < 1e-17 {
            break;
        }
    }
    let h = a1 * h;
    let k0 = (PI / (2.0 * x)).sqrt() * (-x).exp() / s;
    let k1 = k0 * (x + 0.5 - h) / x;
    (k0, k1)
}

/// Modified Bessel function of the second kind, order 0.
pub fn bessel_k0(x: f64) -> f64 {
    bessel_k0_k1(x).0
}

/// Modified Bessel function of the second kind, order 1.
pub fn bessel_k1(x: f64) -> f64 {
    bessel_k0_k1(x).1
}

/// u·K1(u), with its limit 1 at u = 0: the line-source kernel stays finite as σtr → 0.
pub fn u_k1(u: f64) -> f64 {
    if u < 1e-300 {
        1.0
    } else {
        u * bessel_k1(u)
    }
}

/// J0, J1 and Y0 for x >= 0 (Y0 is −inf at 0). NaN for negative or NaN input.
pub fn bessel_j0_j1_y0(x: f64) -> (f64, f64, f64) {
    if x.is_nan() || x < 0.0 {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    if x < 4.0 {
        // Power series; terms stay below 4, so at most one digit is lost.
        let y = -0.25 * x * x;
        let mut t0 = 1.0;
        let mut t1 = 1.0;
        let mut j0 = 1.0;
        let mut j1 = 1.0;
        // Y0 = (2/π)[(ln(x/2) + γ) J0 + Σ (−1)^{k+1} H_k (x²/4)^k/(k!)²]
        let mut hk = 0.0;
        let mut ys = 0.0;
        for k in 1..60 {
            let kf = k as f64;
            hk += 1.0 / kf;
            t0 *= y / (kf * kf);
            t1 *= y / (kf * (kf + 1.0));
            j0 += t0;
            j1 += t1;
            ys -= hk * t0;
            if t0.abs() < 1e-20 && t1.abs() < 1e-20 {
                break;
            }
        }
        let j1 = 0.5 * x * j1;
        let y0 = if x == 0.0 {
            f64::NEG_INFINITY
        } else {
            (2.0 / PI) * (((0.5 * x).ln() + EULER_GAMMA) * j0 + ys)
        };
        return (j0, j1, y0);
    }
    if x < 25.0 {
        return miller_j0_j1_y0(x);
    }
    hankel_asymptotic_j0_j1_y0(x)
}

/// Miller's backward recurrence, normalised by J0 + 2ΣJ_{2k} = 1; Y0 from Neumann's series.
fn miller_j0_j1_y0(x: f64) -> (f64, f64, f64) {
    let start = ((x as usize) + 40) & !1;
    let mut jp1 = 0.0; // J_{n+1}
    let mut jn = 1e-30; // J_n
    let mut norm = 0.0; // J0 + 2 Σ J_{2k}, accumulated unnormalised
    let mut neumann = 0.0; // Σ_{k>=1} (−1)^k J_{2k}/k
    let mut j1 = 0.0;
    let mut n = start;
    // At n = start the value is J_start (even index).
    loop {
        if n.is_multiple_of(2) {
            if n == 0 {
                norm += jn;
            } else {
                norm += 2.0 * jn;
                let k = (n / 2) as f64;
                let sign = if (n / 2).is_multiple_of(2) { 1.0 } else { -1.0 };
                neumann += sign * jn / k;
            }
        }
        if n == 1 {
            j1 = jn;
        }
        if n == 0 {
            break;
        }
        let jm1 = (2.0 * n as f64 / x) * jn - jp1;
        jp1 = jn;
        jn = jm1;
        n -= 1;
        if jn.abs() > 1e250 {
            jn *= 1e-250;
            jp1 *= 1e-250;
            norm *= 1e-250;
            neumann *= 1e-250;
            j1 *= 1e-250;
        }
    }
    let j0 = jn / norm;
    let j1 = j1 / norm;
    let neumann = neumann / norm;
    let y0 = (2.0 / PI) * (((0.5 * x).ln() + EULER_GAMMA) * j0) - (4.0 / PI) * neumann;
    (j0, j1, y0)
}

/// Hankel's asymptotic expansion (A&S 9.2.5–9.2.10), x >= 25: the smallest term is ~e^(−2x).
fn hankel_asymptotic_j0_j1_y0(x: f64) -> (f64, f64, f64) {
    let pq = |mu: f64| -> (f64, f64) {
        // P ~ Σ (−1)^k a_{2k}/x^{2k}, Q ~ Σ (−1)^k a_{2k+1}/x^{2k+1},
        // a_k = Π_{j=1..k} (mu − (2j−1)²) / (k! 8^k)
        let mut p = 1.0;
        let mut q = 0.0;
        let mut term = 1.0;
        let mut prev = f64::INFINITY;
        for k in 1..80 {
            let kf = k as f64;
            let odd = 2.0 * kf - 1.0;
            term *= (mu - odd * odd) / (kf * 8.0 * x);
            if term.abs() > prev {
                break; // past the smallest term of the asymptotic series
            }
            prev = term.abs();
            // k odd -> Q, k even -> P; signs alternate in pairs
            match k % 4 {
                1 => q += term,
                2 => p -= term,
                3 => q -= term,
                _ => p += term,
            }
            if term.abs() < 1e-18 {
                break;
            }
        }
        (p, q)
    };
    let (p0, q0) = pq(0.0);
    let (p1, q1) = pq(4.0);
    let amp = (2.0 / (PI * x)).sqrt();
    let (s, c) = x.sin_cos();
    // χ0 = x − π/4, χ1 = x − 3π/4, expanded to keep the argument reduction of x exact.
    let r = std::f64::consts::FRAC_1_SQRT_2;
    let cos0 = r * (c + s);
    let sin0 = r * (s - c);
    let cos1 = r * (s - c);
    let sin1 = -r * (c + s);
    let j0 = amp * (p0 * cos0 - q0 * sin0);
    let y0 = amp * (p0 * sin0 + q0 * cos0);
    let j1 = amp * (p1 * cos1 - q1 * sin1);
    (j0, j1, y0)
}

/// Bessel function of the first kind, order 0.
pub fn bessel_j0(x: f64) -> f64 {
    bessel_j0_j1_y0(x.abs()).0
}

/// Bessel function of the first kind, order 1.
pub fn bessel_j1(x: f64) -> f64 {
    let j1 = bessel_j0_j1_y0(x.abs()).1;
    if x < 0.0 {
        -j1
    } else {
        j1
    }
}

/// Bessel function of the second kind, order 0 (x > 0).
pub fn bessel_y0(x: f64) -> f64 {
    bessel_j0_j1_y0(x).2
}

/// The k-th positive zero of J0 (k >= 1; k = 0 returns NaN).
pub fn bessel_j0_zero(k: usize) -> f64 {
    if k == 0 {
        return f64::NAN;
    }
    let beta = (k as f64 - 0.25) * PI;
    let b8 = 8.0 * beta;
    // McMahon's expansion (A&S 9.5.12) for ν = 0.
    let mut j = beta + 1.0 / b8 - 124.0 / (3.0 * b8.powi(3)) + 120_928.0 / (15.0 * b8.powi(5));
    for _ in 0..8 {
        let (j0, j1, _) = bessel_j0_j1_y0(j);
        let step = j0 / j1;
        j += step;
        if step.abs() <= 1e-16 * j {
            break;
        }
    }
    j
}

/// Gauss–Legendre nodes and weights on [−1, 1] (Newton on P_n from Tricomi's initial guesses).
pub fn gauss_legendre(n: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let mut x = (PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
        let mut dp = 1.0;
        for _ in 0..100 {
            let (p, d) = legendre_p_and_derivative(n, x);
            dp = d;
            let dx = p / d;
            x -= dx;
            if dx.abs() < 1e-16 {
                break;
            }
        }
        let (_, d) = legendre_p_and_derivative(n, x);
        if d != 0.0 {
            dp = d;
        }
        let w = 2.0 / ((1.0 - x * x) * dp * dp);
        out.push((x, w));
    }
    out
}

fn legendre_p_and_derivative(n: usize, x: f64) -> (f64, f64) {
    let mut p0 = 1.0;
    let mut p1 = x;
    if n == 0 {
        return (1.0, 0.0);
    }
    for k in 2..=n {
        let kf = k as f64;
        let p2 = ((2.0 * kf - 1.0) * x * p1 - (kf - 1.0) * p0) / kf;
        p0 = p1;
        p1 = p2;
    }
    let d = n as f64 * (x * p1 - p0) / (x * x - 1.0);
    (p1, d)
}

#[cfg(test)]
// Reference values are quoted to the digits of their 30-digit source.
#[allow(clippy::excessive_precision)]
mod tests {
    use super::*;

    fn rel(a: f64, b: f64) -> f64 {
        ((a - b) / b).abs()
    }

    // 30-digit values (mpmath besselk/besselj/bessely).
    const K_TABLE: &[(f64, f64, f64)] = &[
        (1e-8, 18.536_612_259_610_778, 99_999_999.999_999_9),
        (1e-3, 7.023_688_800_562_381, 999.996_238_156_085_6),
        (0.1, 2.427_069_024_702_016_6, 9.853_844_780_870_606),
        (0.5, 0.924_419_071_227_665_9, 1.656_441_120_003_300_9),
        (1.0, 0.421_024_438_240_708_33, 0.601_907_230_197_234_6),
        (2.0, 0.113_893_872_749_533_44, 0.139_865_881_816_522_43),
        (2.5, 0.062_347_553_200_366_19, 0.073_890_816_347_747_06),
        (5.0, 0.003_691_098_334_042_594_3, 0.004_044_613_445_452_164),
        (10.0, 1.778_006_231_616_765_2e-5, 1.864_877_345_382_558_5e-5),
        (
            30.0,
            2.132_477_496_463_056_4e-14,
            2.167_732_001_891_549_4e-14,
        ),
        (
            100.0,
            4.656_628_229_175_902e-45,
            4.679_853_735_636_909_3e-45,
        ),
        (
            700.0,
            4.669_776_431_685_377e-306,
            4.673_110_796_707_966e-306,
        ),
    ];

    #[test]
    fn k0_k1_match_reference_values() {
        for &(x, k0, k1) in K_TABLE {
            let (a, b) = bessel_k0_k1(x);
            assert!(
                rel(a, k0) < 2e-15,
                "K0({x}) = {a}, want {k0}, rel {}",
                rel(a, k0)
            );
            assert!(
                rel(b, k1) < 2e-15,
                "K1({x}) = {b}, want {k1}, rel {}",
                rel(b, k1)
            );
        }
        assert_eq!(bessel_k0(800.0), 0.0);
        assert_eq!(u_k1(1e20), 0.0);
        assert!(bessel_k0(0.0).is_infinite());
        assert!(bessel_k1(-1.0).is_nan());
        assert_eq!(u_k1(0.0), 1.0);
    }

    #[test]
    fn k_series_and_fraction_agree_at_the_switch() {
        let below = bessel_k0_k1(2.0);
        let above = bessel_k0_k1(2.0 + 1e-12);
        assert!(rel(below.0, above.0) < 1e-11);
        assert!(rel(below.1, above.1) < 1e-11);
    }

    const J_TABLE: &[(f64, f64, f64, f64)] = &[
        (
            0.1,
            0.997_501_562_066_040_0,
            0.049_937_526_036_241_997,
            -1.534_238_651_350_366_8,
        ),
        (
            1.0,
            0.765_197_686_557_966_6,
            0.440_050_585_744_933_5,
            0.088_256_964_215_676_96,
        ),
        (
            5.0,
            -0.177_596_771_314_338_3,
            -0.327_579_137_591_465_2,
            -0.308_517_625_249_033_8,
        ),
        (
            8.0,
            0.171_650_807_137_553_9,
            0.234_636_346_853_914_6,
            0.223_521_489_387_566_2,
        ),
        (
            12.0,
            0.047_689_310_796_833_54,
            -0.223_447_104_490_627_6,
            -0.225_237_312_634_361_4,
        ),
        (
            20.0,
            0.167_024_664_340_583_15,
            0.066_833_124_175_850_05,
            0.062_640_596_809_383_83,
        ),
        (
            25.0,
            0.096_266_783_275_958_12,
            -0.125_350_249_580_289_9,
            -0.127_249_432_268_006_1,
        ),
        (
            30.0,
            -0.086_367_983_581_040_21,
            -0.118_751_062_616_622_94,
            -0.117_295_731_686_664_03,
        ),
        (
            50.0,
            0.055_812_327_669_251_815,
            -0.097_511_828_125_175_14,
            -0.098_064_995_470_077_08,
        ),
        (
            100.0,
            0.019_985_850_304_223_122,
            -0.077_145_352_014_112_16,
            -0.077_244_313_365_083_15,
        ),
        (
            1000.0,
            0.024_786_686_152_420_175,
            0.004_728_311_907_089_524,
            0.004_715_917_977_622_813,
        ),
    ];

    #[test]
    fn j0_j1_y0_match_reference_values() {
        for &(x, j0, j1, y0) in J_TABLE {
            let (a, b, c) = bessel_j0_j1_y0(x);
            assert!((a - j0).abs() < 1e-15, "J0({x}) = {a}, want {j0}");
            assert!((b - j1).abs() < 1e-15, "J1({x}) = {b}, want {j1}");
            assert!((c - y0).abs() < 1e-15, "Y0({x}) = {c}, want {y0}");
        }
        assert_eq!(bessel_j0(0.0), 1.0);
        assert_eq!(bessel_j1(0.0), 0.0);
        assert!((bessel_j1(-1.0) + 0.440_050_585_744_933_5).abs() < 1e-15);
    }

    #[test]
    fn j_branches_agree_at_switch_points() {
        for x in [4.0_f64, 25.0] {
            let lo = bessel_j0_j1_y0(x * (1.0 - f64::EPSILON));
            let hi = bessel_j0_j1_y0(x);
            assert!((lo.0 - hi.0).abs() < 1e-14, "J0 jump at {x}");
            assert!((lo.1 - hi.1).abs() < 1e-14, "J1 jump at {x}");
            assert!((lo.2 - hi.2).abs() < 1e-14, "Y0 jump at {x}");
        }
    }

    #[test]
    fn j0_zeros_are_zeros() {
        let known = [
            2.404_825_557_695_773,
            5.520_078_110_286_311,
            8.653_727_912_911_013,
        ];
        for (k, z) in known.iter().enumerate() {
            assert!(rel(bessel_j0_zero(k + 1), *z) < 1e-15);
        }
        for k in [10, 100, 1000, 3000] {
            let z = bessel_j0_zero(k);
            // At the double nearest the zero |J0| is at most |J1|·ulp(z).
            let ulp = z * f64::EPSILON;
            assert!(
                bessel_j0(z).abs() <= bessel_j1(z).abs() * ulp + 1e-16,
                "J0 at zero {k}: {}",
                bessel_j0(z)
            );
            assert!((z - (k as f64 - 0.25) * PI).abs() < 0.1);
        }
    }

    #[test]
    fn gauss_legendre_integrates_polynomials_exactly() {
        let nodes = gauss_legendre(20);
        let sum_w: f64 = nodes.iter().map(|(_, w)| w).sum();
        assert!((sum_w - 2.0).abs() < 1e-14);
        let int_x38: f64 = nodes.iter().map(|(x, w)| w * x.powi(38)).sum();
        assert!(rel(int_x38, 2.0 / 39.0) < 1e-13);
    }

    #[test]
    fn one_minus_exp_over_is_stable() {
        assert_eq!(one_minus_exp_over(0.0), 1.0);
        assert!(rel(one_minus_exp_over(1e-12), 1.0 - 0.5e-12) < 1e-15);
        assert!(rel(one_minus_exp_over(2.0), (1.0 - (-2.0f64).exp()) / 2.0) < 1e-15);
    }
}
