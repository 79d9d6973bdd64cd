//! The documented range of each numeric config key, declared once beside the config's fields:
//! the config's `validate` checks it, and the schema-wide bad-input test walks it (values just
//! outside every bound, and NaN and the infinities everywhere).

use crate::api::config_error::ConfigError;

/// The range a numeric key must lie in; each end open or closed, `inf` for none.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bound {
    /// The key, as written in its section (`tau`, `steps`).
    pub key: &'static str,
    /// Lowest allowed value (`f64::NEG_INFINITY` for none).
    pub low: f64,
    /// Whether `low` itself is excluded.
    pub low_open: bool,
    /// Highest allowed value (`f64::INFINITY` for none).
    pub high: f64,
    /// Whether `high` itself is excluded.
    pub high_open: bool,
    /// Whether the key is an integer (its values step by 1).
    pub integer: bool,
}

impl Bound {
    /// An integer of at least `low`.
    pub const fn at_least(key: &'static str, low: u64) -> Self {
        Self { key, low: low as f64, low_open: false, high: f64::INFINITY, high_open: true, integer: true }
    }

    /// A finite number `>= 0`.
    pub const fn non_negative(key: &'static str) -> Self {
        Self { key, low: 0.0, low_open: false, high: f64::INFINITY, high_open: true, integer: false }
    }

    /// A finite number `> 0`.
    pub const fn positive(key: &'static str) -> Self {
        Self { key, low: 0.0, low_open: true, high: f64::INFINITY, high_open: true, integer: false }
    }

    /// A number in `low..high` with each end open or closed.
    pub const fn interval(key: &'static str, low: f64, low_open: bool, high: f64, high_open: bool) -> Self {
        Self { key, low, low_open, high, high_open, integer: false }
    }

    /// Whether `value` is allowed (never NaN or an infinity).
    pub fn contains(&self, value: f64) -> bool {
        let above = if self.low_open { value > self.low } else { value >= self.low };
        let below = if self.high_open { value < self.high } else { value <= self.high };
        value.is_finite() && above && below
    }

    /// `Ok` if `value` is allowed, else an error on the key that states the range.
    pub fn check(&self, value: f64) -> Result<(), ConfigError> {
        if self.contains(value) {
            return Ok(());
        }
        let range = match (self.low, self.high.is_infinite()) {
            (low, true) if self.integer => format!("must be an integer of at least {low}"),
            (0.0, true) if self.low_open => "must be a positive number".to_owned(),
            (0.0, true) => "must be a non-negative number".to_owned(),
            (low, true) => format!("must be a number {} {low}", if self.low_open { ">" } else { ">=" }),
            (low, false) => format!("must be in {}{low}, {}{}", if self.low_open { "(" } else { "[" }, self.high, if self.high_open { ")" } else { "]" }),
        };
        Err(ConfigError::new(self.key, format!("{range}, got {value}")))
    }

    /// The nearest values outside the range, one at each finite end: the end itself when it
    /// is open, else one step beyond it (1 for integers, 1e-6 of the end's size, at least
    /// 1e-9, for numbers).
    pub fn just_outside(&self) -> Vec<f64> {
        let step = |end: f64| if self.integer { 1.0 } else { (end.abs() * 1e-6).max(1e-9) };
        let mut values = Vec::new();
        if self.low.is_finite() {
            values.push(if self.low_open { self.low } else { self.low - step(self.low) });
        }
        if self.high.is_finite() {
            values.push(if self.high_open { self.high } else { self.high + step(self.high) });
        }
        values
    }
}

/// Checks each bound against the number its key holds in `table` (a section as
/// [`crate::api::config_error::to_table`] writes it). A key that is absent or not a number
/// here (`beta = "corr"`) is left to the section's own checks.
pub fn check_bounds(table: &toml::Table, bounds: &[Bound]) -> Result<(), ConfigError> {
    for bound in bounds {
        let value = match table.get(bound.key) {
            Some(toml::Value::Float(v)) => *v,
            Some(toml::Value::Integer(v)) => *v as f64,
            _ => continue,
        };
        bound.check(value)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_by_hand() {
        let tau = Bound::interval("tau", 0.0, true, 1.0, false);
        assert!(tau.contains(1.0) && tau.contains(0.5) && !tau.contains(0.0) && !tau.contains(f64::NAN) && !tau.contains(1.000001));
        assert_eq!(tau.check(1.5).unwrap_err().to_string(), "`tau`: must be in (0, 1], got 1.5");
        assert_eq!(tau.just_outside(), [0.0, 1.000001]);
        let steps = Bound::at_least("steps", 1);
        assert_eq!(steps.check(0.0).unwrap_err().message, "must be an integer of at least 1, got 0");
        assert_eq!(steps.just_outside(), [0.0]);
        assert_eq!(Bound::positive("lr").check(f64::INFINITY).unwrap_err().message, "must be a positive number, got inf");
        assert_eq!(Bound::non_negative("lambda").check(-1.0).unwrap_err().message, "must be a non-negative number, got -1");
        assert_eq!(Bound::non_negative("lambda").just_outside(), [-1e-9]);
    }

    #[test]
    fn check_bounds_reads_numbers_and_leaves_other_values() {
        let table: toml::Table = toml::from_str("tau = 2.0\nbeta = \"corr\"\nsteps = 3").unwrap();
        let bounds = [Bound::at_least("steps", 1), Bound::interval("beta", 0.0, false, 1.0, false), Bound::interval("tau", 0.0, true, 1.0, false)];
        assert_eq!(check_bounds(&table, &bounds).unwrap_err().path, "tau");
        assert!(check_bounds(&table, &bounds[..2]).is_ok(), "a string beta is not a number to check");
    }
}
