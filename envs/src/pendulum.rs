//! Pendulum-v1, Gymnasium 1.4.0's classic-control swing-up task (`classic_control/pendulum.py`),
//! including its `TimeLimit` of 200 steps.
//!
//! State `(theta, theta_dot)`, theta = 0 upright. Each step, with torque `u` clipped to [-2, 2]:
//!
//! ```text
//! reward     = -(angle_normalize(theta)^2 + 0.1 theta_dot^2 + 0.001 u^2)
//! theta_dot' = clip(theta_dot + (3 g / (2 l) sin(theta) + 3 / (m l^2) u) dt, -8, 8)
//! theta'     = theta + theta_dot' dt
//! ```
//!
//! with g = 10, m = l = 1, dt = 0.05. The observation `[cos, sin, theta_dot]` is float32 in
//! Gymnasium, so it is rounded to f32 here too. The episode never terminates; it is truncated
//! after 200 steps. Reset draws theta uniform in [-pi, pi] and theta_dot in [-1, 1].

use std::f64::consts::PI;

use d2q_framework::config::parse_table;
use d2q_framework::env::check_action;
use d2q_framework::{BoxSpace, ConfigError, Env, EnvError, EnvPlugin, Step};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde::Deserialize;

const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f64 = 2.0;
const DT: f64 = 0.05;
const MASS: f64 = 1.0;
const LENGTH: f64 = 1.0;

/// Options of Pendulum-v1 (`[env_options]`), as `gymnasium.make("Pendulum-v1", g=...)` takes.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PendulumOptions {
    /// Gravity in m/s^2. Default 10.0 (Gymnasium's).
    pub g: f64,
    /// Truncate episodes after this many steps. Default 200 (Gymnasium's registration).
    pub max_episode_steps: u32,
}

impl Default for PendulumOptions {
    fn default() -> Self {
        Self { g: 10.0, max_episode_steps: 200 }
    }
}

/// The Pendulum-v1 swing-up task.
pub struct Pendulum {
    options: PendulumOptions,
    /// `(theta, theta_dot)`; `None` before the first reset.
    state: Option<[f64; 2]>,
    elapsed: u32,
    rng: Pcg64,
    observation_space: BoxSpace,
    action_space: BoxSpace,
}

impl Pendulum {
    /// A pendulum with the given options.
    pub fn new(options: PendulumOptions) -> Self {
        Self {
            options,
            state: None,
            elapsed: 0,
            rng: Pcg64::seed_from_u64(0),
            observation_space: BoxSpace::new(vec![-1.0, -1.0, -MAX_SPEED], vec![1.0, 1.0, MAX_SPEED]),
            action_space: BoxSpace::uniform(1, -MAX_TORQUE, MAX_TORQUE),
        }
    }

    /// Puts the pendulum in state `(theta, theta_dot)` and starts a new episode there.
    pub fn set_state(&mut self, theta: f64, theta_dot: f64) -> Vec<f64> {
        self.state = Some([theta, theta_dot]);
        self.elapsed = 0;
        observation(theta, theta_dot)
    }
}

/// Wraps an angle into [-pi, pi), as Gymnasium's `angle_normalize`.
fn angle_normalize(x: f64) -> f64 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

fn observation(theta: f64, theta_dot: f64) -> Vec<f64> {
    [theta.cos(), theta.sin(), theta_dot].iter().map(|&v| f64::from(v as f32)).collect()
}

impl Env for Pendulum {
    fn id(&self) -> &str {
        "Pendulum-v1"
    }

    fn observation_space(&self) -> &BoxSpace {
        &self.observation_space
    }

    fn action_space(&self) -> &BoxSpace {
        &self.action_space
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        if let Some(seed) = seed {
            self.rng = Pcg64::seed_from_u64(seed);
        }
        let theta = self.rng.random_range(-PI..PI);
        let theta_dot = self.rng.random_range(-1.0..1.0);
        Ok(self.set_state(theta, theta_dot))
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        check_action(self.id(), &self.action_space, action)?;
        let [theta, theta_dot] = self.state.ok_or_else(|| EnvError::NeedsReset { env: self.id().into() })?;
        // Gymnasium's actions are float32; clip as it does.
        let u = f64::from(action[0] as f32).clamp(-MAX_TORQUE, MAX_TORQUE);
        let g = self.options.g;
        let cost = angle_normalize(theta).powi(2) + 0.1 * theta_dot.powi(2) + 0.001 * u.powi(2);
        let new_theta_dot = (theta_dot + (3.0 * g / (2.0 * LENGTH) * theta.sin() + 3.0 / (MASS * LENGTH.powi(2)) * u) * DT).clamp(-MAX_SPEED, MAX_SPEED);
        let new_theta = theta + new_theta_dot * DT;
        self.state = Some([new_theta, new_theta_dot]);
        self.elapsed += 1;
        let truncated = self.elapsed >= self.options.max_episode_steps;
        if truncated {
            self.state = None;
        }
        Ok(Step { obs: observation(new_theta, new_theta_dot), reward: -cost, terminated: false, truncated, info: Vec::new() })
    }
}

