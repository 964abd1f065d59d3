//! A small deterministic PRNG for the simulator (no `rand` dependency).
//!
//! - Generator: xoshiro256** (Blackman & Vigna 2018), 256-bit state, period 2^256 − 1, seeded by
//!   SplitMix64 so that any 64-bit key gives a well-mixed, non-zero state.
//! - Streams: every use of randomness asks for its own generator keyed by
//!   `(seed, stream, index, sub)` (see [`Rng::for_stream`]), e.g. sensor noise of capture `k`,
//!   row `y`. Frame `k` is therefore identical whatever was rendered before it, in whatever order
//!   and on however many threads: a resumed session re-renders exactly the frames it lost, and a
//!   test can ask for frame 17 alone.
//! - Uniforms: the top 53 bits scaled to `[0, 1)`.
//! - Normal: the ziggurat method, 128 layers, in Doornik's (2005) "ZIGNOR" form: one 64-bit
//!   draw gives the layer (low 7 bits) and the abscissa (top 53 bits); the tail beyond
//!   R = 3.4426 uses Marsaglia's exponential rejection. About 99 % of draws need no logarithm,
//!   which matters at ~10⁶ noise samples per frame.
//! - Poisson: inversion (sequential search) for λ < 10, exact; Hörmann's PTRS transformed
//!   rejection for 10 ≤ λ < 1000, exact; above that, a normal approximation with continuity
//!   correction, `round(λ + √λ·z)` clamped at 0 (skewness 1/√λ ≤ 0.032 there, far below what a
//!   camera frame can show, and 4–5× cheaper).

/// The SplitMix64 output function (Steele, Lea, Flood 2014): a bijective 64-bit mixer.
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

/// SplitMix64: a 64-bit state advanced by the golden-ratio increment; used only for seeding.
#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// A generator starting at `seed`.
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN);
        mix64(self.state)
    }
}

/// Named randomness streams, so that noise, faults and scene texture never share numbers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// Camera noise (photon + read) of one capture; `sub` is the row.
    Sensor = 1,
    /// Injected faults (drop / stale) of one capture.
    Fault = 2,
    /// Scene texture (phases of the low-frequency variation).
    Scene = 3,
}

/// xoshiro256** with cached normal variate.
#[derive(Debug, Clone)]
pub struct Rng {
    s: [u64; 4],
}

const ZIG_LAYERS: usize = 128;
/// Start of the tail of the 128-layer normal ziggurat.
const ZIG_R: f64 = 3.442_619_855_899;
/// Area of each layer.
const ZIG_V: f64 = 9.912_563_035_262_17e-3;

/// Layer edges `x` (x[0] = V/f(R) for the base strip, x[1] = R, …, x[128] = 0) and the ratios
/// `r[i] = x[i+1]/x[i]` below which a draw is inside the layer's core rectangle.
struct ZigTables {
    x: [f64; ZIG_LAYERS + 1],
    r: [f64; ZIG_LAYERS],
}

fn zig_tables() -> &'static ZigTables {
    static TABLES: std::sync::OnceLock<ZigTables> = std::sync::OnceLock::new();
    TABLES.get_or_init(|| {
        let mut x = [0.0f64; ZIG_LAYERS + 1];
        let mut f = (-0.5 * ZIG_R * ZIG_R).exp();
        x[0] = ZIG_V / f;
        x[1] = ZIG_R;
        for i in 2..ZIG_LAYERS {
            x[i] = (-2.0 * (ZIG_V / x[i - 1] + f).ln()).sqrt();
            f = (-0.5 * x[i] * x[i]).exp();
        }
        x[ZIG_LAYERS] = 0.0;
        let mut r = [0.0f64; ZIG_LAYERS];
        for i in 0..ZIG_LAYERS {
            r[i] = x[i + 1] / x[i];
        }
        ZigTables { x, r }
    })
}

