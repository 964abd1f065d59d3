//! The projector's transfer function: 8-bit drive value → relative linear output.

use super::error::PatternError;

/// Number of 8-bit drive values.
pub const DRIVE_LEVELS: usize = 256;

/// A projector gamma table: the relative linear light produced by each 8-bit drive value.
///
/// Levels are normalised so that drive 0 gives 0 and drive 255 gives 1. The projector's real
/// black level (light at drive 0) is not part of this table: the separation models it as `b`,
/// measured separately, so patterns speak in the same 0..1 scale as the binary frames.
///
/// Sinusoids are converted to drive values through the inverse of this table (the drive whose
/// level is nearest in linear light); binary patterns are exactly 0 or 255 and are unaffected.
#[derive(Debug, Clone, PartialEq)]
pub struct GammaTable {
    levels: Vec<f64>,
    power: Option<f64>,
}

impl Default for GammaTable {
    /// A 2.2 power law, the usual uncalibrated projector.
    fn default() -> Self {
        Self::power_law(DEFAULT_GAMMA)
    }
}

/// The exponent assumed when a set states no gamma.
pub const DEFAULT_GAMMA: f64 = 2.2;

impl GammaTable {
    /// A power law `linear = (drive / 255)^gamma`; `gamma` must be finite and > 0.
    pub fn power(gamma: f64) -> Result<Self, PatternError> {
        if !(gamma.is_finite() && gamma > 0.0) {
            return Err(PatternError::bad(
                "gamma table",
                "gamma",
                "gamma",
                gamma,
                "must be a finite number > 0",
            ));
        }
        Ok(Self::power_law(gamma))
    }

    fn power_law(gamma: f64) -> Self {
        let levels = (0..DRIVE_LEVELS)
            .map(|d| (d as f64 / 255.0).powf(gamma))
            .collect();
        Self {
            levels,
            power: Some(gamma),
        }
    }

    /// The identity: drive value d produces d/255.
    pub fn linear() -> Self {
        Self::power_law(1.0)
    }

