//! InvertedDoublePendulum-v5 (Gymnasium 1.4.0's `inverted_double_pendulum_v5.py`): balance two
//! stacked poles on a cart.
//!
//! ```text
//! obs        = [qpos[:1], sin(qpos[1:]), cos(qpos[1:]), clip(qvel, -10, 10), clip(qfrc_constraint, -10, 10)[:1]]
//! (x, _, y)  = site_xpos[0]                          the tip of the upper pole
//! terminated = y <= 1
//! reward     = healthy_reward * !terminated - (0.01 x^2 + (y - 2)^2) - (1e-3 qvel[1]^2 + 5e-3 qvel[2]^2)
//! ```
//!
//! Reset: `qpos0 + U(±reset_noise_scale)`, `qvel0 + reset_noise_scale * N(0, 1)`.

use d2q_framework::{BoxSpace, ConfigError, Env, EnvError, Step};
use serde::{Deserialize, Serialize};

use super::sim::{clip, model_path, MujocoSim, VelocityNoise};
use super::{parse_options, MujocoTask};

/// Options of InvertedDoublePendulum-v5 (`[env_options]`), Gymnasium's keyword arguments and
/// defaults.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InvertedDoublePendulumOptions {
    /// Model file. Default `inverted_double_pendulum.xml`.
    pub xml_file: String,
    /// Default 5.
    pub frame_skip: usize,
    /// Default 1000.
    pub max_episode_steps: u32,
    /// Default 10.
    pub healthy_reward: f64,
    /// Default 0.1.
    pub reset_noise_scale: f64,
}

impl Default for InvertedDoublePendulumOptions {
    fn default() -> Self {
        Self { xml_file: "inverted_double_pendulum.xml".into(), frame_skip: 5, max_episode_steps: 1000, healthy_reward: 10.0, reset_noise_scale: 0.1 }
    }
}

/// The InvertedDoublePendulum-v5 task.
pub struct InvertedDoublePendulum {
    options: InvertedDoublePendulumOptions,
    sim: MujocoSim,
    observation_space: BoxSpace,
}

impl InvertedDoublePendulum {
    /// Builds the task from `[env_options]`.
    pub fn new(options: &toml::Table) -> Result<Self, ConfigError> {
        let options = parse_options(InvertedDoublePendulumOptions::default(), options)?;
        let sim = MujocoSim::load("InvertedDoublePendulum-v5", &model_path(&options.xml_file)?, options.frame_skip, options.max_episode_steps)?;
        if sim.data().site_xpos().is_empty() || sim.init_qvel().len() < 3 {
            return Err(ConfigError::new("xml_file", "InvertedDoublePendulum needs a model with a tip site and three joints"));
        }
        let nq = sim.init_qpos().len();
        let obs_dim = 1 + 2 * (nq - 1) + sim.init_qvel().len() + 1;
        Ok(Self { options, sim, observation_space: BoxSpace::uniform(obs_dim, f64::NEG_INFINITY, f64::INFINITY) })
    }

    fn observation(&self) -> Vec<f64> {
        let data = self.sim.data();
        let qpos = data.qpos();
        let mut obs = vec![qpos[0]];
        obs.extend(qpos[1..].iter().map(|q| q.sin()));
        obs.extend(qpos[1..].iter().map(|q| q.cos()));
        obs.extend(clip(data.qvel(), 10.0));
        obs.push(data.qfrc_constraint()[0].clamp(-10.0, 10.0));
        obs
    }
}

impl Env for InvertedDoublePendulum {
    fn id(&self) -> &str {
        "InvertedDoublePendulum-v5"
    }

    fn observation_space(&self) -> &BoxSpace {
        &self.observation_space
    }

    fn action_space(&self) -> &BoxSpace {
        self.sim.action_space()
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        self.sim.begin_reset(seed);
        let (qpos, qvel) = self.sim.perturbed_init_state(self.options.reset_noise_scale, VelocityNoise::Normal);
        Ok(self.set_state(&qpos, &qvel))
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        self.sim.do_simulation(action)?;
        let [x, _, y] = self.sim.data().site_xpos()[0];
        let obs = self.observation();
        let terminated = y <= 1.0;
        let qvel = self.sim.data().qvel();
        let (v1, v2) = (qvel[1], qvel[2]);
        let dist_penalty = 0.01 * x * x + (y - 2.0) * (y - 2.0);
        let vel_penalty = 1e-3 * v1 * v1 + 5e-3 * v2 * v2;
        let alive = if terminated { 0.0 } else { self.options.healthy_reward };
        Ok(Step {
            obs,
            reward: alive - dist_penalty - vel_penalty,
            terminated,
            truncated: self.sim.truncated(),
            info: vec![("reward_survive".into(), alive), ("distance_penalty".into(), -dist_penalty), ("velocity_penalty".into(), -vel_penalty)],
        })
    }
}

impl MujocoTask for InvertedDoublePendulum {
    fn sim(&self) -> &MujocoSim {
        &self.sim
    }

    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Vec<f64> {
        self.sim.set_state(qpos, qvel);
        self.observation()
    }
}