impl Rng {
    /// A generator whose state is four SplitMix64 outputs from `seed`.
    pub fn from_seed(seed: u64) -> Self {
        let mut sm = SplitMix64::new(seed);
        let mut s = [sm.next_u64(), sm.next_u64(), sm.next_u64(), sm.next_u64()];
        if s == [0; 4] {
            // The all-zero state is the one fixed point of xoshiro; SplitMix64 cannot produce it
            // in practice, but guard anyway.
            s[0] = GOLDEN;
        }
        Self { s }
    }

    /// The generator of one stream: the key chains `mix64` over seed, stream, index and sub, so
    /// neighbouring indices give unrelated states.
    pub fn for_stream(seed: u64, stream: Stream, index: u64, sub: u64) -> Self {
        let mut k = mix64(seed ^ mix64((stream as u64).wrapping_mul(GOLDEN)));
        k = mix64(k ^ mix64(index.wrapping_add(0x632b_e59b_d9b4_e019)));
        k = mix64(k ^ mix64(sub.wrapping_add(0xd1b5_4a32_d192_ed03)));
        Self::from_seed(k)
    }

    /// The next 64 random bits (xoshiro256**).
    pub fn next_u64(&mut self) -> u64 {
        let result = self.s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = self.s[1] << 17;
        self.s[2] ^= self.s[0];
        self.s[3] ^= self.s[1];
        self.s[1] ^= self.s[2];
        self.s[0] ^= self.s[3];
        self.s[2] ^= t;
        self.s[3] = self.s[3].rotate_left(45);
        result
    }

    /// Uniform in `[0, 1)` with 53 random bits.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Standard normal variate (ziggurat).
    pub fn normal(&mut self) -> f64 {
        let z = zig_tables();
        loop {
            let bits = self.next_u64();
            let i = (bits & 0x7f) as usize;
            let u = 2.0 * ((bits >> 11) as f64 * (1.0 / (1u64 << 53) as f64)) - 1.0;
            let (xi, xi1, ri) = (z.x[i], z.x[i + 1], z.r[i]);
            if u.abs() < ri {
                return u * xi;
            }
            if i == 0 {
                return self.normal_tail(ZIG_R, u < 0.0);
            }
            let x = u * xi;
            let f0 = (-0.5 * (xi * xi - x * x)).exp();
            let f1 = (-0.5 * (xi1 * xi1 - x * x)).exp();
            if f1 + self.next_f64() * (f0 - f1) < 1.0 {
                return x;
            }
        }
    }

    /// A normal variate beyond `min` (Marsaglia 1964), negated when `negative`.
    fn normal_tail(&mut self, min: f64, negative: bool) -> f64 {
        loop {
            // ln of (0, 1]: 1 − U avoids ln(0).
            let x = (1.0 - self.next_f64()).ln() / min;
            let y = (1.0 - self.next_f64()).ln();
            if -2.0 * y >= x * x {
                return if negative { x - min } else { min - x };
            }
        }
    }

    /// Poisson variate of mean `lambda` (0 for non-positive or non-finite means).
    pub fn poisson(&mut self, lambda: f64) -> f64 {
        if lambda.is_nan() || lambda <= 0.0 || !lambda.is_finite() {
            return 0.0;
        }
        if lambda < 10.0 {
            self.poisson_inversion(lambda)
        } else if lambda < 1000.0 {
            self.poisson_ptrs(lambda)
        } else {
            // Non-negative and far below 2^52: truncating x + 0.5 is round-half-up, without the
            // libm call `round` costs on baseline x86-64.
            let v = (lambda + lambda.sqrt() * self.normal()).max(0.0);
            (v + 0.5) as u64 as f64
        }
    }

    fn poisson_inversion(&mut self, lambda: f64) -> f64 {
        let u = self.next_f64();
        let mut p = (-lambda).exp();
        let mut cdf = p;
        let mut k = 0.0;
        // λ < 10: P(K > 60) < 1e-25, so the cap never bites except on rounding of the CDF.
        while u > cdf && k < 60.0 {
            k += 1.0;
            p *= lambda / k;
            cdf += p;
        }
        k
    }

