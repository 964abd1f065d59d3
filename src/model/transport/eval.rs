//! Evaluating a table: interpolation to a medium, the kernel's R̂(k), and the absorptions that
//! meet measured totals.

use super::{TransportError, TransportTable};
use crate::model::convolved::{sinc, ConvolvedLine, LineGrid, LineSpread};

/// Four-point (or fewer, on a short axis) Lagrange stencil in ln x on ascending `nodes`: first
/// index, weights, points used. `None` when x lies outside the nodes (beyond a relative 1e-9).
pub(crate) fn stencil(nodes: &[f64], x: f64) -> Option<(usize, [f64; 4], usize)> {
    let n = nodes.len();
    let (lo, hi) = (nodes[0], nodes[n - 1]);
    if !(x.is_finite() && x >= lo * (1.0 - 1e-9) && x <= hi * (1.0 + 1e-9)) {
        return None;
    }
    let m = n.min(4);
    let mut w = [0.0; 4];
    if m == 1 {
        w[0] = 1.0;
        return Some((0, w, 1));
    }
    let u = x.clamp(lo, hi).ln();
    // The interval holding x, then a stencil centred on it where the axis allows.
    let below = nodes
        .partition_point(|&v| v <= x)
        .saturating_sub(1)
        .min(n - 2);
    let first = below.saturating_sub((m - 1) / 2).min(n - m);
    for a in 0..m {
        let ua = nodes[first + a].ln();
        let mut v = 1.0;
        for b in 0..m {
            if b != a {
                let ub = nodes[first + b].ln();
                v *= (u - ub) / (ua - ub);
            }
        }
        w[a] = v;
    }
    Some((first, w, m))
}

/// Interpolates rows of values: Σ W·ln v where every v of the column is positive, Σ W·v
/// otherwise (clamped at 0).
struct Blend {
    lin: Vec<f64>,
    log: Vec<f64>,
    positive: Vec<bool>,
}

impl Blend {
    fn new(n: usize) -> Self {
        Self {
            lin: vec![0.0; n],
            log: vec![0.0; n],
            positive: vec![true; n],
        }
    }

    #[inline]
    fn add(&mut self, weight: f64, row: &[f64]) {
        for (((l, g), p), &v) in self
            .lin
            .iter_mut()
            .zip(self.log.iter_mut())
            .zip(self.positive.iter_mut())
            .zip(row)
        {
            *l += weight * v;
            if v > 0.0 {
                *g += weight * v.ln();
            } else {
                *p = false;
            }
        }
    }

    fn finish(self) -> Vec<f64> {
        self.lin
            .iter()
            .zip(&self.log)
            .zip(&self.positive)
            .map(|((&l, &g), &p)| if p { g.exp() } else { l.max(0.0) })
            .collect()
    }
}

/// The table at one medium: R̂1 and Î on the table's k nodes, for a thickness d.
#[derive(Debug, Clone, PartialEq)]
pub struct TransportKernel {
    d_mm: f64,
    /// (σ's1, σa1, σ's2, σa2), 1/mm.
    medium_per_mm: [f64; 4],
    /// k·d nodes.
    k: Vec<f64>,
    direct: Vec<f64>,
    indirect: Vec<f64>,
}

/// A medium in the table's coordinates: optical thicknesses τ = σ's·d and ratios b = σa/σ's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Scaled {
    pub tau1: f64,
    pub tau2: f64,
    pub b1: f64,
    pub b2: f64,
}

impl TransportTable {
    fn axis(
        &self,
        name: &'static str,
        nodes: &[f64],
        value: f64,
        per_mm: Option<f64>,
    ) -> Result<(usize, [f64; 4], usize), TransportError> {
        stencil(nodes, value).ok_or_else(|| {
            let scale = per_mm.unwrap_or(1.0);
            TransportError::OutOfTable {
                name,
                value: value / scale,
                lo: nodes[0] / scale,
                hi: nodes[nodes.len() - 1] / scale,
                hint: if per_mm.is_some() {
                    " /mm at this thickness"
                } else {
                    ""
                },
            }
        })
    }

