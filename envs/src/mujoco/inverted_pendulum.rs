//! InvertedPendulum-v5 (Gymnasium 1.4.0's `inverted_pendulum_v5.py`): balance a pole on a cart.
//!
//! ```text
//! obs        = [qpos, qvel]
//! terminated = any obs entry non-finite or |qpos[1]| > 0.2
//! reward     = 1 while not terminated, 0 on the terminal step
//! ```
//!
//! Reset: `qpos0`, `qvel0` plus uniform noise in `±reset_noise_scale`.

use d2q_framework::{ConfigError, EnvError};
use serde::{Deserialize, Serialize};

use super::native::{Native, Scored, Task};
use super::parse_options;
use super::sim::{model_path, MujocoSim, VelocityNoise};

/// Options of InvertedPendulum-v5 (`[env_options]`), Gymnasium's keyword arguments and defaults.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InvertedPendulumOptions {
    /// Model file. Default `inverted_pendulum.xml`.
    pub xml_file: String,
    /// Default 2.
    pub frame_skip: usize,
    /// Default 1000.
    pub max_episode_steps: u32,
    /// Default 0.01.
    pub reset_noise_scale: f64,
}

impl Default for InvertedPendulumOptions {
    fn default() -> Self {
        Self { xml_file: "inverted_pendulum.xml".into(), frame_skip: 2, max_episode_steps: 1000, reset_noise_scale: 0.01 }
    }
}

/// The InvertedPendulum-v5 task.
pub struct InvertedPendulum {
    options: InvertedPendulumOptions,
}

impl InvertedPendulum {
    /// Builds the env from `[env_options]`.
    pub fn env(options: &toml::Table) -> Result<Native<Self>, ConfigError> {
        let options = parse_options(InvertedPendulumOptions::default(), options)?;
        let sim = MujocoSim::load("InvertedPendulum-v5", &model_path(&options.xml_file)?, options.frame_skip, options.max_episode_steps)?;
        Ok(Native::new(Self { options }, sim))
    }
}

impl Task for InvertedPendulum {
    fn observation(&self, sim: &MujocoSim) -> Vec<f64> {
        let data = sim.data();
        data.qpos().iter().chain(data.qvel()).copied().collect()
    }

    fn initial_state(&self, sim: &mut MujocoSim) -> (Vec<f64>, Vec<f64>) {
        sim.perturbed_init_state(self.options.reset_noise_scale, VelocityNoise::Uniform)
    }

    fn step(&self, sim: &mut MujocoSim, action: &[f64]) -> Result<Scored, EnvError> {
        sim.do_simulation(action)?;
        let (qpos, qvel) = (sim.data().qpos(), sim.data().qvel());
        let terminated = !qpos.iter().chain(qvel).all(|v| v.is_finite()) || qpos[1].abs() > 0.2;
        let reward = if terminated { 0.0 } else { 1.0 };
        Ok(Scored { reward, terminated, info: vec![("reward_survive".into(), reward)] })
    }
}