    /// PTRS (Hörmann 1993, "The transformed rejection method for generating Poisson random
    /// variables"), exact for λ ≥ 10.
    fn poisson_ptrs(&mut self, lambda: f64) -> f64 {
        let slam = lambda.sqrt();
        let b = 0.931 + 2.53 * slam;
        let a = -0.059 + 0.02483 * b;
        let vr = 0.9277 - 3.6224 / (b - 2.0);
        // Only the slow path (~14 % of draws) needs these logarithms.
        let mut logs: Option<(f64, f64)> = None;
        loop {
            let u = self.next_f64() - 0.5;
            let v = self.next_f64();
            let us = 0.5 - u.abs();
            let k = ((2.0 * a / us + b) * u + lambda + 0.43).floor();
            if us >= 0.07 && v <= vr {
                return k;
            }
            if k < 0.0 || (us < 0.013 && v > us) {
                continue;
            }
            let (loglam, log_inv_alpha) =
                *logs.get_or_insert_with(|| (lambda.ln(), (1.1239 + 1.1328 / (b - 3.4)).ln()));
            let lhs = v.ln() + log_inv_alpha - (a / (us * us) + b).ln();
            let rhs = -lambda + k * loglam - ln_factorial(k);
            if lhs <= rhs {
                return k;
            }
        }
    }
}

