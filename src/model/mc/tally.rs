//! Tallies: what one batch accumulates, and how batches are reduced to estimates with standard
//! errors.

use serde::{Deserialize, Serialize};

use super::config::Grid;

/// A Monte Carlo estimate and its standard error (one standard deviation of the estimate).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// The estimate: total tallied weight over all photons launched.
    pub mean: f64,
    /// Standard error of `mean`, from the spread of the batch means.
    pub stderr: f64,
}

impl Estimate {
    /// How many standard errors `mean` is from `reference` (∞ when the standard error is 0 and
    /// they differ, 0 when equal).
    pub fn z_score(&self, reference: f64) -> f64 {
        let d = (self.mean - reference).abs();
        if d == 0.0 {
            0.0
        } else {
            d / self.stderr
        }
    }
}

/// A binned exit profile: R(r) or T(r) in 1/mm² (power per unit area per unit incident power),
/// or the line-source profiles L_R(x), L_T(x) in 1/mm (power per unit length of `|x|` and per
/// unit source power per mm of line, both sides of the line together).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Profile {
    /// Inner bin edges, mm.
    pub lo_mm: Vec<f64>,
    /// Outer bin edges, mm.
    pub hi_mm: Vec<f64>,
    /// A representative abscissa per bin, mm: the midpoint of linear bins; the geometric mean of
    /// log bins (the midpoint for the first, which starts at 0).
    pub mid_mm: Vec<f64>,
    /// The measure each bin is normalised by: the annulus area `π(hi² − lo²)` in mm² for R(r),
    /// T(r); the length `2(hi − lo)` in mm for L(x), which covers `+x` and `−x`.
    pub measure: Vec<f64>,
    /// Profile value per bin (1/mm² radial, 1/mm line).
    pub value: Vec<f64>,
    /// Standard error per bin, same units.
    pub stderr: Vec<f64>,
    /// Share of incident power that left beyond the last edge (dimensionless).
    pub beyond: Estimate,
}

impl Profile {
    /// `Σ value·measure + beyond`: the total the profile integrates to (R or T).
    pub fn integral(&self) -> f64 {
        self.value
            .iter()
            .zip(&self.measure)
            .map(|(v, m)| v * m)
            .sum::<f64>()
            + self.beyond.mean
    }
}

/// Maps a distance to its bin.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Binner {
    Linear {
        inv_width: f64,
        bins: usize,
    },
    Log {
        first: f64,
        inv_ln_q: f64,
        bins: usize,
    },
}

impl Binner {
    pub(crate) fn new(grid: &Grid) -> Self {
        match *grid {
            Grid::Linear { max_mm, bins } => Binner::Linear {
                inv_width: bins as f64 / max_mm,
                bins,
            },
            Grid::Log {
                first_edge_mm,
                max_mm,
                bins,
            } => Binner::Log {
                first: first_edge_mm,
                inv_ln_q: (bins - 1) as f64 / (max_mm / first_edge_mm).ln(),
                bins,
            },
        }
    }

    /// The bin of distance `d ≥ 0`, or `None` beyond the grid.
    #[inline]
    pub(crate) fn bin(&self, d: f64) -> Option<usize> {
        match *self {
            Binner::Linear { inv_width, bins } => {
                let i = (d * inv_width) as usize;
                (i < bins).then_some(i)
            }
            Binner::Log {
                first,
                inv_ln_q,
                bins,
            } => {
                if d < first {
                    return Some(0);
                }
                let i = 1 + ((d / first).ln() * inv_ln_q) as usize;
                (i < bins).then_some(i)
            }
        }
    }
}

/// Binned exit weight of one profile in one batch.
#[derive(Debug, Clone)]
pub(crate) struct Hist {
    pub(crate) bins: Vec<f64>,
    pub(crate) beyond: f64,
}

impl Hist {
    fn new(n: usize) -> Self {
        Self {
            bins: vec![0.0; n],
            beyond: 0.0,
        }
    }

    #[inline]
    fn add(&mut self, binner: &Binner, d: f64, w: f64) {
        match binner.bin(d) {
            Some(i) => self.bins[i] += w,
            None => self.beyond += w,
        }
    }
}

