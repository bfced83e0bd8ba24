//! Range-checked numeric options. Every numeric option of every subcommand goes through
//! one of these parsers, so a value outside its documented range (0, negative, NaN, inf,
//! 1e30 ...) is refused by clap at parse time with a message that names the option and
//! the range, and never reaches code that would panic or allocate without bound.

/// A parser for `f32` values in `[lo, hi]` (finite).
pub fn f32_in(lo: f32, hi: f32) -> impl Fn(&str) -> Result<f32, String> + Clone + Send + Sync + 'static {
    move |s: &str| {
        let v: f32 = s.trim().parse().map_err(|_| format!("'{s}' is not a number (expected {lo} to {hi})"))?;
        check(v, lo, hi).map(|()| v)
    }
}

/// A parser for `f64` values in `[lo, hi]` (finite).
pub fn f64_in(lo: f64, hi: f64) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    move |s: &str| {
        let v: f64 = s.trim().parse().map_err(|_| format!("'{s}' is not a number (expected {lo} to {hi})"))?;
        check(v, lo, hi).map(|()| v)
    }
}

/// A parser for integers in `[lo, hi]`.
pub fn int_in<T>(lo: T, hi: T) -> impl Fn(&str) -> Result<T, String> + Clone + Send + Sync + 'static
where
    T: std::str::FromStr + PartialOrd + std::fmt::Display + Copy + Send + Sync + 'static,
{
    move |s: &str| {
        let v: T = s.trim().parse().map_err(|_| format!("'{s}' is not a whole number in {lo} to {hi}"))?;
        if v < lo || v > hi {
            return Err(format!("{v} is out of range: expected {lo} to {hi}"));
        }
        Ok(v)
    }
}

fn check<T: PartialOrd + std::fmt::Display + Into<f64> + Copy>(v: T, lo: T, hi: T) -> Result<(), String> {
    if !v.into().is_finite() {
        return Err(format!("{v} is not a finite number (expected {lo} to {hi})"));
    }
    if v < lo || v > hi {
        return Err(format!("{v} is out of range: expected {lo} to {hi}"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_and_specials() {
        let p = f32_in(0.001, 1.0);
        assert_eq!(p("0.02"), Ok(0.02));
        for bad in ["0", "-1", "NaN", "inf", "-inf", "1e30", "x", ""] {
            assert!(p(bad).is_err(), "{bad}");
        }
        assert!(p("nan").unwrap_err().contains("not a finite number"));
        assert!(p("5").unwrap_err().contains("expected 0.001 to 1"));
        let q = f64_in(0.0, 10.0);
        assert_eq!(q("0"), Ok(0.0));
        assert!(q("1e300").is_err() && q("inf").is_err());
        let n = int_in(1u32, 16);
        assert_eq!(n("16"), Ok(16));
        for bad in ["0", "-1", "17", "1e3", "4294967296", "nan"] {
            assert!(n(bad).is_err(), "{bad}");
        }
    }
}
