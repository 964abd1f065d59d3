//! The line profile of a radial kernel convolved with a line spread function, at many sample
//! positions for the cost of one set of kernel evaluations (`docs/models.md`, "The convolved
//! line profile").
//!
//! (h ∗ L)(x) = (1/2π)∫_ℝ K̂(k)Ĥ(k)e^{ikx}dk = (1/π)∫₀^∞ K̂(k)·Re[Ĥ(k)e^{ikx}]dk, with K̂ the
//! kernel's Hankel transform (even in k) and Ĥ(k) = ∫h(x)e^{−ikx}dx (Ĥ(−k) = conj Ĥ(k)); without
//! an LSF Ĥ ≡ 1 and this is the plain line profile.
//!
//! Quadrature: the trapezoidal rule on the uniform grid k_j = jΔk, j = 0…N (weight Δk/2π at
//! k = 0, Δk/π elsewhere). By Poisson's summation formula it returns exactly
//! Σ_n (h∗L)(x + n·X), X = 2π/Δk, truncated at k_N: the error is the *aliased* profile
//! Σ_{n≠0}(h∗L)(x + nX) plus the truncation (1/π)∫_{k_N}^∞|K̂||Ĥ|dk. [`LineGrid::for_model`]
//! chooses X = 2(x_max + w) + 18/μ (x_max the largest |x| asked for, w the LSF's half-support,
//! μ = min(σtr1, σtr2) the slowest exponential decay of the two-layer profile), so the first
//! alias is below e^{−18} ≈ 1.5e-8 of the profile at x_max, and k_N = 34/z_s (z_s the top slab's
//! source depth, the shortest decay length of K̂ ~ e^{−z_s k}), where K̂ has fallen below
//! e^{−34} ≈ 2e-15 of K̂(0). Rounding adds about 1e-15 of the peak (the sum is oscillatory).
//! The grid is capped at [`MAX_NODES`] nodes (then Δk grows and the alias bound loosens; the
//! grid reports its own bound, [`LineGrid::alias_bound`]).
//!
//! The evaluator stores the weights w_j·Re[Ĥ(k_j)e^{ik_jx_i}] for every sample x_i, so one
//! evaluation is N kernel evaluations and an N × (samples) product, independent of the LSF.
//!
//! Long profiles: the table is samples × N values (N up to [`MAX_NODES`]: 256 KiB a sample), so
//! past [`MAX_TABLE_ENTRIES`] the evaluator instead sums the same series Re Σ_j c_j e^{ijΔk·x},
//! c_j = w_j·Ĥ(k_j)·K̂(k_j), at the M ≥ 8N points x_m = m·X/M of one period by an inverse FFT
//! and interpolates each sample from the six nearest points (Lagrange). A component at k is
//! interpolated with a relative error ≈ 0.005·(k·X/M)⁶; K̂ weighs it by e^{−z_s k}, and with
//! X/M ≤ 2π/(8k_N) = 0.023·z_s the worst product, at k = 6/z_s, is ≈ 1e-10 of the peak (tested
//! against the table: [`LineMethod`]). Memory is M complex values plus 56 bytes a sample; an
//! evaluation is one FFT of M points plus six products a sample.
//!
//! The LSF: [`LineSpread`] holds its samples as what a measured LSF's samples are, *bin means*:
//! sample j stands for the cell of width c_j around it (half-way to each neighbour; at the ends
//! the spacing to the one neighbour), and the LSF is the comb Σ_j w_j·δ(x − x_j), w_j ∝ h_j·c_j.
//! A profile measured with the same bins (`fit::measure`: the LSF is the white target's profile)
//! is sampled the same way: its sample at x is the bin mean (L ∗ h_pix ∗ box_c)(x), h_pix the
//! per-pixel LSF, and h_j = (h_pix ∗ box_c)(x_j), so Σ_j w_j·L(x − x_j) is that bin mean up to
//! the rectangle rule's error — which for a smooth integrand is the aliased spectrum at 2π/c,
//! where box_c's sinc vanishes. The piecewise-linear interpolant of the samples, the previous
//! representation, is that comb convolved with a triangle of variance c²/6: a blur of the model
//! that neither the profile nor the pattern gets (on the simulated rig, c = 0.09 mm against an
//! LSF of σ ≈ 0.1 mm, it added 14 % to the LSF's variance). Negative values are clipped to 0, the
//! window runs from the peak out to the first sample on each side at or below `tail_fraction` ×
//! peak (or to the last sample: a measured LSF ends where its bins sink into the noise floor, and
//! the sample there still carries its light), the weights are normalised to sum 1 and the comb is
//! shifted so that its centroid is at 0. Its transform Σ_j w_j e^{−ikx_j} is exact; it does not
//! decay in k, so the integrand's decay is K̂(k)'s alone, which the grid's k_N already covers.

use super::error::{check_above, InputError, ModelError};
use super::{Slab, TwoLayer};
use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};
use std::f64::consts::PI;
use std::sync::Arc;

/// Largest grid the evaluator builds.
pub const MAX_NODES: usize = 1 << 15;

/// An area-normalised line spread function: a comb of bin means (see the module notes).
#[derive(Debug, Clone, PartialEq)]
pub struct LineSpread {
    x_mm: Vec<f64>,
    /// The comb's weights, summing to 1.
    weights: Vec<f64>,
    /// Mean cell width of the windowed samples (mm): the bins' width, divided out of the pattern's
    /// blur by [`LineSpread::blur_transform`].
    bin_mm: f64,
    /// Fraction of the clipped samples' light outside the window.
    discarded_fraction: f64,
}

pub(crate) fn sinc(u: f64) -> f64 {
    if u.abs() < 1e-4 {
        1.0 - u * u / 6.0
    } else {
        u.sin() / u
    }
}

/// Each sample's cell: half-way to each neighbour; at an end, the spacing to its one neighbour
/// (the bin it is the mean of is as wide as the others).
fn cells(x: &[f64]) -> Vec<f64> {
    let n = x.len();
    (0..n)
        .map(|i| match (i, n) {
            (0, _) => x[1] - x[0],
            (i, n) if i == n - 1 => x[n - 1] - x[n - 2],
            (i, _) => 0.5 * (x[i + 1] - x[i - 1]),
        })
        .collect()
}