/// Everything one batch tallies: sums of weight, not yet divided by the photon count.
#[derive(Debug, Clone)]
pub(crate) struct BatchTally {
    pub(crate) photons: u64,
    /// Loop iterations of the transport (moves to an interaction or a boundary).
    pub(crate) steps: u64,
    pub(crate) reflected: f64,
    pub(crate) reflected_unscattered: f64,
    pub(crate) transmitted: f64,
    pub(crate) transmitted_unscattered: f64,
    pub(crate) absorbed: Vec<f64>,
    pub(crate) lost: f64,
    pub(crate) r_radial: Hist,
    pub(crate) t_radial: Hist,
    pub(crate) r_line: Hist,
    pub(crate) t_line: Hist,
}

/// The binners of a run, shared read-only by all batches.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Binners {
    pub(crate) radial: Binner,
    pub(crate) line: Binner,
}

impl BatchTally {
    pub(crate) fn new(layers: usize, radial_bins: usize, line_bins: usize) -> Self {
        Self {
            photons: 0,
            steps: 0,
            reflected: 0.0,
            reflected_unscattered: 0.0,
            transmitted: 0.0,
            transmitted_unscattered: 0.0,
            absorbed: vec![0.0; layers],
            lost: 0.0,
            r_radial: Hist::new(radial_bins),
            t_radial: Hist::new(radial_bins),
            r_line: Hist::new(line_bins),
            t_line: Hist::new(line_bins),
        }
    }

    /// Weight `w` leaving the stack at `(x, y)`, through the top when `up`.
    #[inline]
    pub(crate) fn exit(&mut self, b: &Binners, up: bool, x: f64, y: f64, w: f64, scattered: bool) {
        let r = (x * x + y * y).sqrt();
        let ax = x.abs();
        if up {
            self.reflected += w;
            if !scattered {
                self.reflected_unscattered += w;
            }
            self.r_radial.add(&b.radial, r, w);
            self.r_line.add(&b.line, ax, w);
        } else {
            self.transmitted += w;
            if !scattered {
                self.transmitted_unscattered += w;
            }
            self.t_radial.add(&b.radial, r, w);
            self.t_line.add(&b.line, ax, w);
        }
    }
}

/// Reduces batches (in their fixed order) to estimates. For batch sums `S_b` over `n_b` photons
/// (`N = Σ n_b`, `B` batches) the estimate is `X = Σ S_b / N` and its standard error
/// `sqrt(B/(B−1) · Σ (S_b − n_b X)²) / N`, the standard error of the photon-weighted mean of
/// the batch means `S_b / n_b` (equal to `sd(batch means)/√B` when all `n_b` are equal).
pub(crate) struct Reducer<'a> {
    batches: &'a [BatchTally],
    total: f64,
}

impl<'a> Reducer<'a> {
    pub(crate) fn new(batches: &'a [BatchTally]) -> Self {
        let total = batches.iter().map(|b| b.photons as f64).sum();
        Self { batches, total }
    }

    /// The estimate of `f(batch) / photons`, `f` returning a batch's weight sum.
    pub(crate) fn estimate(&self, f: impl Fn(&BatchTally) -> f64) -> Estimate {
        self.scaled(f, 1.0)
    }

    /// The estimate of `f(batch) / (photons · measure)`.
    fn scaled(&self, f: impl Fn(&BatchTally) -> f64, measure: f64) -> Estimate {
        let norm = self.total * measure;
        let sum: f64 = self.batches.iter().map(&f).sum();
        let mean = sum / norm;
        let nb = self.batches.len() as f64;
        let ss: f64 = self
            .batches
            .iter()
            .map(|b| {
                let d = f(b) / measure - b.photons as f64 * mean;
                d * d
            })
            .sum();
        let stderr = if nb > 1.0 {
            (nb / (nb - 1.0) * ss).sqrt() / self.total
        } else {
            f64::NAN
        };
        Estimate { mean, stderr }
    }

