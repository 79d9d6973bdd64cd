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

use d2q_framework::{ConfigError, EnvError};
use serde::{Deserialize, Serialize};

use super::native::{Scored, Task};
use super::render::DefaultCamera;
use super::shared_options::SimOptions;
use super::sim::{clip, MujocoSim, VelocityNoise};

/// The InvertedDoublePendulum-v5 task; its fields are its `[env_options]` beside [`SimOptions`].
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct InvertedDoublePendulum {
    /// Reward of every step that does not end the episode.
    pub healthy_reward: f64,
    /// Scale of the initial state's noise (uniform on positions, normal on velocities).
    pub reset_noise_scale: f64,
}

impl Task for InvertedDoublePendulum {
    fn default_camera(_id: &str) -> DefaultCamera {
        DefaultCamera { distance: Some(4.1225), lookat: Some([0.0, 0.0, 0.12250000000000005]), ..DefaultCamera::default() }
    }

    fn defaults(_id: &str) -> (SimOptions, Self) {
        (SimOptions::new("inverted_double_pendulum.xml", 5, 1000), Self { healthy_reward: 10.0, reset_noise_scale: 0.1 })
    }

    fn attach(&mut self, sim: &MujocoSim) -> Result<(), ConfigError> {
        if sim.data().site_xpos().is_empty() || sim.init_qvel().len() < 3 {
            return Err(ConfigError::new("xml_file", "InvertedDoublePendulum needs a model with a tip site and three joints"));
        }
        Ok(())
    }

    fn observation(&self, sim: &MujocoSim) -> Vec<f64> {
        let data = sim.data();
        let qpos = data.qpos();
        let mut obs = vec![qpos[0]];
        obs.extend(qpos[1..].iter().map(|q| q.sin()));
        obs.extend(qpos[1..].iter().map(|q| q.cos()));
        obs.extend(clip(data.qvel(), 10.0));
        obs.push(data.qfrc_constraint()[0].clamp(-10.0, 10.0));
        obs
    }

    fn initial_state(&self, sim: &mut MujocoSim) -> (Vec<f64>, Vec<f64>) {
        sim.perturbed_init_state(self.reset_noise_scale, VelocityNoise::Normal)
    }

    fn step(&self, sim: &mut MujocoSim, action: &[f64]) -> Result<Scored, EnvError> {
        sim.do_simulation(action)?;
        let [x, _, y] = sim.data().site_xpos()[0];
        let terminated = y <= 1.0;
        let qvel = sim.data().qvel();
        let (v1, v2) = (qvel[1], qvel[2]);
        let dist_penalty = 0.01 * x * x + (y - 2.0) * (y - 2.0);
        let vel_penalty = 1e-3 * v1 * v1 + 5e-3 * v2 * v2;
        let alive = if terminated { 0.0 } else { self.healthy_reward };
        Ok(Scored {
            reward: alive - dist_penalty - vel_penalty,
            terminated,
            info: vec![("reward_survive".into(), alive), ("distance_penalty".into(), -dist_penalty), ("velocity_penalty".into(), -vel_penalty)],
        })
    }
}
