//! The subcommands, one file each: arguments, then a call into the `strider` library, then
//! what is printed.

pub mod adapt;
pub mod bench;
pub mod controller;
pub mod demo;
pub mod estimator;
pub mod eval;
pub mod experiment;
pub mod export;
pub mod hil;
pub mod inspect;
pub mod render;
pub mod select;
pub mod sim;
pub mod train;

/// The value of a count flag (steps, episodes, repeats…): a whole number of at least 1. A
/// zero or a non-number is a usage error (exit code 2), with this message.
pub fn positive<T: std::str::FromStr + PartialOrd + From<u8>>(s: &str) -> Result<T, String> {
    let v: T = s
        .parse()
        .map_err(|_| format!("`{s}` is not a whole number"))?;
    if v < T::from(1) {
        return Err("must be at least 1".into());
    }
    Ok(v)
}

/// A number of at least 0 (milliseconds of delay, jitter, a deadline; metres of switch lag).
pub fn non_negative(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        Ok(_) => Err("must be a finite number ≥ 0".into()),
        Err(_) => Err(format!("`{s}` is not a number")),
    }
}

/// A number above 0 (a timeout, a standard deviation, a learning rate).
pub fn positive_number(s: &str) -> Result<f64, String> {
    match non_negative(s)? {
        v if v > 0.0 => Ok(v),
        _ => Err("must be above 0".into()),
    }
}

/// A fraction, 0 to 1.
pub fn unit_fraction(s: &str) -> Result<f64, String> {
    match non_negative(s)? {
        v if v <= 1.0 => Ok(v),
        _ => Err("must be in 0..=1".into()),
    }
}

/// A percentage, 0 to 100.
pub fn percent(s: &str) -> Result<f64, String> {
    match non_negative(s)? {
        v if v <= 100.0 => Ok(v),
        _ => Err("must be in 0..=100".into()),
    }
}