    /// R̂1 on the first `k_count` k nodes at (τ1, b1).
    fn direct_rows(
        &self,
        tau1: f64,
        b1: f64,
        d_mm: f64,
        k_count: usize,
    ) -> Result<Vec<f64>, TransportError> {
        let s = &self.settings;
        let (f1, w1, m1) = self.axis("σ's1", &s.tau1, tau1, Some(d_mm))?;
        let (fa, wa, ma) = self.axis("σa1/σ's1", &s.b1, b1, None)?;
        let mut b = Blend::new(k_count);
        for (i, &wi) in w1[..m1].iter().enumerate() {
            for (j, &wj) in wa[..ma].iter().enumerate() {
                let row = self.direct_row(f1 + i, fa + j);
                b.add(wi * wj, &row[..k_count]);
            }
        }
        Ok(b.finish())
    }

    /// Î on the first `k_count` k nodes at a medium.
    fn indirect_rows(
        &self,
        m: Scaled,
        d_mm: f64,
        k_count: usize,
    ) -> Result<Vec<f64>, TransportError> {
        let s = &self.settings;
        let (f1, w1, m1) = self.axis("σ's1", &s.tau1, m.tau1, Some(d_mm))?;
        let (f2, w2, m2) = self.axis("σ's2", &s.tau2, m.tau2, Some(d_mm))?;
        let (fa, wa, ma) = self.axis("σa1/σ's1", &s.b1, m.b1, None)?;
        let (fb, wb, mb) = self.axis("σa2/σ's2", &s.b2, m.b2, None)?;
        let mut b = Blend::new(k_count);
        for (i, &wi) in w1[..m1].iter().enumerate() {
            for (j, &wj) in w2[..m2].iter().enumerate() {
                for (p, &wp) in wa[..ma].iter().enumerate() {
                    let wijp = wi * wj * wp;
                    for (q, &wq) in wb[..mb].iter().enumerate() {
                        let row = self.indirect_row(f1 + i, f2 + j, fa + p, fb + q);
                        b.add(wijp * wq, &row[..k_count]);
                    }
                }
            }
        }
        Ok(b.finish())
    }

    fn scaled(
        d_mm: f64,
        sigma_s_prime1_per_mm: f64,
        sigma_a1_per_mm: f64,
        sigma_s_prime2_per_mm: f64,
        sigma_a2_per_mm: f64,
    ) -> Result<Scaled, TransportError> {
        let v = [
            ("thickness_mm", d_mm),
            ("sigma_s_prime1_per_mm", sigma_s_prime1_per_mm),
            ("sigma_s_prime2_per_mm", sigma_s_prime2_per_mm),
        ];
        for (field, x) in v {
            if !(x.is_finite() && x > 0.0) {
                return Err(TransportError::Settings {
                    field,
                    value: x.to_string(),
                    why: "must be finite and > 0".into(),
                });
            }
        }
        Ok(Scaled {
            tau1: sigma_s_prime1_per_mm * d_mm,
            tau2: sigma_s_prime2_per_mm * d_mm,
            b1: sigma_a1_per_mm / sigma_s_prime1_per_mm,
            b2: sigma_a2_per_mm / sigma_s_prime2_per_mm,
        })
    }

    /// The kernel of the medium (d, σ's1, σa1 over σ's2, σa2), all in mm and 1/mm.
    pub fn kernel(
        &self,
        d_mm: f64,
        sigma_s_prime1_per_mm: f64,
        sigma_a1_per_mm: f64,
        sigma_s_prime2_per_mm: f64,
        sigma_a2_per_mm: f64,
    ) -> Result<TransportKernel, TransportError> {
        let m = Self::scaled(
            d_mm,
            sigma_s_prime1_per_mm,
            sigma_a1_per_mm,
            sigma_s_prime2_per_mm,
            sigma_a2_per_mm,
        )?;
        let nk = self.settings.k.len();
        Ok(TransportKernel {
            d_mm,
            medium_per_mm: [
                sigma_s_prime1_per_mm,
                sigma_a1_per_mm,
                sigma_s_prime2_per_mm,
                sigma_a2_per_mm,
            ],
            k: self.settings.k.clone(),
            direct: self.direct_rows(m.tau1, m.b1, d_mm, nk)?,
            indirect: self.indirect_rows(m, d_mm, nk)?,
        })
    }

