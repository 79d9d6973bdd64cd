//! HalfCheetah-v5 (Gymnasium 1.4.0's `half_cheetah_v5.py`): a planar cheetah rewarded for
//! forward speed; it never terminates.
//!
//! ```text
//! obs    = [qpos[1:], qvel]                               (no velocity clipping)
//! reward = forward_reward_weight * dx/dt - ctrl_cost_weight * |a|^2
//! ```
//!
//! Reset: `qpos0 + U(±reset_noise_scale)`, `qvel0 + reset_noise_scale * N(0, 1)`.

use d2q_framework::{BoxSpace, ConfigError, Env, EnvError, Step};
use serde::{Deserialize, Serialize};

use super::sim::{model_path, squared_norm, MujocoSim, VelocityNoise};
use super::{parse_options, MujocoTask};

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
    sim: MujocoSim,
    observation_space: BoxSpace,
}

impl HalfCheetah {
    /// Builds the task from `[env_options]`.
    pub fn new(options: &toml::Table) -> Result<Self, ConfigError> {
        let options = parse_options(HalfCheetahOptions::default(), options)?;
        let sim = MujocoSim::load("HalfCheetah-v5", &model_path(&options.xml_file)?, options.frame_skip, options.max_episode_steps)?;
        let obs_dim = sim.init_qpos().len() - 1 + sim.init_qvel().len();
        Ok(Self { options, sim, observation_space: BoxSpace::uniform(obs_dim, f64::NEG_INFINITY, f64::INFINITY) })
    }

    fn observation(&self) -> Vec<f64> {
        let data = self.sim.data();
        data.qpos()[1..].iter().chain(data.qvel()).copied().collect()
    }
}

impl Env for HalfCheetah {
    fn id(&self) -> &str {
        "HalfCheetah-v5"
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
        let x_before = self.sim.data().qpos()[0];
        self.sim.do_simulation(action)?;
        let x_after = self.sim.data().qpos()[0];
        let x_velocity = (x_after - x_before) / self.sim.dt();
        let forward = self.options.forward_reward_weight * x_velocity;
        let ctrl_cost = self.options.ctrl_cost_weight * squared_norm(action);
        Ok(Step {
            obs: self.observation(),
            reward: forward - ctrl_cost,
            terminated: false,
            truncated: self.sim.truncated(),
            info: vec![
                ("x_position".into(), x_after),
                ("x_velocity".into(), x_velocity),
                ("reward_forward".into(), forward),
                ("reward_ctrl".into(), -ctrl_cost),
            ],
        })
    }
}

impl MujocoTask for HalfCheetah {
    fn sim(&self) -> &MujocoSim {
        &self.sim
    }

    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Vec<f64> {
        self.sim.set_state(qpos, qvel);
        self.observation()
    }
}