impl LineSpread {
    /// Default `tail_fraction` of [`LineSpread::from_samples`].
    pub const DEFAULT_TAIL_FRACTION: f64 = 1e-3;

    /// From samples (`x_mm` strictly increasing, at least 3, all finite): clipped, windowed at
    /// `tail_fraction` (in [0, 1)) of the peak, normalised, centred (module notes).
    pub fn from_samples(
        x_mm: &[f64],
        values: &[f64],
        tail_fraction: f64,
    ) -> Result<Self, ModelError> {
        if x_mm.len() != values.len() {
            return Err(InputError::OutOfRange {
                name: "lsf.values.len",
                value: values.len() as f64,
                bound_kind: "equal to the positions' count",
                bound: x_mm.len() as f64,
            }
            .into());
        }
        if x_mm.len() < 3 {
            return Err(InputError::OutOfRange {
                name: "lsf.samples",
                value: x_mm.len() as f64,
                bound_kind: "at least",
                bound: 3.0,
            }
            .into());
        }
        if !(0.0..1.0).contains(&tail_fraction) {
            return Err(InputError::OutOfRange {
                name: "lsf.tail_fraction",
                value: tail_fraction,
                bound_kind: "in [0, 1), less than",
                bound: 1.0,
            }
            .into());
        }
        for (i, (&x, &v)) in x_mm.iter().zip(values).enumerate() {
            if !x.is_finite() {
                return Err(InputError::NotFinite {
                    name: "lsf.x_mm",
                    value: x,
                }
                .into());
            }
            if !v.is_finite() {
                return Err(InputError::NotFinite {
                    name: "lsf.value",
                    value: v,
                }
                .into());
            }
            if i > 0 && x <= x_mm[i - 1] {
                return Err(InputError::OutOfRange {
                    name: "lsf.x_mm",
                    value: x,
                    bound_kind: "greater than the previous position",
                    bound: x_mm[i - 1],
                }
                .into());
            }
        }
        let clipped: Vec<f64> = values.iter().map(|v| v.max(0.0)).collect();
        let (peak_i, peak) = clipped
            .iter()
            .copied()
            .enumerate()
            .fold((0, 0.0f64), |b, (i, v)| if v > b.1 { (i, v) } else { b });
        // Finite: every value was checked above.
        check_above("lsf.peak", peak, 0.0, false)?;
        let cut = tail_fraction * peak;
        let lo = (0..peak_i).rev().find(|&i| clipped[i] <= cut).unwrap_or(0);
        let hi = (peak_i + 1..clipped.len())
            .find(|&i| clipped[i] <= cut)
            .unwrap_or(clipped.len() - 1);
        let cell = cells(x_mm);
        let mass: Vec<f64> = clipped.iter().zip(&cell).map(|(v, c)| v * c).collect();
        let total: f64 = mass.iter().sum();
        let x: Vec<f64> = x_mm[lo..=hi].to_vec();
        let w: Vec<f64> = mass[lo..=hi].to_vec();
        let area: f64 = w.iter().sum();
        if area.is_nan() || area <= 0.0 {
            return Err(InputError::OutOfRange {
                name: "lsf.area",
                value: area,
                bound_kind: "greater than",
                bound: 0.0,
            }
            .into());
        }
        let centroid = x.iter().zip(&w).map(|(x, w)| x * w).sum::<f64>() / area;
        let bin_mm = if hi > lo {
            (x_mm[hi] - x_mm[lo]) / (hi - lo) as f64
        } else {
            cell[lo]
        };
        Ok(Self {
            x_mm: x.iter().map(|v| v - centroid).collect(),
            weights: w.iter().map(|v| v / area).collect(),
            bin_mm,
            discarded_fraction: ((total - area) / total).max(0.0),
        })
    }

    /// The windowed, centred samples and their comb weights (x_mm, weight; the weights sum
    /// to 1).
    pub fn samples(&self) -> (&[f64], &[f64]) {
        (&self.x_mm, &self.weights)
    }

    /// The samples' bin width (mm): their mean spacing in the window.
    pub fn bin_mm(&self) -> f64 {
        self.bin_mm
    }

    /// Fraction of the clipped LSF's light the window dropped (the samples beyond the first at
    /// or below the tail fraction).
    pub fn discarded_fraction(&self) -> f64 {
        self.discarded_fraction
    }

    /// The largest |x| of the support after centring (mm).
    pub fn half_support_mm(&self) -> f64 {
        let a = self.x_mm.first().copied().unwrap_or(0.0).abs();
        let b = self.x_mm.last().copied().unwrap_or(0.0).abs();
        a.max(b)
    }

    /// Ĥ(k) = Σ_j w_j e^{−ikx_j} of the comb: (real, imaginary); Ĥ(0) = 1.
    pub fn transform(&self, k_per_mm: f64) -> (f64, f64) {
        let mut re = 0.0;
        let mut im = 0.0;
        for (&x, &w) in self.x_mm.iter().zip(&self.weights) {
            let (s, c) = (k_per_mm * x).sin_cos();
            re += w * c;
            im -= w * s;
        }
        (re, im)
    }

    /// [`LineSpread::transform`] at the nodes k_j = j·Δk of a uniform grid (`k_per_mm[j]` must
    /// be `j as f64 * Δk`): the same sums, with each tooth's e^{−ik_j x} stepped by rotation from
    /// an exact value every [`ROTATION_RESEED`] nodes instead of computed at every node (the
    /// evaluator's rebuilds spent most of their time in them). Agrees with the per-node
    /// transform to ~1e-13 of Ĥ(0) (tested).
    pub fn transform_on(&self, k_per_mm: &[f64]) -> Vec<(f64, f64)> {
        let n = k_per_mm.len();
        let mut re = vec![0.0; n];
        let mut im = vec![0.0; n];
        let dk = if n > 1 { k_per_mm[1] } else { 0.0 };
        for (&x, &w) in self.x_mm.iter().zip(&self.weights) {
            if w == 0.0 {
                continue;
            }
            let mut phase = Rotation::new(dk * x);
            for (j, &k) in k_per_mm.iter().enumerate() {
                let (sn, c) = phase.at(j, k * x);
                re[j] += w * c;
                im[j] -= w * sn;
            }
        }
        re.into_iter().zip(im).collect()
    }
}

/// Nodes between exact sines and cosines when they are stepped by rotation: the rotation's
/// rounding grows by about 2 ulp a step, so it adds ~1e-14 to the exact values.
pub const ROTATION_RESEED: usize = 16;

