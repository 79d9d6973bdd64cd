//! Continuous box spaces, the only kind d2q trains on.

/// A box `[low, high]` in R^n: the observation or action space of an [`crate::Env`].
///
/// Bounds may be infinite for observations; action spaces must be bounded because agents act in
/// `[-1, 1]^n` and the trainer maps that cube onto the box ([`BoxSpace::from_unit`]).
#[derive(Clone, Debug, PartialEq)]
pub struct BoxSpace {
    /// Lower bound of each dimension.
    pub low: Vec<f64>,
    /// Upper bound of each dimension.
    pub high: Vec<f64>,
}

impl BoxSpace {
    /// A box with the given bounds.
    ///
    /// # Panics
    /// If `low` and `high` differ in length or some `low[i] > high[i]`: a space is written by the
    /// env's author, so a malformed one is a bug in that env, not bad user input.
    pub fn new(low: Vec<f64>, high: Vec<f64>) -> Self {
        assert_eq!(low.len(), high.len(), "BoxSpace bounds differ in length");
        assert!(low.iter().zip(&high).all(|(l, h)| l <= h), "BoxSpace has low > high");
        Self { low, high }
    }

    /// The same bounds `[low, high]` in every one of `dim` dimensions.
    pub fn uniform(dim: usize, low: f64, high: f64) -> Self {
        Self::new(vec![low; dim], vec![high; dim])
    }

    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// Whether every bound is finite.
    pub fn is_bounded(&self) -> bool {
        self.low.iter().chain(&self.high).all(|b| b.is_finite())
    }

    /// Maps a point of the cube `[-1, 1]^n` affinely onto the box: -1 to `low`, 1 to `high`.
    ///
    /// For a symmetric box `[-m, m]` this is `m * a`, which is how the TD3 reference code scales
    /// its `tanh` actor by `max_action`.
    pub fn from_unit(&self, unit: &[f32]) -> Vec<f64> {
        unit.iter().zip(self.low.iter().zip(&self.high)).map(|(&u, (&l, &h))| l + (f64::from(u) + 1.0) * 0.5 * (h - l)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn from_unit_maps_the_cube_onto_the_box() {
        let space = BoxSpace::new(vec![-2.0, 0.0], vec![2.0, 10.0]);
        assert_eq!(space.from_unit(&[-1.0, -1.0]), vec![-2.0, 0.0]);
        assert_eq!(space.from_unit(&[1.0, 1.0]), vec![2.0, 10.0]);
        assert_eq!(space.from_unit(&[0.5, 0.0]), vec![1.0, 5.0]);
    }

    #[test]
    fn boundedness() {
        assert!(BoxSpace::uniform(3, -1.0, 1.0).is_bounded());
        assert!(!BoxSpace::uniform(3, f64::NEG_INFINITY, f64::INFINITY).is_bounded());
    }
}
