//! Checks of env options that their types cannot make: every number finite (a range's ends
//! may be infinite, as Hopper's `healthy_z_range = [0.7, inf]` is), every `[low, high]` range
//! in order, every noise scale non-negative. Gymnasium checks none of
//! these; a NaN gravity or an empty healthy range would otherwise train on nonsense.

use d2q_framework::ConfigError;
use serde::Serialize;

/// Checks the options `options` (a task's parsed options, defaults included) as the module
/// says; the error names the key (`g`, `healthy_z_range`).
///
/// # Errors
/// A non-finite number, a range whose low end exceeds its high end, or a negative `*_scale`.
pub fn check_options<T: Serialize>(options: &T) -> Result<(), ConfigError> {
    let table = toml::Table::try_from(options).expect("env options serialise to a table");
    for (key, value) in &table {
        let numbers: Vec<f64> = match value {
            toml::Value::Float(x) => vec![*x],
            toml::Value::Array(items) => items.iter().filter_map(toml::Value::as_float).collect(),
            _ => continue,
        };
        let is_range = key.ends_with("_range");
        if let Some(bad) = numbers.iter().find(|x| x.is_nan() || (!is_range && x.is_infinite())) {
            return Err(ConfigError::new(key.as_str(), format!("must be {}, got {bad}", if is_range { "numbers" } else { "finite" })));
        }
        if let [low, high] = numbers[..] {
            if is_range && low > high {
                return Err(ConfigError::new(key.as_str(), format!("is [{low}, {high}]: its low end must not exceed its high end")));
            }
        }
        if key.ends_with("_scale") && numbers.iter().any(|&x| x < 0.0) {
            return Err(ConfigError::new(key.as_str(), format!("must be a non-negative number, got {}", numbers[0])));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Serialize)]
    struct Options {
        g: f64,
        healthy_z_range: (f64, f64),
        reset_noise_scale: f64,
        frame_skip: usize,
    }

    #[test]
    fn bad_numbers_name_their_key() {
        let good = || Options { g: 9.81, healthy_z_range: (0.2, 1.0), reset_noise_scale: 0.1, frame_skip: 4 };
        assert!(check_options(&good()).is_ok());
        let path = |o: Options| check_options(&o).unwrap_err().to_string();
        assert_eq!(path(Options { g: f64::NAN, ..good() }), "`g`: must be finite, got NaN");
        assert_eq!(path(Options { g: f64::INFINITY, ..good() }), "`g`: must be finite, got inf");
        assert_eq!(path(Options { healthy_z_range: (1.0, 0.2), ..good() }), "`healthy_z_range`: is [1, 0.2]: its low end must not exceed its high end");
        assert_eq!(path(Options { healthy_z_range: (0.2, f64::NAN), ..good() }), "`healthy_z_range`: must be numbers, got NaN");
        assert!(check_options(&Options { healthy_z_range: (0.7, f64::INFINITY), ..good() }).is_ok(), "an open range");
        assert_eq!(path(Options { reset_noise_scale: -0.1, ..good() }), "`reset_noise_scale`: must be a non-negative number, got -0.1");
    }
}