    /// σa1 (1/mm) whose top-layer reflectance R1 = R̂1(0) is `r1`, at σ's1 and thickness d.
    pub fn sigma_a1_for(
        &self,
        d_mm: f64,
        sigma_s_prime1_per_mm: f64,
        r1: f64,
    ) -> Result<f64, TransportError> {
        let m = Self::scaled(d_mm, sigma_s_prime1_per_mm, 0.0, 1.0, 0.0)?;
        let b = &self.settings.b1;
        let f = |ln_b: f64| Ok(self.direct_rows(m.tau1, ln_b.exp(), d_mm, 1)?[0]);
        let ln_b = solve_decreasing("R1", r1, b[0].ln(), b[b.len() - 1].ln(), f)?;
        Ok(ln_b.exp() * sigma_s_prime1_per_mm)
    }

    /// σa2 (1/mm) whose indirect reflectance Î(0) is `indirect`, at the other three.
    pub fn sigma_a2_for(
        &self,
        d_mm: f64,
        sigma_s_prime1_per_mm: f64,
        sigma_a1_per_mm: f64,
        sigma_s_prime2_per_mm: f64,
        indirect: f64,
    ) -> Result<f64, TransportError> {
        let base = Self::scaled(
            d_mm,
            sigma_s_prime1_per_mm,
            sigma_a1_per_mm,
            sigma_s_prime2_per_mm,
            0.0,
        )?;
        let b = &self.settings.b2;
        let f = |ln_b: f64| {
            let m = Scaled {
                b2: ln_b.exp(),
                ..base
            };
            Ok(self.indirect_rows(m, d_mm, 1)?[0])
        };
        let ln_b = solve_decreasing("R_indirect", indirect, b[0].ln(), b[b.len() - 1].ln(), f)?;
        Ok(ln_b.exp() * sigma_s_prime2_per_mm)
    }
}

/// The root of f(u) = target for f decreasing on [lo, hi]: bisection safeguarded secant
/// (Illinois), to 1e-13 in u.
fn solve_decreasing(
    name: &'static str,
    target: f64,
    lo: f64,
    hi: f64,
    f: impl Fn(f64) -> Result<f64, TransportError>,
) -> Result<f64, TransportError> {
    let (flo, fhi) = (f(lo)? - target, f(hi)? - target);
    if !(flo >= 0.0 && fhi <= 0.0) {
        return Err(TransportError::Unattainable {
            name,
            value: target,
            lo: fhi + target,
            hi: flo + target,
        });
    }
    let (mut a, mut fa, mut b, mut fb) = (lo, flo, hi, fhi);
    let mut side = 0i8;
    for _ in 0..200 {
        if (b - a).abs() <= 1e-13 * (1.0 + a.abs()) {
            break;
        }
        let mut c = if fa != fb {
            (a * fb - b * fa) / (fb - fa)
        } else {
            0.5 * (a + b)
        };
        if !(c > a.min(b) && c < a.max(b)) {
            c = 0.5 * (a + b);
        }
        let fc = f(c)? - target;
        if fc == 0.0 {
            return Ok(c);
        }
        if (fc > 0.0) == (fa > 0.0) {
            a = c;
            fa = fc;
            if side == -1 {
                fb *= 0.5;
            }
            side = -1;
        } else {
            b = c;
            fb = fc;
            if side == 1 {
                fa *= 0.5;
            }
            side = 1;
        }
    }
    Ok(if fa.abs() < fb.abs() { a } else { b })
}

impl TransportKernel {
    /// The thickness the kernel is scaled to (mm).
    pub fn thickness_mm(&self) -> f64 {
        self.d_mm
    }

    /// R1 = R̂1(0): the light that never entered the bottom layer.
    pub fn direct_reflectance(&self) -> f64 {
        self.direct[0]
    }

    /// Î(0): the light that did.
    pub fn indirect_reflectance(&self) -> f64 {
        self.indirect[0]
    }

    /// R̂1(k), k in 1/mm.
    pub fn direct_hankel(&self, k_per_mm: f64) -> f64 {
        interp_k(&self.k, &self.direct, k_per_mm.abs() * self.d_mm)
    }

    /// Î(k), k in 1/mm.
    pub fn indirect_hankel(&self, k_per_mm: f64) -> f64 {
        interp_k(&self.k, &self.indirect, k_per_mm.abs() * self.d_mm)
    }

    /// R̂(k) = R̂1(k) + Î(k).
    pub fn hankel(&self, k_per_mm: f64) -> f64 {
        self.direct_hankel(k_per_mm) + self.indirect_hankel(k_per_mm)
    }