    /// A whole profile from the histogram `h` of each batch.
    pub(crate) fn profile(
        &self,
        grid: &Grid,
        radial: bool,
        h: impl Fn(&BatchTally) -> &Hist,
    ) -> Profile {
        let edges = grid.edges_mm();
        let n = grid.bins();
        let lo_mm: Vec<f64> = edges[..n].to_vec();
        let hi_mm: Vec<f64> = edges[1..].to_vec();
        let log = matches!(grid, Grid::Log { .. });
        let mid_mm = lo_mm
            .iter()
            .zip(&hi_mm)
            .enumerate()
            .map(|(i, (&a, &b))| {
                if log && i > 0 {
                    (a * b).sqrt()
                } else {
                    0.5 * (a + b)
                }
            })
            .collect();
        let measure: Vec<f64> = lo_mm
            .iter()
            .zip(&hi_mm)
            .map(|(&a, &b)| {
                if radial {
                    std::f64::consts::PI * (b * b - a * a)
                } else {
                    2.0 * (b - a)
                }
            })
            .collect();
        let mut value = Vec::with_capacity(n);
        let mut stderr = Vec::with_capacity(n);
        for (i, &m) in measure.iter().enumerate() {
            let e = self.scaled(|b| h(b).bins[i], m);
            value.push(e.mean);
            stderr.push(e.stderr);
        }
        let beyond = self.estimate(|b| h(b).beyond);
        Profile {
            lo_mm,
            hi_mm,
            mid_mm,
            measure,
            value,
            stderr,
            beyond,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_bins_cover_the_grid_and_nothing_beyond() {
        let b = Binner::new(&Grid::Linear {
            max_mm: 2.0,
            bins: 4,
        });
        assert_eq!(b.bin(0.0), Some(0));
        assert_eq!(b.bin(0.49), Some(0));
        assert_eq!(b.bin(0.5), Some(1));
        assert_eq!(b.bin(1.99), Some(3));
        assert_eq!(b.bin(2.0), None);
        assert_eq!(b.bin(1e300), None);
    }

    #[test]
    fn log_bins_agree_with_their_edges() {
        let g = Grid::Log {
            first_edge_mm: 0.01,
            max_mm: 10.0,
            bins: 31,
        };
        let e = g.edges_mm();
        assert_eq!(e.len(), 32);
        assert_eq!(e[0], 0.0);
        assert!((e[1] - 0.01).abs() < 1e-15);
        assert_eq!(e[31], 10.0);
        let b = Binner::new(&g);
        for i in 0..31 {
            // Points inside each bin (away from edges, where ln and powf may round apart).
            let d = if i == 0 {
                0.005
            } else {
                (e[i] * e[i + 1]).sqrt()
            };
            assert_eq!(b.bin(d), Some(i), "bin {i} at {d}");
        }
        assert_eq!(b.bin(10.5), None);
    }

    fn batch(photons: u64, reflected: f64) -> BatchTally {
        let mut t = BatchTally::new(1, 1, 1);
        t.photons = photons;
        t.reflected = reflected;
        t
    }

    #[test]
    fn equal_batches_give_the_standard_error_of_the_batch_means() {
        let sums = [3.0, 5.0, 4.0, 6.0];
        let batches: Vec<_> = sums.iter().map(|&s| batch(10, s)).collect();
        let e = Reducer::new(&batches).estimate(|b| b.reflected);
        let means: Vec<f64> = sums.iter().map(|s| s / 10.0).collect();
        let m = means.iter().sum::<f64>() / 4.0;
        let sd = (means.iter().map(|x| (x - m).powi(2)).sum::<f64>() / 3.0).sqrt();
        assert!((e.mean - m).abs() < 1e-15);
        assert!(
            (e.stderr - sd / 2.0).abs() < 1e-15,
            "{} vs {}",
            e.stderr,
            sd / 2.0
        );
    }

    #[test]
    fn unequal_batches_weigh_by_photons() {
        let batches = vec![batch(3, 3.0), batch(1, 1.0)];
        let e = Reducer::new(&batches).estimate(|b| b.reflected);
        assert_eq!(e.mean, 1.0);
        assert_eq!(e.stderr, 0.0);
        assert_eq!(e.z_score(1.0), 0.0);
    }
}