/// (sin jθ, cos jθ) for j = 0, 1, 2, … in turn: exact (`sin_cos` of the caller's own argument)
/// every [`ROTATION_RESEED`] steps, one complex multiplication by e^{iθ} in between.
struct Rotation {
    step: (f64, f64),
    now: (f64, f64),
}

impl Rotation {
    fn new(theta: f64) -> Self {
        Self {
            step: theta.sin_cos(),
            now: (0.0, 1.0),
        }
    }

    /// The values at node `j` (called for j = 0, 1, 2, … in order); `exact_arg` = jθ as the
    /// caller would compute it.
    #[inline]
    fn at(&mut self, j: usize, exact_arg: f64) -> (f64, f64) {
        if j.is_multiple_of(ROTATION_RESEED) {
            self.now = exact_arg.sin_cos();
        } else {
            let (s, c) = self.now;
            let (ss, cs) = self.step;
            self.now = (s * cs + c * ss, c * cs - s * ss);
        }
        self.now
    }
}

impl LineSpread {
    /// The 2-D blur this LSF implies for a pattern shown by the same projector and seen by the
    /// same camera (for [`crate::model::SeparationResponse::sampled`]): |Ĥ(k)| (an isotropic
    /// PSF's transform equals its LSF's; the modulus, as a pattern's phase does not matter to
    /// max/min) with what the LSF has and the pattern does not divided out: the projected line's
    /// own width `line_width_mm`, sinc(k·w/2), and the bins its samples are means of,
    /// sinc(k·c/2) with c = [`LineSpread::bin_mm`] (the pattern's images are per camera pixel,
    /// not binned by distance from a line). The divisor is capped at ½ (k beyond ≈ 3.8/(w + c)),
    /// and the result clamped to [0, 1]: there the optics have already taken the pattern's
    /// harmonics down to well under a percent of D for millimetre periods.
    pub fn blur_transform(&self, k_per_mm: f64, line_width_mm: f64) -> f64 {
        let (re, im) = self.transform(k_per_mm);
        let line = sinc(0.5 * k_per_mm * line_width_mm.max(0.0));
        let bin = sinc(0.5 * k_per_mm * self.bin_mm);
        (re.hypot(im) / (line * bin).max(0.5)).clamp(0.0, 1.0)
    }
}

/// A uniform k grid: step Δk and last node k_N (1/mm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineGrid {
    /// Δk (1/mm).
    pub step_per_mm: f64,
    /// k_N (1/mm).
    pub k_max_per_mm: f64,
    /// The slowest decay rate μ the grid was chosen for (1/mm).
    pub decay_per_mm: f64,
    /// x_max + LSF half-support it was chosen for (mm).
    pub reach_mm: f64,
}

impl LineGrid {
    /// The grid the module notes prescribe for `model` at |x| ≤ `x_max_mm`, with an LSF of
    /// half-support `lsf_half_support_mm` (0 without one).
    pub fn for_model(model: &TwoLayer, x_max_mm: f64, lsf_half_support_mm: f64) -> Self {
        let mu = model
            .top()
            .sigma_tr_per_mm()
            .min(model.bottom().sigma_tr_per_mm())
            .max(1e-4);
        let z = model.top().source_depth_mm().max(1e-6);
        Self::new(34.0 / z, mu, x_max_mm.abs() + lsf_half_support_mm.abs())
    }

    /// The grid for a lone slab's line reflectance at |x| ≤ `x_max_mm` (no LSF): the seed's
    /// step 2. A slab with an index-matched bottom decays at least as fast as its σtr (the
    /// images add a √(σtr² + (π/L)²) mode), so σtr bounds the alias as μ does for two layers.
    pub fn for_slab(slab: &Slab, x_max_mm: f64) -> Self {
        let mu = slab.sigma_tr_per_mm().max(1e-4);
        let z = slab.source_depth_mm().max(1e-6);
        Self::new(34.0 / z, mu, x_max_mm.abs())
    }

    /// A grid reaching `k_max_per_mm` whose first alias is e^{−18} below a profile decaying at
    /// `decay_per_mm` at `reach_mm` (capped at [`MAX_NODES`]).
    pub fn new(k_max_per_mm: f64, decay_per_mm: f64, reach_mm: f64) -> Self {
        let period = 2.0 * reach_mm + 18.0 / decay_per_mm;
        let mut step = 2.0 * PI / period;
        if k_max_per_mm / step > MAX_NODES as f64 {
            step = k_max_per_mm / MAX_NODES as f64;
        }
        Self {
            step_per_mm: step,
            k_max_per_mm,
            decay_per_mm,
            reach_mm,
        }
    }

    /// Number of nodes, k_0 … k_N.
    pub fn nodes(&self) -> usize {
        (self.k_max_per_mm / self.step_per_mm).ceil() as usize + 1
    }

    /// e^{−μ(X − 2·reach)}: the first alias relative to the profile at the reach.
    pub fn alias_bound(&self) -> f64 {
        let period = 2.0 * PI / self.step_per_mm;
        (-self.decay_per_mm * (period - 2.0 * self.reach_mm)).exp()
    }

    /// Whether this grid is at least as fine and reaches at least as far as `need`.
    pub fn covers(&self, need: &LineGrid) -> bool {
        self.step_per_mm <= need.step_per_mm * (1.0 + 1e-12)
            && self.k_max_per_mm >= need.k_max_per_mm * (1.0 - 1e-12)
    }

    /// This grid widened to cover `need` too, with a margin (Δk × 0.87, k_N × 1.15) so that a
    /// drifting fit does not rebuild at every step.
    pub fn grown_to(&self, need: &LineGrid) -> LineGrid {
        let k = self.k_max_per_mm.max(need.k_max_per_mm * 1.15);
        let step = self.step_per_mm.min(need.step_per_mm * 0.87);
        let mut g = LineGrid {
            step_per_mm: step,
            k_max_per_mm: k,
            decay_per_mm: self.decay_per_mm.min(need.decay_per_mm),
            reach_mm: self.reach_mm.max(need.reach_mm),
        };
        if g.k_max_per_mm / g.step_per_mm > MAX_NODES as f64 {
            g.step_per_mm = g.k_max_per_mm / MAX_NODES as f64;
        }
        g
    }
}