    /// The largest k (1/mm) the table resolves; beyond it R̂ is continued as 1/k.
    pub fn k_max_per_mm(&self) -> f64 {
        self.k[self.k.len() - 1] / self.d_mm
    }

    /// (σ's1, σa1, σ's2, σa2) of the medium, 1/mm.
    pub fn medium_per_mm(&self) -> [f64; 4] {
        self.medium_per_mm
    }

    /// The slowest diffusive decay of the medium's profile, min over the layers of
    /// σtr = √(3σa(σa + σ's)) (1/mm): what the line grid's period must resolve.
    pub fn decay_per_mm(&self) -> f64 {
        let [s1, a1, s2, a2] = self.medium_per_mm;
        let tr = |a: f64, s: f64| (3.0 * a * (a + s)).sqrt();
        tr(a1, s1).min(tr(a2, s2)).max(1e-4)
    }

    /// The uniform k grid for line profiles at |x| ≤ `x_max_mm` seen through an LSF of
    /// half-support `lsf_half_support_mm` (0: none) and, where the samples are averages over
    /// bins of `bin_mm`, that box. R̂ falls only as 1/k (single scattering), so k reaches the
    /// table's end unless the box (80/bin: the sum is then within ~3e-5 of its limit) or the
    /// LSF (25/half-support, where a windowed LSF's transform has died out) cut it earlier.
    pub fn line_grid(
        &self,
        x_max_mm: f64,
        lsf_half_support_mm: f64,
        bin_mm: Option<f64>,
    ) -> LineGrid {
        let mut k_max = self.k_max_per_mm();
        if let Some(b) = bin_mm.filter(|b| *b > 0.0) {
            k_max = k_max.min(80.0 / b);
        }
        if lsf_half_support_mm > 0.0 {
            k_max = k_max.min(25.0 / lsf_half_support_mm);
        }
        LineGrid::new(
            k_max,
            self.decay_per_mm(),
            x_max_mm.abs() + lsf_half_support_mm.abs(),
        )
    }

    /// The line profile (1/mm) at `positions_mm` through `lsf` (none: the profile itself), as
    /// averages over bins of `bin_mm` centred on the positions where given.
    pub fn line_profile(
        &self,
        positions_mm: &[f64],
        lsf: Option<&LineSpread>,
        bin_mm: Option<f64>,
    ) -> Vec<f64> {
        let x_max = positions_mm.iter().fold(0.0f64, |a, x| a.max(x.abs()));
        let half = lsf.map_or(0.0, |l| l.half_support_mm());
        let grid = self.line_grid(x_max, half, bin_mm);
        let line = ConvolvedLine::new(positions_mm, lsf, grid);
        let mut out = vec![0.0; positions_mm.len()];
        self.line_with(&line, bin_mm, &mut out);
        out
    }

    /// [`Self::line_profile`] on a prepared evaluator.
    pub fn line_with(&self, line: &ConvolvedLine, bin_mm: Option<f64>, out: &mut [f64]) {
        let half_bin = 0.5 * bin_mm.unwrap_or(0.0);
        line.evaluate(|k| self.hankel(k) * sinc(k * half_bin), out);
    }
}

/// R̂ at scaled k from its values on `nodes` (0, then log-spaced): quadratic in k below the first
/// log node, four-point Lagrange in ln k (on ln R̂ where positive) between, ∝ 1/k beyond.
fn interp_k(nodes: &[f64], v: &[f64], k: f64) -> f64 {
    let n = nodes.len();
    if k <= nodes[1] {
        let t = k / nodes[1];
        return v[0] + (v[1] - v[0]) * t * t;
    }
    if k >= nodes[n - 1] {
        return v[n - 1] * nodes[n - 1] / k;
    }
    let Some((first, w, m)) = stencil(&nodes[1..], k) else {
        return 0.0;
    };
    let vals = &v[1 + first..1 + first + m];
    if vals.iter().all(|&x| x > 0.0) {
        let s: f64 = vals.iter().zip(&w).map(|(&x, &wi)| wi * x.ln()).sum();
        s.exp()
    } else {
        let s: f64 = vals.iter().zip(&w).map(|(&x, &wi)| wi * x).sum();
        s.max(0.0)
    }
}
