//! InvertedPendulum-v5 (Gymnasium 1.4.0's `inverted_pendulum_v5.py`): balance a pole on a cart.
//!
//! ```text
//! obs        = [qpos, qvel]
//! terminated = any obs entry non-finite or |qpos[1]| > 0.2
//! reward     = 1 while not terminated, 0 on the terminal step
//! ```
//!
//! Reset: `qpos0`, `qvel0` plus uniform noise in `±reset_noise_scale`.

use d2q_framework::{BoxSpace, ConfigError, Env, EnvError, Step};
use serde::{Deserialize, Serialize};

use super::sim::{model_path, MujocoSim, VelocityNoise};
use super::{parse_options, MujocoTask};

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
    sim: MujocoSim,
    observation_space: BoxSpace,
}

impl InvertedPendulum {
    /// Builds the task from `[env_options]`.
    pub fn new(options: &toml::Table) -> Result<Self, ConfigError> {
        let options = parse_options(InvertedPendulumOptions::default(), options)?;
        let sim = MujocoSim::load("InvertedPendulum-v5", &model_path(&options.xml_file)?, options.frame_skip, options.max_episode_steps)?;
        let obs_dim = sim.init_qpos().len() + sim.init_qvel().len();
        Ok(Self { options, sim, observation_space: BoxSpace::uniform(obs_dim, f64::NEG_INFINITY, f64::INFINITY) })
    }

    fn observation(&self) -> Vec<f64> {
        let data = self.sim.data();
        data.qpos().iter().chain(data.qvel()).copied().collect()
    }
}

impl Env for InvertedPendulum {
    fn id(&self) -> &str {
        "InvertedPendulum-v5"
    }

    fn observation_space(&self) -> &BoxSpace {
        &self.observation_space
    }

    fn action_space(&self) -> &BoxSpace {
        self.sim.action_space()
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        self.sim.begin_reset(seed);
        let (qpos, qvel) = self.sim.perturbed_init_state(self.options.reset_noise_scale, VelocityNoise::Uniform);
        Ok(self.set_state(&qpos, &qvel))
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        self.sim.do_simulation(action)?;
        let obs = self.observation();
        let terminated = !obs.iter().all(|v| v.is_finite()) || obs[1].abs() > 0.2;
        let reward = if terminated { 0.0 } else { 1.0 };
        Ok(Step { obs, reward, terminated, truncated: self.sim.truncated(), info: vec![("reward_survive".into(), reward)] })
    }
}

impl MujocoTask for InvertedPendulum {
    fn sim(&self) -> &MujocoSim {
        &self.sim
    }

    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Vec<f64> {
        self.sim.set_state(qpos, qvel);
        self.observation()
    }
}