/// A [`ConvolvedLine`] kept across the trial models of a fit: rebuilt (with a margin) only
/// when a model needs a finer or longer grid, when the grid is over twice the size the model
/// needs (a far trial point grew it), or for new positions. The LSF is not compared: one
/// cache serves one LSF (or none) for its whole life.
#[derive(Debug, Clone, Default)]
pub struct LineCache {
    line: Option<ConvolvedLine>,
}

impl LineCache {
    /// An empty cache.
    pub fn new() -> Self {
        Self::default()
    }

    /// The evaluator for `positions_mm` with `lsf` on a grid covering `need`.
    pub fn line_for(
        &mut self,
        positions_mm: &[f64],
        lsf: Option<&LineSpread>,
        need: LineGrid,
    ) -> &ConvolvedLine {
        let keep = self.line.as_ref().is_some_and(|c| {
            c.positions_mm() == positions_mm
                && c.grid().covers(&need)
                && c.grid().nodes() <= 2 * need.nodes()
        });
        if !keep {
            self.line = None;
        }
        self.line
            .get_or_insert_with(|| ConvolvedLine::new(positions_mm, lsf, need.grown_to(&need)))
    }

    /// Nodes of the grid in use (0 before the first evaluation).
    pub fn k_nodes(&self) -> usize {
        self.line.as_ref().map_or(0, |c| c.k_nodes().len())
    }
}

/// Largest weight table (samples × nodes) [`ConvolvedLine::new`] stores (32 MiB of f64);
/// beyond it the evaluator sums on a uniform x grid by FFT and interpolates.
pub const MAX_TABLE_ENTRIES: usize = 1 << 22;

/// The spectral evaluator's x grid has at least this many points per k node (module notes,
/// "Long profiles").
pub const SPECTRAL_OVERSAMPLING: usize = 8;

/// How [`ConvolvedLine`] turns the kernel's values into the profile.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineMethod {
    /// A stored weight per sample and node: exact to rounding, memory samples × nodes.
    Table,
    /// The series summed on a uniform x grid by FFT, then six-point Lagrange interpolation at
    /// each sample: memory linear in samples + nodes, interpolation error ~1e-10 of the peak.
    Spectral,
}

/// (h ∗ L)(x_i) of any kernel at fixed sample positions on a fixed grid.
#[derive(Debug, Clone)]
pub struct ConvolvedLine {
    grid: LineGrid,
    k: Vec<f64>,
    positions_mm: Vec<f64>,
    sum: LineSum,
}

#[derive(Clone)]
enum LineSum {
    /// Row-major (sample, node).
    Table(Vec<f64>),
    Spectral(Spectral),
}

impl std::fmt::Debug for LineSum {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LineSum::Table(w) => write!(f, "Table({} weights)", w.len()),
            LineSum::Spectral(s) => write!(f, "Spectral(x grid of {})", s.size),
        }
    }
}

/// The profile as the Fourier series Re Σ_j c_j·e^{ijΔk·x}, c_j = w_j·Ĥ(k_j)·K̂(k_j), on the
/// grid x_m = m·X/M (X = 2π/Δk, M a power of two ≥ [`SPECTRAL_OVERSAMPLING`] × nodes): one
/// inverse FFT of the zero-padded c_j gives every x_m.
#[derive(Clone)]
struct Spectral {
    /// w_j·Ĥ(k_j).
    node_weights: Vec<Complex<f64>>,
    size: usize,
    fft: Arc<dyn Fft<f64>>,
    /// Per sample: the grid index of its stencil's first point and the six Lagrange weights.
    stencils: Vec<(usize, [f64; 6])>,
}

/// Six-point Lagrange weights at offsets −2…3 for a point `t` ∈ [0, 1) past offset 0.
fn lagrange6(t: f64) -> [f64; 6] {
    let mut w = [0.0; 6];
    for (a, wa) in w.iter_mut().enumerate() {
        let oa = a as f64 - 2.0;
        let mut v = 1.0;
        for b in 0..6 {
            if b != a {
                let ob = b as f64 - 2.0;
                v *= (t - ob) / (oa - ob);
            }
        }
        *wa = v;
    }
    w
}

impl ConvolvedLine {
    /// Precomputes the evaluator for `positions_mm` (signed: an asymmetric LSF makes the
    /// convolved profile asymmetric) on `grid`, with `lsf` or none (Ĥ ≡ 1): a weight table
    /// while it stays within [`MAX_TABLE_ENTRIES`], the spectral sum beyond.
    pub fn new(positions_mm: &[f64], lsf: Option<&LineSpread>, grid: LineGrid) -> Self {
        let method = if positions_mm.len().saturating_mul(grid.nodes()) <= MAX_TABLE_ENTRIES {
            LineMethod::Table
        } else {
            LineMethod::Spectral
        };
        Self::with_method(positions_mm, lsf, grid, method)
    }

    /// [`ConvolvedLine::new`] with the summation chosen by the caller.
    pub fn with_method(
        positions_mm: &[f64],
        lsf: Option<&LineSpread>,
        grid: LineGrid,
        method: LineMethod,
    ) -> Self {
        let n = grid.nodes();
        let dk = grid.step_per_mm;
        let k: Vec<f64> = (0..n).map(|j| j as f64 * dk).collect();
        let h: Vec<(f64, f64)> = match lsf {
            Some(l) => l.transform_on(&k),
            None => vec![(1.0, 0.0); n],
        };
        let node_weight = |j: usize| if j == 0 { dk / (2.0 * PI) } else { dk / PI };
        let sum = match method {
            LineMethod::Table => {
                let mut weights = Vec::with_capacity(n * positions_mm.len());
                for &x in positions_mm {
                    // e^{ik_jx} by rotation from the last exact node (see `Rotation`).
                    let mut rot = Rotation::new(dk * x);
                    for (j, (&kj, &(hr, hi))) in k.iter().zip(&h).enumerate() {
                        let (s, c) = rot.at(j, kj * x);
                        weights.push(node_weight(j) * (hr * c - hi * s));
                    }
                }
                LineSum::Table(weights)
            }
            LineMethod::Spectral => {
                let size = (SPECTRAL_OVERSAMPLING * n).next_power_of_two();
                // The series' period X = 2π/Δk over M points.
                let spacing_mm = 2.0 * PI / dk / size as f64;
                let stencils = positions_mm
                    .iter()
                    .map(|&x| {
                        let t = x / spacing_mm;
                        let base = t.floor();
                        let first = (base as i64 - 2).rem_euclid(size as i64) as usize;
                        (first, lagrange6(t - base))
                    })
                    .collect();
                LineSum::Spectral(Spectral {
                    node_weights: h
                        .iter()
                        .enumerate()
                        .map(|(j, &(hr, hi))| Complex::new(hr, hi) * node_weight(j))
                        .collect(),
                    size,
                    fft: FftPlanner::new().plan_fft_inverse(size),
                    stencils,
                })
            }
        };
        Self {
            grid,
            k,
            positions_mm: positions_mm.to_vec(),
            sum,
        }
    }

