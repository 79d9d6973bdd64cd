//! Checks of env options that their types cannot make: every number finite (a range's ends
//! may be infinite, as Hopper's `healthy_z_range = [0.7, inf]` is), every `[low, high]` range
//! in order, every noise scale non-negative. Gymnasium checks none of
//! these; a NaN gravity or an empty healthy range would otherwise train on nonsense.

use d2q_framework::ConfigError;

/// Checks the `[env_options]` table `options` (after its types were checked) as the module
/// says; the error names the key (`g`, `healthy_z_range`).
///
/// # Errors
/// A non-finite number, a range whose low end exceeds its high end, or a negative `*_scale`.
pub fn check_options(options: &toml::Table) -> Result<(), ConfigError> {
    for (key, value) in options {
        // An integer is a number too (`reset_noise_scale = -1`, `healthy_z_range = [1, 0]`).
        let number = |v: &toml::Value| v.as_float().or_else(|| v.as_integer().map(|i| i as f64));
        let numbers: Vec<f64> = match value {
            toml::Value::Array(items) => items.iter().filter_map(number).collect(),
            other => match number(other) {
                Some(x) => vec![x],
                None => continue,
            },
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

    fn options(g: f64, healthy_z_range: (f64, f64), reset_noise_scale: f64) -> toml::Table {
        let mut table = toml::Table::new();
        table.insert("g".into(), g.into());
        table.insert("healthy_z_range".into(), toml::Value::Array(vec![healthy_z_range.0.into(), healthy_z_range.1.into()]));
        table.insert("reset_noise_scale".into(), reset_noise_scale.into());
        table.insert("frame_skip".into(), 4.into());
        table
    }

    #[test]
    fn bad_numbers_name_their_key() {
        assert!(check_options(&options(9.81, (0.2, 1.0), 0.1)).is_ok());
        let path = |o: toml::Table| check_options(&o).unwrap_err().to_string();
        assert_eq!(path(options(f64::NAN, (0.2, 1.0), 0.1)), "`g`: must be finite, got NaN");
        assert_eq!(path(options(f64::INFINITY, (0.2, 1.0), 0.1)), "`g`: must be finite, got inf");
        assert_eq!(path(options(9.81, (1.0, 0.2), 0.1)), "`healthy_z_range`: is [1, 0.2]: its low end must not exceed its high end");
        assert_eq!(path(options(9.81, (0.2, f64::NAN), 0.1)), "`healthy_z_range`: must be numbers, got NaN");
        assert!(check_options(&options(9.81, (0.7, f64::INFINITY), 0.1)).is_ok(), "an open range");
        assert_eq!(path(options(9.81, (0.2, 1.0), -0.1)), "`reset_noise_scale`: must be a non-negative number, got -0.1");
        // Integers written where numbers go are checked too.
        let integers: toml::Table = toml::from_str("reset_noise_scale = -1\nhealthy_z_range = [2, 1]").unwrap();
        assert_eq!(path(integers.clone()), "`healthy_z_range`: is [2, 1]: its low end must not exceed its high end");
        assert_eq!(
            path(toml::Table::from_iter(integers.into_iter().filter(|(k, _)| k == "reset_noise_scale"))),
            "`reset_noise_scale`: must be a non-negative number, got -1"
        );
    }
}
