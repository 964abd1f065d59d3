//! Numbers in messages.
//!
//! Rust writes an `f64` in full positional notation, so `1e300` from a config or a flag would
//! come back in an error as a 301-digit number (and `{:.3}` of it as 305 characters). [`Num`]
//! writes what Rust writes where that is short, and exponent notation outside it.

use std::fmt;

/// An `f64` for a message: as `{}` (or `{:.N}`) writes it for magnitudes in 1e-5..1e16 and for
/// 0, NaN and the infinities; in exponent notation (`{:e}`, or `{:.Ne}`) otherwise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Num(pub f64);

impl fmt::Display for Num {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let v = self.0;
        let magnitude = v.abs();
        let positional = v == 0.0 || !v.is_finite() || (1e-5..1e16).contains(&magnitude);
        match (positional, f.precision()) {
            (true, Some(p)) => write!(f, "{v:.p$}"),
            (true, None) => write!(f, "{v}"),
            (false, Some(p)) => write!(f, "{v:.p$e}"),
            (false, None) => write!(f, "{v:e}"),
        }
    }
}

/// A value already written as text (the `value` of a setting error): a number longer than 24
/// characters is written again by [`Num`]; anything else is kept.
pub fn short(text: String) -> String {
    if text.len() > 24 {
        if let Ok(v) = text.trim().parse::<f64>() {
            return Num(v).to_string();
        }
    }
    text
}

#[cfg(test)]
mod tests {
    use super::{short, Num};

    #[test]
    fn a_long_number_written_as_text_is_shortened() {
        assert_eq!(short(1e300.to_string()), "1e300");
        assert_eq!(short("1.5".into()), "1.5");
        assert_eq!(
            short("a setting that is long but no number".into()).len(),
            36
        );
    }

    #[test]
    fn huge_and_tiny_values_are_short() {
        assert_eq!(Num(1e300).to_string(), "1e300");
        assert_eq!(Num(-9e300).to_string(), "-9e300");
        assert_eq!(Num(1e-300).to_string(), "1e-300");
        assert_eq!(format!("{:.3}", Num(1e308)), "1.000e308");
        assert_eq!(Num(f64::MAX).to_string(), "1.7976931348623157e308");
    }

    #[test]
    fn ordinary_values_are_as_rust_writes_them() {
        for v in [
            0.0,
            -0.0,
            1.0,
            0.1,
            1.5e-3,
            2.5,
            1234.5,
            1e15,
            f64::NAN,
            f64::INFINITY,
        ] {
            assert_eq!(Num(v).to_string(), v.to_string());
        }
        assert_eq!(format!("{:.2}", Num(1.23456)), "1.23");
        assert_eq!(format!("{:.1}", Num(0.0)), "0.0");
    }
}