    /// A measured table: 256 linear output levels, one per drive value, in any unit.
    ///
    /// They must be finite and non-decreasing with `levels[255] > levels[0]`; they are
    /// normalised to 0..1 (see the type's documentation).
    pub fn from_levels(levels: &[f64]) -> Result<Self, PatternError> {
        let bad = |value: String, reason: &str| {
            PatternError::bad("gamma table", "gamma_levels", "gamma_levels", value, reason)
        };
        if levels.len() != DRIVE_LEVELS {
            return Err(bad(
                format!("[{} entries]", levels.len()),
                "needs exactly 256 entries, one per drive value 0..=255",
            ));
        }
        if let Some((i, v)) = levels.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(bad(format!("{v} at drive {i}"), "levels must be finite"));
        }
        if let Some(i) = (1..DRIVE_LEVELS).find(|&i| levels[i] < levels[i - 1]) {
            return Err(bad(
                format!("{} at drive {} after {}", levels[i], i, levels[i - 1]),
                "levels must be monotone (non-decreasing with the drive value)",
            ));
        }
        let (lo, hi) = (levels[0], levels[DRIVE_LEVELS - 1]);
        if hi <= lo {
            return Err(bad(
                format!("{lo} .. {hi}"),
                "drive 255 must give more light than drive 0",
            ));
        }
        let levels = levels.iter().map(|v| (v - lo) / (hi - lo)).collect();
        Ok(Self {
            levels,
            power: None,
        })
    }

    /// The exponent, when this table is a power law.
    pub fn power_exponent(&self) -> Option<f64> {
        self.power
    }

    /// The 256 normalised levels (drive 0 → 0, drive 255 → 1).
    pub fn levels(&self) -> &[f64] {
        &self.levels
    }

    /// Relative linear light produced by `drive`.
    pub fn linear_for_drive(&self, drive: u8) -> f64 {
        // `levels` always holds 256 entries (every constructor guarantees it).
        self.levels.get(drive as usize).copied().unwrap_or(0.0)
    }

    /// The drive value whose produced light is nearest to `linear` (clamped to 0..1).
    ///
    /// Ties go to the lower drive, and among equal levels (a flat stretch of a measured table)
    /// the lowest drive that produces it is returned, so the result is deterministic and
    /// `drive_for_linear(linear_for_drive(d)) == d` whenever the table is strictly increasing.
    pub fn drive_for_linear(&self, linear: f64) -> u8 {
        let t = if linear.is_nan() {
            0.0
        } else {
            linear.clamp(0.0, 1.0)
        };
        let above = self.levels.partition_point(|&l| l < t);
        let pick = if above == 0 {
            0
        } else if above >= self.levels.len() {
            self.levels.len() - 1
        } else {
            let below = above - 1;
            if t - self.levels[below] <= self.levels[above] - t {
                // Lowest drive producing the same level as `below`.
                let level = self.levels[below];
                self.levels.partition_point(|&l| l < level)
            } else {
                above
            }
        };
        u8::try_from(pick).unwrap_or(u8::MAX)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn power_law_levels() {
        let g = GammaTable::power(2.2).unwrap();
        assert_eq!(g.linear_for_drive(0), 0.0);
        assert_eq!(g.linear_for_drive(255), 1.0);
        assert!((g.linear_for_drive(128) - (128.0f64 / 255.0).powf(2.2)).abs() < 1e-15);
        assert_eq!(g.power_exponent(), Some(2.2));
        assert_eq!(GammaTable::default(), g);
    }

    #[test]
    fn linear_table_inverse_rounds_to_nearest() {
        let g = GammaTable::linear();
        assert_eq!(g.drive_for_linear(100.4 / 255.0), 100);
        assert_eq!(g.drive_for_linear(100.6 / 255.0), 101);
    }

    #[test]
    fn round_trip_every_drive() {
        for gamma in [1.0, 1.8, 2.2, 2.6] {
            let g = GammaTable::power(gamma).unwrap();
            for d in 0..=255u8 {
                assert_eq!(
                    g.drive_for_linear(g.linear_for_drive(d)),
                    d,
                    "gamma {gamma}"
                );
            }
        }
    }

    #[test]
    fn inverse_of_power_law_matches_closed_form() {
        let g = GammaTable::power(2.2).unwrap();
        // 0.5 linear is (0.5)^(1/2.2) * 255 = 186.08 in drive: the nearest in light is 186.
        assert_eq!(g.drive_for_linear(0.5), 186);
        assert_eq!(g.drive_for_linear(-1.0), 0);
        assert_eq!(g.drive_for_linear(2.0), 255);
        assert_eq!(g.drive_for_linear(f64::NAN), 0);
    }

    #[test]
    fn measured_levels_are_normalised_and_plateaus_pick_lowest() {
        let mut levels: Vec<f64> = (0..256).map(|d| 10.0 + 2.0 * d as f64).collect();
        // A flat stretch at drives 100..=102.
        levels[101] = levels[100];
        levels[102] = levels[100];
        let g = GammaTable::from_levels(&levels).unwrap();
        assert_eq!(g.linear_for_drive(0), 0.0);
        assert_eq!(g.linear_for_drive(255), 1.0);
        assert_eq!(g.power_exponent(), None);
        assert_eq!(g.drive_for_linear(g.linear_for_drive(102)), 100);
        assert_eq!(g.drive_for_linear(g.linear_for_drive(103)), 103);
    }

    #[test]
    fn bad_tables_are_rejected() {
        let short = vec![0.0; 255];
        let e = GammaTable::from_levels(&short).unwrap_err().to_string();
        assert!(
            e.contains("256 entries") && e.contains("[255 entries]"),
            "{e}"
        );
        let mut dec: Vec<f64> = (0..256).map(|d| d as f64).collect();
        dec[40] = 3.0;
        let e = GammaTable::from_levels(&dec).unwrap_err().to_string();
        assert!(e.contains("monotone") && e.contains("drive 40"), "{e}");
        let flat = vec![1.0; 256];
        assert!(GammaTable::from_levels(&flat).is_err());
        let mut nan: Vec<f64> = (0..256).map(|d| d as f64).collect();
        nan[7] = f64::NAN;
        assert!(GammaTable::from_levels(&nan)
            .unwrap_err()
            .to_string()
            .contains("drive 7"));
        assert!(GammaTable::power(0.0).is_err());
        assert!(GammaTable::power(f64::INFINITY).is_err());
    }

    proptest! {
        #[test]
        fn inverse_is_nearest_level(gamma in 0.5f64..3.5, t in 0.0f64..=1.0) {
            let g = GammaTable::power(gamma).unwrap();
            let d = g.drive_for_linear(t);
            let err = (g.linear_for_drive(d) - t).abs();
            for other in 0..=255u8 {
                prop_assert!(err <= (g.linear_for_drive(other) - t).abs());
            }
        }
    }
}