    /// The summation in use.
    pub fn method(&self) -> LineMethod {
        match self.sum {
            LineSum::Table(_) => LineMethod::Table,
            LineSum::Spectral(_) => LineMethod::Spectral,
        }
    }

    /// The grid.
    pub fn grid(&self) -> &LineGrid {
        &self.grid
    }

    /// The k nodes (1/mm).
    pub fn k_nodes(&self) -> &[f64] {
        &self.k
    }

    /// The sample positions (mm).
    pub fn positions_mm(&self) -> &[f64] {
        &self.positions_mm
    }

    /// The profile at every position from the kernel's values on [`Self::k_nodes`].
    pub fn apply(&self, kernel_hat_values: &[f64], out: &mut [f64]) {
        let n = self.k.len();
        match &self.sum {
            LineSum::Table(weights) => {
                for (i, o) in out.iter_mut().enumerate().take(self.positions_mm.len()) {
                    let row = &weights[i * n..(i + 1) * n];
                    *o = row.iter().zip(kernel_hat_values).map(|(w, f)| w * f).sum();
                }
            }
            LineSum::Spectral(s) => {
                let mut buf = vec![Complex::new(0.0, 0.0); s.size];
                for ((b, w), &f) in buf.iter_mut().zip(&s.node_weights).zip(kernel_hat_values) {
                    *b = w * f;
                }
                s.fft.process(&mut buf);
                for (o, &(first, w)) in out.iter_mut().zip(&s.stencils) {
                    let mut v = 0.0;
                    for (a, wa) in w.iter().enumerate() {
                        let m = first + a;
                        let m = if m >= s.size { m - s.size } else { m };
                        v += wa * buf[m].re;
                    }
                    *o = v;
                }
            }
        }
    }

    /// The profile at every position for a kernel `kernel_hat`.
    pub fn evaluate(&self, kernel_hat: impl Fn(f64) -> f64, out: &mut [f64]) {
        let f: Vec<f64> = self.k.iter().map(|&k| kernel_hat(k)).collect();
        self.apply(&f, out);
    }