/// ln(k!) for a non-negative integer-valued `k`: exact table below 10, Stirling series above
/// (error < 1e-12 there).
pub fn ln_factorial(k: f64) -> f64 {
    const TABLE: [f64; 10] = [
        0.0,
        0.0,
        std::f64::consts::LN_2,
        1.791_759_469_228_055,
        3.178_053_830_347_945_8,
        4.787_491_742_782_046,
        6.579_251_212_010_101,
        8.525_161_361_065_415,
        10.604_602_902_745_25,
        12.801_827_480_081_469,
    ];
    if k < 10.0 {
        let i = k.max(0.0) as usize;
        return TABLE.get(i).copied().unwrap_or(0.0);
    }
    let x = k + 1.0;
    let inv = 1.0 / x;
    let inv2 = inv * inv;
    (x - 0.5) * x.ln() - x
        + 0.5 * (2.0 * std::f64::consts::PI).ln()
        + inv * (1.0 / 12.0 - inv2 * (1.0 / 360.0 - inv2 * (1.0 / 1260.0 - inv2 / 1680.0)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mean_var(xs: &[f64]) -> (f64, f64) {
        let n = xs.len() as f64;
        let m = xs.iter().sum::<f64>() / n;
        let v = xs.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0);
        (m, v)
    }

    #[test]
    fn xoshiro_matches_reference_recurrence() {
        // Reference values of xoshiro256** from state {1, 2, 3, 4} (Vigna's reference C code).
        let mut r = Rng { s: [1, 2, 3, 4] };
        assert_eq!(r.next_u64(), 11520);
        assert_eq!(r.next_u64(), 0);
        assert_eq!(r.next_u64(), 1509978240);
        assert_eq!(r.next_u64(), 1215971899390074240);
    }

    #[test]
    fn streams_are_deterministic_and_distinct() {
        let a: Vec<u64> = {
            let mut r = Rng::for_stream(7, Stream::Sensor, 3, 10);
            (0..4).map(|_| r.next_u64()).collect()
        };
        let b: Vec<u64> = {
            let mut r = Rng::for_stream(7, Stream::Sensor, 3, 10);
            (0..4).map(|_| r.next_u64()).collect()
        };
        assert_eq!(a, b);
        for (seed, stream, idx, sub) in [
            (8, Stream::Sensor, 3, 10),
            (7, Stream::Fault, 3, 10),
            (7, Stream::Sensor, 4, 10),
            (7, Stream::Sensor, 3, 11),
        ] {
            let mut r = Rng::for_stream(seed, stream, idx, sub);
            let c: Vec<u64> = (0..4).map(|_| r.next_u64()).collect();
            assert_ne!(a, c, "stream ({seed},{stream:?},{idx},{sub}) collides");
        }
    }

    #[test]
    fn uniform_and_normal_moments() {
        let mut r = Rng::from_seed(42);
        let u: Vec<f64> = (0..200_000).map(|_| r.next_f64()).collect();
        let (m, v) = mean_var(&u);
        assert!((m - 0.5).abs() < 0.003, "uniform mean {m}");
        assert!((v - 1.0 / 12.0).abs() < 0.001, "uniform var {v}");
        assert!(u.iter().all(|&x| (0.0..1.0).contains(&x)));
        let z: Vec<f64> = (0..200_000).map(|_| r.normal()).collect();
        let (m, v) = mean_var(&z);
        assert!(m.abs() < 0.01, "normal mean {m}");
        assert!((v - 1.0).abs() < 0.015, "normal var {v}");
        let tail = z.iter().filter(|x| x.abs() > 1.96).count() as f64 / z.len() as f64;
        assert!(
            (tail - 0.05).abs() < 0.003,
            "normal two-sided 5% tail {tail}"
        );
    }

    #[test]
    fn poisson_moments_in_every_regime() {
        let mut r = Rng::from_seed(1234);
        // Inversion, PTRS and normal regimes; standard error of the mean is sqrt(λ/n).
        for &lambda in &[0.3, 4.0, 9.9, 10.0, 37.5, 400.0, 999.0, 5000.0, 1.0e6] {
            let n = 40_000;
            let xs: Vec<f64> = (0..n).map(|_| r.poisson(lambda)).collect();
            assert!(xs.iter().all(|&x| x >= 0.0 && x.fract() == 0.0));
            let (m, v) = mean_var(&xs);
            let se = (lambda / n as f64).sqrt();
            assert!((m - lambda).abs() < 5.0 * se, "λ={lambda}: mean {m}");
            // Var of the sample variance ≈ (2λ² + λ)/n for Poisson.
            let se_v = ((2.0 * lambda * lambda + lambda) / n as f64).sqrt();
            assert!((v - lambda).abs() < 5.0 * se_v, "λ={lambda}: var {v}");
        }
        assert_eq!(r.poisson(0.0), 0.0);
        assert_eq!(r.poisson(-3.0), 0.0);
        assert_eq!(r.poisson(f64::NAN), 0.0);
    }

    #[test]
    fn poisson_small_lambda_pmf() {
        // P(0) = e^-λ and P(1) = λ e^-λ exactly for the inversion branch.
        let mut r = Rng::from_seed(99);
        let lambda = 1.5;
        let n = 100_000;
        let mut counts = [0usize; 3];
        for _ in 0..n {
            let k = r.poisson(lambda) as usize;
            if k < 3 {
                counts[k] += 1;
            }
        }
        let p0 = (-lambda).exp();
        let p1 = lambda * p0;
        for (k, p) in [(0, p0), (1, p1)] {
            let got = counts[k] as f64 / n as f64;
            let se = (p * (1.0 - p) / n as f64).sqrt();
            assert!((got - p).abs() < 5.0 * se, "P({k}) = {got}, want {p}");
        }
    }

    #[test]
    fn ln_factorial_matches_product() {
        let mut acc = 0.0f64;
        for k in 1..=170u32 {
            acc += (k as f64).ln();
            let got = ln_factorial(k as f64);
            assert!(
                (got - acc).abs() < 1e-9 * acc.max(1.0),
                "ln({k}!) = {got}, want {acc}"
            );
        }
        assert_eq!(ln_factorial(0.0), 0.0);
    }
}
