//! Hopper-v5 and Walker2d-v5 (Gymnasium 1.4.0's `hopper_v5.py`, `walker2d_v5.py`): planar
//! walkers rewarded for forward speed while they stay healthy.
//!
//! ```text
//! obs    = [qpos[1:], clip(qvel, -10, 10)]            (x position excluded)
//! reward = forward_reward_weight * dx/dt + healthy_reward * is_healthy - ctrl_cost_weight * |a|^2
//! terminated = !is_healthy (when terminate_when_unhealthy)
//! ```
//!
//! Health is checked after the step, so the terminal step pays no healthy reward. Hopper is
//! healthy when `min_z < z < max_z`, `min_angle < angle < max_angle` and every entry of
//! `[qpos, qvel][2:]` lies strictly inside `healthy_state_range`; Walker2d checks z and angle only.
//! Reset: `qpos0`, `qvel0` plus uniform noise in `±reset_noise_scale`.

use d2q_framework::{ConfigError, EnvError};
use serde::{Deserialize, Serialize};

use super::native::{Native, Scored, Task};
use super::parse_options;
use super::sim::{clip, model_path, squared_norm, MujocoSim, VelocityNoise};

/// Which of the two walkers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Walker {
    /// Hopper-v5: one leg, 3 actuators, 11-dim observations.
    Hopper,
    /// Walker2d-v5: two legs, 6 actuators, 17-dim observations.
    Walker2d,
}

/// Options of Hopper-v5 and Walker2d-v5 (`[env_options]`), named as Gymnasium's keyword
/// arguments; defaults are Gymnasium's (they differ between the two where noted).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WalkerOptions {
    /// Model file: a Gymnasium asset name, or a path starting with `.`, `/` or `~`.
    /// Default `hopper.xml` / `walker2d_v5.xml`.
    pub xml_file: String,
    /// MuJoCo steps per env step. Default 4.
    pub frame_skip: usize,
    /// Truncation. Default 1000.
    pub max_episode_steps: u32,
    /// Default 1.
    pub forward_reward_weight: f64,
    /// Default 1e-3.
    pub ctrl_cost_weight: f64,
    /// Default 1.
    pub healthy_reward: f64,
    /// Default true.
    pub terminate_when_unhealthy: bool,
    /// Hopper only: open range for `[qpos, qvel][2:]`. Default (-100, 100).
    pub healthy_state_range: (f64, f64),
    /// Open range of the torso height. Default (0.7, inf) / (0.8, 2.0).
    pub healthy_z_range: (f64, f64),
    /// Open range of the torso angle. Default (-0.2, 0.2) / (-1, 1).
    pub healthy_angle_range: (f64, f64),
    /// Default 5e-3.
    pub reset_noise_scale: f64,
}

impl WalkerOptions {
    fn defaults(walker: Walker) -> Self {
        let hopper = walker == Walker::Hopper;
        Self {
            xml_file: if hopper { "hopper.xml" } else { "walker2d_v5.xml" }.into(),
            frame_skip: 4,
            max_episode_steps: 1000,
            forward_reward_weight: 1.0,
            ctrl_cost_weight: 1e-3,
            healthy_reward: 1.0,
            terminate_when_unhealthy: true,
            healthy_state_range: (-100.0, 100.0),
            healthy_z_range: if hopper { (0.7, f64::INFINITY) } else { (0.8, 2.0) },
            healthy_angle_range: if hopper { (-0.2, 0.2) } else { (-1.0, 1.0) },
            reset_noise_scale: 5e-3,
        }
    }
}

/// A planar walker task.
pub struct PlanarWalker {
    walker: Walker,
    options: WalkerOptions,
}

fn inside((low, high): (f64, f64), v: f64) -> bool {
    low < v && v < high
}

impl PlanarWalker {
    /// Builds the env from `[env_options]`.
    pub fn env(walker: Walker, options: &toml::Table) -> Result<Native<Self>, ConfigError> {
        let options = parse_options(WalkerOptions::defaults(walker), options)?;
        let id = if walker == Walker::Hopper { "Hopper-v5" } else { "Walker2d-v5" };
        let sim = MujocoSim::load(id, &model_path(&options.xml_file)?, options.frame_skip, options.max_episode_steps)?;
        Ok(Native::new(Self { walker, options }, sim))
    }

    fn is_healthy(&self, sim: &MujocoSim) -> bool {
        let (qpos, qvel) = (sim.data().qpos(), sim.data().qvel());
        let (z, angle) = (qpos[1], qpos[2]);
        let state_ok = match self.walker {
            Walker::Hopper => qpos[2..].iter().chain(qvel).all(|&v| inside(self.options.healthy_state_range, v)),
            Walker::Walker2d => true,
        };
        state_ok && inside(self.options.healthy_z_range, z) && inside(self.options.healthy_angle_range, angle)
    }
}

impl Task for PlanarWalker {
    fn observation(&self, sim: &MujocoSim) -> Vec<f64> {
        let data = sim.data();
        data.qpos()[1..].iter().copied().chain(clip(data.qvel(), 10.0)).collect()
    }

    fn initial_state(&self, sim: &mut MujocoSim) -> (Vec<f64>, Vec<f64>) {
        sim.perturbed_init_state(self.options.reset_noise_scale, VelocityNoise::Uniform)
    }

    fn step(&self, sim: &mut MujocoSim, action: &[f64]) -> Result<Scored, EnvError> {
        let x_before = sim.data().qpos()[0];
        sim.do_simulation(action)?;
        let x_after = sim.data().qpos()[0];
        let x_velocity = (x_after - x_before) / sim.dt();
        let o = &self.options;
        let healthy = self.is_healthy(sim);
        let forward = o.forward_reward_weight * x_velocity;
        let survive = if healthy { o.healthy_reward } else { 0.0 };
        let ctrl_cost = o.ctrl_cost_weight * squared_norm(action);
        let z_distance = sim.data().qpos()[1] - sim.init_qpos()[1];
        Ok(Scored {
            reward: forward + survive - ctrl_cost,
            terminated: !healthy && o.terminate_when_unhealthy,
            info: vec![
                ("x_position".into(), x_after),
                ("z_distance_from_origin".into(), z_distance),
                ("x_velocity".into(), x_velocity),
                ("reward_forward".into(), forward),
                ("reward_ctrl".into(), -ctrl_cost),
                ("reward_survive".into(), survive),
            ],
        })
    }
}