fn build(_name: &str, options: &toml::Table) -> Result<Box<dyn Env>, ConfigError> {
    let parsed: PendulumOptions = parse_table(options)?;
    crate::option_checks::check_options(options)?;
    if parsed.max_episode_steps == 0 {
        return Err(ConfigError::new("max_episode_steps", "must be at least 1"));
    }
    Ok(Box::new(Pendulum::new(parsed)))
}

d2q_framework::inventory::submit! {
    EnvPlugin { name: "Pendulum-v1", description: "Gymnasium's Pendulum-v1 swing-up in pure Rust (200-step limit)", build }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-6 * b.abs().max(1.0)
    }

    #[test]
    fn one_step_matches_the_equations_by_hand() {
        let mut env = Pendulum::new(PendulumOptions::default());
        env.set_state(1.0, 0.5);
        let step = env.step(&[1.5]).unwrap();
        // cost = 1^2 + 0.1 * 0.25 + 0.001 * 2.25 = 1.02725
        assert!(close(step.reward, -1.02725), "{}", step.reward);
        // theta_dot' = 0.5 + (15 sin(1) + 3 * 1.5) * 0.05 = 0.5 + (12.62206 + 4.5) * 0.05 = 1.356103
        let theta_dot = 0.5 + (15.0 * 1.0f64.sin() + 4.5) * 0.05;
        assert!(close(theta_dot, 1.356_103), "{theta_dot}");
        // theta' = 1 + 0.05 theta_dot'
        let theta = 1.0 + 0.05 * theta_dot;
        assert!(close(step.obs[0], theta.cos()) && close(step.obs[1], theta.sin()) && close(step.obs[2], theta_dot));
        assert!(!step.terminated && !step.truncated);
    }

    #[test]
    fn torque_and_speed_are_clipped_and_angle_normalised_in_the_cost() {
        let mut env = Pendulum::new(PendulumOptions::default());
        env.set_state(5.0 * PI / 2.0, 7.9);
        let step = env.step(&[10.0]).unwrap();
        // angle_normalize(5pi/2) = pi/2; u clipped to 2; theta_dot' = 7.9 + (15 + 6) 0.05 = 8.95 -> 8.
        let cost = (PI / 2.0).powi(2) + 0.1 * 7.9f64.powi(2) + 0.001 * 4.0;
        assert!(close(step.reward, -cost));
        assert!(close(step.obs[2], 8.0), "speed clipped at 8: {}", step.obs[2]);
    }

    #[test]
    fn truncates_after_200_steps_and_never_terminates() {
        let mut env = Pendulum::new(PendulumOptions::default());
        env.reset(Some(3)).unwrap();
        for i in 1..=200 {
            let step = env.step(&[0.3]).unwrap();
            assert!(!step.terminated);
            assert_eq!(step.truncated, i == 200, "step {i}");
        }
        assert!(matches!(env.step(&[0.0]), Err(EnvError::NeedsReset { .. })));
    }

    #[test]
    fn reset_is_seeded_and_within_bounds() {
        let mut a = Pendulum::new(PendulumOptions::default());
        let mut b = Pendulum::new(PendulumOptions::default());
        assert_eq!(a.reset(Some(9)).unwrap(), b.reset(Some(9)).unwrap());
        assert_ne!(a.reset(None).unwrap(), a.reset(Some(9)).unwrap(), "None continues the stream");
        for _ in 0..100 {
            let obs = a.reset(None).unwrap();
            assert!(obs[2].abs() <= 1.0);
            assert!(close(obs[0].powi(2) + obs[1].powi(2), 1.0));
        }
    }

    #[test]
    fn bad_actions_and_options_are_errors() {
        let mut env = Pendulum::new(PendulumOptions::default());
        env.reset(Some(0)).unwrap();
        assert!(matches!(env.step(&[0.0, 1.0]), Err(EnvError::ActionLength { expected: 1, got: 2, .. })));
        assert!(matches!(env.step(&[f64::NAN]), Err(EnvError::NonFiniteAction { .. })));
        let options: toml::Table = toml::from_str("gravity = 9.81").unwrap();
        let err = build("Pendulum-v1", &options).err().unwrap();
        assert_eq!(err.path, "gravity");
        let options: toml::Table = toml::from_str("g = 9.81").unwrap();
        assert!(build("Pendulum-v1", &options).is_ok());
    }
}