    /// The two-layer model's convolved line profile R̂12 at every position.
    pub fn two_layer(&self, model: &TwoLayer, out: &mut [f64]) {
        self.evaluate(|k| model.hankel(k), out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Boundary, Medium};

    /// The evaluator's weights as first written: every sine and cosine computed.
    fn reference_weights(
        positions_mm: &[f64],
        lsf: Option<&LineSpread>,
        grid: LineGrid,
    ) -> Vec<f64> {
        let n = grid.nodes();
        let k: Vec<f64> = (0..n).map(|j| j as f64 * grid.step_per_mm).collect();
        let h: Vec<(f64, f64)> = match lsf {
            Some(l) => k.iter().map(|&kj| l.transform(kj)).collect(),
            None => vec![(1.0, 0.0); n],
        };
        let dk = grid.step_per_mm;
        let mut weights = Vec::with_capacity(n * positions_mm.len());
        for &x in positions_mm {
            for (j, (&kj, &(hr, hi))) in k.iter().zip(&h).enumerate() {
                let w = if j == 0 { dk / (2.0 * PI) } else { dk / PI };
                let (s, c) = (kj * x).sin_cos();
                weights.push(w * (hr * c - hi * s));
            }
        }
        weights
    }

    /// The rotated sines and cosines (LSF transform and weights) agree with the per-node ones
    /// to ~1e-13 (the per-node phases' own rounding), and so do the profiles, on the fit's grids (with and without an LSF, wide and
    /// narrow, long grids near the node cap).
    #[test]
    fn rotated_weights_match_the_per_node_ones() {
        let (xl, vl) = box_gauss(0.1, 0.04, 0.01, 0.6);
        let lsf = LineSpread::from_samples(&xl, &vl, LineSpread::DEFAULT_TAIL_FRACTION).unwrap();
        let (xw, vw) = box_gauss(0.3, 0.15, 0.013, 1.5);
        let wide = LineSpread::from_samples(&xw, &vw, LineSpread::DEFAULT_TAIL_FRACTION).unwrap();
        let xs: Vec<f64> = (0..=64).map(|i| -8.0 + 0.25 * i as f64 + 0.01).collect();
        for (a2, s2) in [(0.03, 1.5), (0.005, 0.8)] {
            let m = skin(Boundary::Classical, a2, s2);
            for l in [None, Some(&lsf), Some(&wide)] {
                let g = LineGrid::for_model(&m, 8.0, l.map_or(0.0, |l| l.half_support_mm()));
                for grid in [
                    g,
                    g.grown_to(&g),
                    LineGrid {
                        step_per_mm: g.step_per_mm / 7.0,
                        ..g
                    },
                ] {
                    let ev = ConvolvedLine::new(&xs, l, grid);
                    let want = reference_weights(&xs, l, grid);
                    let scale = grid.step_per_mm / PI;
                    let LineSum::Table(weights) = &ev.sum else {
                        panic!("a 65-sample evaluator stores its table");
                    };
                    let worst = weights
                        .iter()
                        .zip(&want)
                        .fold(0.0f64, |a, (g, w)| a.max((g - w).abs()));
                    // The reference's own phases k_j·x carry the rounding of arguments up to
                    // ~10³ rad (~2e-13): the bound is that, not the rotation's.
                    assert!(worst < 2e-12 * scale, "{a2} {}: {worst:e}", grid.nodes());
                    if let Some(l) = l {
                        for (&k, &(r, i)) in ev.k_nodes().iter().zip(&l.transform_on(ev.k_nodes()))
                        {
                            let (wr, wi) = l.transform(k);
                            assert!((r - wr).abs() < 1e-12 && (i - wi).abs() < 1e-12, "k {k}");
                        }
                    }
                    let mut got = vec![0.0; xs.len()];
                    ev.two_layer(&m, &mut got);
                    let peak = got.iter().fold(0.0f64, |a, v| a.max(v.abs()));
                    let mut plain = vec![0.0; xs.len()];
                    let n = grid.nodes();
                    let f: Vec<f64> = ev.k_nodes().iter().map(|&k| m.hankel(k)).collect();
                    for (i, o) in plain.iter_mut().enumerate() {
                        *o = want[i * n..(i + 1) * n]
                            .iter()
                            .zip(&f)
                            .map(|(w, f)| w * f)
                            .sum();
                    }
                    for (g, w) in got.iter().zip(&plain) {
                        assert!((g - w).abs() < 1e-11 * peak, "{g} vs {w}");
                    }
                }
            }
        }
    }

    fn skin(b: Boundary, a2: f64, s2: f64) -> TwoLayer {
        let top = Medium::new(0.3, 4.0, 1.4).unwrap();
        let bottom = Medium::new(a2, s2, 1.4).unwrap();
        TwoLayer::index_matched(top, 0.5, bottom, b).unwrap()
    }

    /// Box of `width` ∗ Gaussian of `sigma` (unit area) at `x`.
    fn box_gauss_at(width: f64, sigma: f64, x: f64) -> f64 {
        // Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7): enough for a test LSF.
        let erf = |x: f64| {
            let t = 1.0 / (1.0 + 0.3275911 * x.abs());
            let p = t
                * (0.254829592
                    + t * (-0.284496736
                        + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))));
            (1.0 - p * (-x * x).exp()).copysign(x)
        };
        let s2 = sigma * std::f64::consts::SQRT_2;
        0.5 * (erf((x + 0.5 * width) / s2) - erf((x - 0.5 * width) / s2)) / width
    }

    /// [`box_gauss_at`] sampled at `dx` on ±`half`.
    fn box_gauss(width: f64, sigma: f64, dx: f64, half: f64) -> (Vec<f64>, Vec<f64>) {
        let n = (2.0 * half / dx).round() as usize;
        let x: Vec<f64> = (0..=n).map(|i| -half + i as f64 * dx).collect();
        let v = x.iter().map(|&x| box_gauss_at(width, sigma, x)).collect();
        (x, v)
    }

    #[test]
    fn plain_line_profile_matches_the_per_sample_transform() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for &(a2, s2) in &[(0.03, 1.5), (0.005, 0.8)] {
                let m = skin(b, a2, s2);
                let xs: Vec<f64> = (0..=64).map(|i| -8.0 + 0.25 * i as f64).collect();
                let grid = LineGrid::for_model(&m, 8.0, 0.0);
                assert!(grid.nodes() < MAX_NODES);
                let ev = ConvolvedLine::new(&xs, None, grid);
                let mut out = vec![0.0; xs.len()];
                ev.two_layer(&m, &mut out);
                for (x, got) in xs.iter().zip(&out) {
                    let want = m.line_profile(*x);
                    assert!(
                        ((got - want) / want).abs() < 1e-7,
                        "{b:?} {a2} x {x}: {got} vs {want}"
                    );
                }
            }
        }
    }

    /// The seed's step 2 evaluates the top slab alone on [`LineGrid::for_slab`]; it must agree
    /// with the per-sample transform it replaced, thin and thick slabs, near and far samples.
    #[test]
    fn slab_line_reflectance_on_its_grid_matches_the_per_sample_transform() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for &(albedo, st, d) in &[
                (0.93, 4.3, 0.5),
                (0.99, 1.2, 0.5),
                (0.5, 20.0, 0.5),
                (0.97, 8.0, 0.2),
                (0.9, 3.0, 2.0),
            ] {
                let m = Medium::from_albedo(albedo, st, 1.4).unwrap();
                let top = Slab::with_bottom_eta(m, d, b, 1.0, 1e-9).unwrap();
                let slab = top.diffusion();
                let xs: Vec<f64> = (0..=48).map(|i| -3.0 + 0.125 * i as f64).collect();
                let mut cache = LineCache::new();
                let ev = cache.line_for(&xs, None, LineGrid::for_slab(&top, 3.0));
                let mut out = vec![0.0; xs.len()];
                ev.evaluate(|k| slab.hankel_reflectance(k), &mut out);
                // Relative 1e-7 down to where both sums are rounding (1e-13 of the peak: a
                // strongly absorbing slab falls below that within 3 mm).
                let peak = slab.line_reflectance(0.0);
                for (x, got) in xs.iter().zip(&out) {
                    let want = slab.line_reflectance(*x);
                    assert!(
                        (got - want).abs() < 1e-7 * want.abs() + 1e-13 * peak,
                        "{b:?} α' {albedo} σ't {st} d {d} x {x}: {got} vs {want}"
                    );
                }
            }
        }
    }

    /// The spectral sum agrees with the table to ~1e-10 of the peak: two-layer models and
    /// slabs, with and without an LSF (an asymmetric one too), at samples on both sides out to
    /// the grid's reach, off the x grid's points.
    #[test]
    fn the_spectral_sum_matches_the_table() {
        let (xl, vl) = box_gauss(0.1, 0.04, 0.01, 0.6);
        let lsf = LineSpread::from_samples(&xl, &vl, LineSpread::DEFAULT_TAIL_FRACTION).unwrap();
        let skewed: Vec<f64> = xl
            .iter()
            .zip(&vl)
            .map(|(x, v)| v * (1.0 + 0.8 * x.tanh()))
            .collect();
        let skew =
            LineSpread::from_samples(&xl, &skewed, LineSpread::DEFAULT_TAIL_FRACTION).unwrap();
        let xs: Vec<f64> = (0..=200).map(|i| -8.0 + 0.08 * i as f64 + 0.0037).collect();
        let check =
            |ev_t: &ConvolvedLine, ev_s: &ConvolvedLine, f: &dyn Fn(f64) -> f64, what: &str| {
                assert_eq!(ev_t.method(), LineMethod::Table);
                assert_eq!(ev_s.method(), LineMethod::Spectral);
                let mut a = vec![0.0; xs.len()];
                let mut b = vec![0.0; xs.len()];
                ev_t.evaluate(f, &mut a);
                ev_s.evaluate(f, &mut b);
                let peak = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                let worst = a
                    .iter()
                    .zip(&b)
                    .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
                assert!(
                    worst < 1e-9 * peak,
                    "{what}: worst {worst:e} of peak {peak:e}"
                );
            };
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for (a2, s2) in [(0.03, 1.5), (0.005, 0.8), (0.3, 4.0)] {
                let m = skin(b, a2, s2);
                for l in [None, Some(&lsf), Some(&skew)] {
                    let g = LineGrid::for_model(&m, 8.0, l.map_or(0.0, |l| l.half_support_mm()));
                    let t = ConvolvedLine::with_method(&xs, l, g, LineMethod::Table);
                    let sp = ConvolvedLine::with_method(&xs, l, g, LineMethod::Spectral);
                    check(&t, &sp, &|k| m.hankel(k), &format!("{b:?} {a2} {s2}"));
                }
            }
            for (albedo, st, d) in [(0.93, 4.3, 0.5), (0.5, 20.0, 0.5), (0.97, 8.0, 0.05)] {
                let md = Medium::from_albedo(albedo, st, 1.4).unwrap();
                let slab = Slab::with_bottom_eta(md, d, b, 1.0, 1e-9).unwrap();
                let g = LineGrid::for_slab(&slab, 8.0);
                let t = ConvolvedLine::with_method(&xs, None, g, LineMethod::Table);
                let sp = ConvolvedLine::with_method(&xs, None, g, LineMethod::Spectral);
                check(
                    &t,
                    &sp,
                    &|k| slab.diffusion().hankel_reflectance(k),
                    &format!("slab {b:?} {albedo} {st} {d}"),
                );
            }
        }
    }

    /// Past the table's limit the evaluator is spectral, and its memory is linear in the
    /// samples: 10⁵ samples on a full grid.
    #[test]
    fn a_long_profile_takes_the_spectral_sum() {
        let m = skin(Boundary::Classical, 0.03, 1.5);
        let xs: Vec<f64> = (0..100_000).map(|i| -8.0 + 1.6e-4 * i as f64).collect();
        let g = LineGrid::for_model(&m, 8.0, 0.0);
        let ev = ConvolvedLine::new(&xs, None, g);
        assert_eq!(ev.method(), LineMethod::Spectral);
        let short = ConvolvedLine::new(&xs[..64], None, g);
        assert_eq!(short.method(), LineMethod::Table);
        let mut out = vec![0.0; xs.len()];
        ev.two_layer(&m, &mut out);
        for i in [0, 25_000, 50_000, 99_999] {
            let want = m.line_profile(xs[i]);
            assert!(
                ((out[i] - want) / want).abs() < 1e-6,
                "x {}: {} vs {want}",
                xs[i],
                out[i]
            );
        }
    }

    #[test]
    fn the_cache_keeps_its_grid_until_the_model_or_positions_need_another() {
        let m = skin(Boundary::Classical, 0.03, 1.5);
        let xs: Vec<f64> = (0..=16).map(|i| 0.5 * i as f64).collect();
        let need = LineGrid::for_model(&m, 8.0, 0.0);
        let mut cache = LineCache::new();
        assert_eq!(cache.k_nodes(), 0);
        let first = cache.line_for(&xs, None, need).grid().nodes();
        assert!(first >= need.nodes());
        // A slightly different model within the margin reuses the grid.
        let near = LineGrid::new(need.k_max_per_mm * 1.05, need.decay_per_mm, need.reach_mm);
        assert_eq!(cache.line_for(&xs, None, near).grid().nodes(), first);
        // New positions rebuild.
        let fewer = &xs[..8];
        assert_eq!(cache.line_for(fewer, None, need).positions_mm(), fewer);
        // A model needing twice the reach rebuilds on a finer grid.
        let far = LineGrid::new(need.k_max_per_mm, need.decay_per_mm * 0.25, need.reach_mm);
        let g = *cache.line_for(fewer, None, far).grid();
        assert!(g.covers(&far), "{g:?} vs {far:?}");
        // A far smaller need than the grid drops it rather than carry the oversize grid.
        let small = LineGrid::new(need.k_max_per_mm * 0.2, need.decay_per_mm, need.reach_mm);
        assert!(cache.line_for(fewer, None, small).grid().nodes() <= 2 * small.nodes());
    }

    #[test]
    fn lsf_transform_of_a_sampled_gaussian_is_close_to_the_closed_form() {
        let sigma = 0.05;
        let (x, v) = box_gauss(1e-6, sigma, 0.002, 0.5);
        let l = LineSpread::from_samples(&x, &v, 1e-9).unwrap();
        for k in [0.0, 5.0, 20.0, 40.0] {
            let (re, im) = l.transform(k);
            let want = (-0.5 * (k * sigma).powi(2)).exp();
            assert!((re - want).abs() < 2e-4, "k {k}: {re} vs {want}");
            assert!(im.abs() < 1e-12);
        }
        assert!((l.transform(0.0).0 - 1.0).abs() < 1e-14);
    }

    #[test]
    fn convolved_profile_matches_a_numerical_convolution() {
        // Line width 0.1 mm blurred by σ = 0.04 mm, sampled at 0.01 mm, with a noisy tail and
        // an offset centre (the centring must remove it).
        let (x, mut v) = box_gauss(0.1, 0.04, 0.01, 0.6);
        let mut state = 7u64;
        for vi in v.iter_mut() {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let u = (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
            *vi += 1e-3 * u;
        }
        let shifted: Vec<f64> = x.iter().map(|x| x + 0.03).collect();
        let l = LineSpread::from_samples(&shifted, &v, LineSpread::DEFAULT_TAIL_FRACTION).unwrap();
        assert!(l.discarded_fraction() < 0.01, "{}", l.discarded_fraction());
        let m = skin(Boundary::Classical, 0.03, 1.5);
        let xs: Vec<f64> = [0.0, 0.02, 0.05, 0.1, 0.3, 1.0, 3.0, 7.0]
            .iter()
            .flat_map(|&x| [x, -x])
            .collect();
        let ev = ConvolvedLine::new(&xs, Some(&l), LineGrid::for_model(&m, 7.0, 0.6));
        let mut out = vec![0.0; xs.len()];
        ev.two_layer(&m, &mut out);
        // Reference: the comb of the windowed samples convolved with the per-sample line
        // profile.
        let (lx, lw) = l.samples();
        for (x, got) in xs.iter().zip(&out) {
            let sum: f64 = lx
                .iter()
                .zip(lw)
                .map(|(y, w)| w * m.line_profile(x - y))
                .sum();
            let rel = (got - sum) / sum;
            assert!(rel.abs() < 1e-6, "x {x}: {got} vs {sum} ({rel:e})");
        }
        // The convolution blunts the peak and keeps the total.
        assert!(out[0] < m.line_profile(0.0));
    }

    /// Bin means of `f` over cells of `width` centred at `x` (midpoint rule, 200 points).
    fn bin_means(f: &dyn Fn(f64) -> f64, x: &[f64], width: f64) -> Vec<f64> {
        x.iter()
            .map(|&c| {
                (0..200)
                    .map(|q| f(c + width * ((q as f64 + 0.5) / 200.0 - 0.5)))
                    .sum::<f64>()
                    / 200.0
            })
            .collect()
    }

    /// The rig's case: the LSF and the profile are both bin means of one camera pixel (0.09 mm)
    /// against a per-pixel LSF (a 0.2 mm line ∗ a Gaussian of σ = 0.06 mm) about as wide.
    /// Regression: the LSF was the piecewise-linear interpolant of its samples, which adds a
    /// triangle's c²/6 to its variance (here +18 %): the convolved model missed the binned
    /// profile by 1 % at the peak. As a comb the bin means give the binned profile back.
    #[test]
    fn bin_means_of_the_lsf_give_the_binned_profile_back() {
        let (w, sigma, c) = (0.2, 0.06, 0.0909);
        let h_pix = |x: f64| box_gauss_at(w, sigma, x);
        let xs: Vec<f64> = (-6..=6).map(|i| i as f64 * c).collect();
        let lsf_bins = bin_means(&h_pix, &xs, c);
        let coarse = LineSpread::from_samples(&xs, &lsf_bins, 1e-9).unwrap();
        // The comb's variance is the per-pixel LSF's plus the bin's c²/12 (σ² + w²/12 + c²/12).
        let (lx, lw) = coarse.samples();
        let var: f64 = lx.iter().zip(lw).map(|(x, w)| w * x * x).sum();
        let want = sigma * sigma + (w * w + c * c) / 12.0;
        assert!((var / want - 1.0).abs() < 2e-3, "variance {var} vs {want}");
        assert!((coarse.bin_mm() - c).abs() < 1e-12);
        // The binned profile: bin means of (L ∗ h_pix), from a fine comb of h_pix ∗ box_c.
        let fine_x: Vec<f64> = (-400..=400).map(|i| i as f64 * 1e-3).collect();
        let fine_v = bin_means(&h_pix, &fine_x, c);
        let fine = LineSpread::from_samples(&fine_x, &fine_v, 1e-12).unwrap();
        let m = skin(Boundary::Classical, 0.03, 1.5);
        let at: Vec<f64> = (0..=22).map(|i| i as f64 * c).collect();
        let run = |l: &LineSpread| {
            let ev = ConvolvedLine::new(&at, Some(l), LineGrid::for_model(&m, 2.0, 0.6));
            let mut out = vec![0.0; at.len()];
            ev.two_layer(&m, &mut out);
            out
        };
        let (want, got) = (run(&fine), run(&coarse));
        for ((x, g), t) in at.iter().zip(&got).zip(&want) {
            assert!((g / t - 1.0).abs() < 1e-3, "x {x}: {g} vs binned {t}");
        }
        // The pattern's blur: the line and the bin divided out leave the Gaussian's transform.
        for k in [2.0, 3.93, 5.55, 8.0] {
            let b = coarse.blur_transform(k, w);
            let g = (-0.5 * (k * sigma).powi(2)).exp();
            assert!((b / g - 1.0).abs() < 2e-3, "k {k}: blur {b} vs {g}");
        }
    }

    /// Regression: an LSF whose samples end above the tail fraction (a measured one ends where
    /// its bins sink into the noise floor) had its end samples set to zero, 1 % of the light
    /// and 15 % of the variance of the rig's red LSF; they are kept.
    #[test]
    fn an_lsf_ending_above_the_tail_fraction_keeps_its_end_samples() {
        let x = [-0.27, -0.18, -0.09, 0.0, 0.09, 0.18, 0.27];
        let v = [0.112, 0.814, 2.671, 3.804, 2.609, 0.778, 0.105];
        let l = LineSpread::from_samples(&x, &v, LineSpread::DEFAULT_TAIL_FRACTION).unwrap();
        assert_eq!(l.samples().0.len(), 7);
        assert!(l.discarded_fraction() < 1e-15, "{}", l.discarded_fraction());
        let (_, w) = l.samples();
        let want = 0.112 / v.iter().sum::<f64>();
        assert!((w[0] / want - 1.0).abs() < 1e-12, "{} vs {want}", w[0]);
        // Samples beyond the first one at or below the tail fraction are dropped.
        let x2 = [-0.36, -0.27, -0.18, -0.09, 0.0, 0.09, 0.18, 0.27];
        let v2 = [0.5, 1e-4, 0.814, 2.671, 3.804, 2.609, 0.778, 0.105];
        let l2 = LineSpread::from_samples(&x2, &v2, LineSpread::DEFAULT_TAIL_FRACTION).unwrap();
        assert_eq!(l2.samples().0.len(), 7);
        assert!(l2.discarded_fraction() > 0.04);
    }

    #[test]
    fn bad_lsf_samples_are_refused() {
        let x = [0.0, 1.0, 2.0];
        for (xs, vs, needle) in [
            (&x[..], &[0.0, 1.0][..], "lsf.values.len"),
            (&x[..2], &[0.0, 1.0][..], "lsf.samples"),
            (&[0.0, 0.0, 1.0][..], &[0.0, 1.0, 0.0][..], "lsf.x_mm"),
            (&x[..], &[0.0, f64::NAN, 0.0][..], "lsf.value"),
            (&x[..], &[-1.0, -1.0, -2.0][..], "lsf.peak"),
        ] {
            let e = LineSpread::from_samples(xs, vs, 1e-3).unwrap_err();
            assert!(e.to_string().contains(needle), "{e}");
        }
    }
}
