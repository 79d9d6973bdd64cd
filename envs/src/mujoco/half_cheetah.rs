//! HalfCheetah-v5 (Gymnasium 1.4.0's `half_cheetah_v5.py`): a planar cheetah rewarded for
//! forward speed; it never terminates.
//!
//! ```text
//! obs    = [qpos[1:], qvel]                               (no velocity clipping)
//! reward = forward_reward_weight * dx/dt - ctrl_cost_weight * |a|^2
//! ```
//!
//! Reset: `qpos0 + U(±reset_noise_scale)`, `qvel0 + reset_noise_scale * N(0, 1)`.

use d2q_framework::{ConfigError, EnvError};
use serde::{Deserialize, Serialize};

use super::native::{Native, Scored, Task};
use super::parse_options;
use super::sim::{model_path, squared_norm, MujocoSim, VelocityNoise};

/// Options of HalfCheetah-v5 (`[env_options]`), Gymnasium's keyword arguments and defaults.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HalfCheetahOptions {
    /// Model file. Default `half_cheetah.xml`.
    pub xml_file: String,
    /// Default 5.
    pub frame_skip: usize,
    /// Default 1000.
    pub max_episode_steps: u32,
    /// Default 1.
    pub forward_reward_weight: f64,
    /// Default 0.1.
    pub ctrl_cost_weight: f64,
    /// Default 0.1.
    pub reset_noise_scale: f64,
}

impl Default for HalfCheetahOptions {
    fn default() -> Self {
        Self {
            xml_file: "half_cheetah.xml".into(),
            frame_skip: 5,
            max_episode_steps: 1000,
            forward_reward_weight: 1.0,
            ctrl_cost_weight: 0.1,
            reset_noise_scale: 0.1,
        }
    }
}

/// The HalfCheetah-v5 task.
pub struct HalfCheetah {
    options: HalfCheetahOptions,
}

impl HalfCheetah {
    /// Builds the env from `[env_options]`.
    pub fn env(options: &toml::Table) -> Result<Native<Self>, ConfigError> {
        let options = parse_options(HalfCheetahOptions::default(), options)?;
        let sim = MujocoSim::load("HalfCheetah-v5", &model_path(&options.xml_file)?, options.frame_skip, options.max_episode_steps)?;
        Ok(Native::new(Self { options }, sim))
    }
}

impl Task for HalfCheetah {
    fn observation(&self, sim: &MujocoSim) -> Vec<f64> {
        let data = sim.data();
        data.qpos()[1..].iter().chain(data.qvel()).copied().collect()
    }

    fn initial_state(&self, sim: &mut MujocoSim) -> (Vec<f64>, Vec<f64>) {
        sim.perturbed_init_state(self.options.reset_noise_scale, VelocityNoise::Normal)
    }

    fn step(&self, sim: &mut MujocoSim, action: &[f64]) -> Result<Scored, EnvError> {
        let x_before = sim.data().qpos()[0];
        sim.do_simulation(action)?;
        let x_after = sim.data().qpos()[0];
        let x_velocity = (x_after - x_before) / sim.dt();
        let forward = self.options.forward_reward_weight * x_velocity;
        let ctrl_cost = self.options.ctrl_cost_weight * squared_norm(action);
        Ok(Scored {
            reward: forward - ctrl_cost,
            terminated: false,
            info: vec![
                ("x_position".into(), x_after),
                ("x_velocity".into(), x_velocity),
                ("reward_forward".into(), forward),
                ("reward_ctrl".into(), -ctrl_cost),
            ],
        })
    }
}
