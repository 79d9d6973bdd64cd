//! HalfCheetah-v5 (Gymnasium 1.4.0's `half_cheetah_v5.py`): a planar cheetah rewarded for
//! forward speed; it never terminates.
//!
//! ```text
//! obs    = [qpos[1:], qvel]                               (no velocity clipping)
//! reward = forward_reward_weight * dx/dt - ctrl_cost_weight * |a|^2
//! ```
//!
//! Reset: `qpos0 + U(±reset_noise_scale)`, `qvel0 + reset_noise_scale * N(0, 1)`.

use d2q_framework::EnvError;
use serde::{Deserialize, Serialize};

use super::native::{Scored, Task};
use super::render::DefaultCamera;
use super::shared_options::{LocomotionOptions, SimOptions};
use super::sim::{MujocoSim, VelocityNoise};

/// The HalfCheetah-v5 task; its fields are its `[env_options]` beside [`SimOptions`].
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct HalfCheetah {
    /// `forward_reward_weight`, `ctrl_cost_weight`, `reset_noise_scale`.
    #[serde(flatten)]
    pub locomotion: LocomotionOptions,
}

impl Task for HalfCheetah {
    fn default_camera(_id: &str) -> DefaultCamera {
        DefaultCamera { distance: Some(4.0), ..DefaultCamera::default() }
    }

    fn defaults(_id: &str) -> (SimOptions, Self) {
        let locomotion = LocomotionOptions { forward_reward_weight: 1.0, ctrl_cost_weight: 0.1, reset_noise_scale: 0.1 };
        (SimOptions::new("half_cheetah.xml", 5, 1000), Self { locomotion })
    }

    fn observation(&self, sim: &MujocoSim) -> Vec<f64> {
        let data = sim.data();
        data.qpos()[1..].iter().chain(data.qvel()).copied().collect()
    }

    fn initial_state(&self, sim: &mut MujocoSim) -> (Vec<f64>, Vec<f64>) {
        sim.perturbed_init_state(self.locomotion.reset_noise_scale, VelocityNoise::Normal)
    }

    fn step(&self, sim: &mut MujocoSim, action: &[f64]) -> Result<Scored, EnvError> {
        let (x_position, x_velocity) = sim.advance_along_x(action)?;
        let forward = self.locomotion.forward_reward(x_velocity);
        let ctrl_cost = self.locomotion.ctrl_cost(action);
        Ok(Scored {
            reward: forward - ctrl_cost,
            terminated: false,
            info: vec![
                ("x_position".into(), x_position),
                ("x_velocity".into(), x_velocity),
                ("reward_forward".into(), forward),
                ("reward_ctrl".into(), -ctrl_cost),
            ],
        })
    }
}
