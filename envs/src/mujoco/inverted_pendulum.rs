//! InvertedPendulum-v5 (Gymnasium 1.4.0's `inverted_pendulum_v5.py`): balance a pole on a cart.
//!
//! ```text
//! obs        = [qpos, qvel]
//! terminated = any obs entry non-finite or |qpos[1]| > 0.2
//! reward     = 1 while not terminated, 0 on the terminal step
//! ```
//!
//! Reset: `qpos0`, `qvel0` plus uniform noise in `±reset_noise_scale`.

use d2q_framework::EnvError;
use serde::{Deserialize, Serialize};

use super::native::{Scored, Task};
use super::render::DefaultCamera;
use super::shared_options::SimOptions;
use super::sim::{MujocoSim, VelocityNoise};

/// The InvertedPendulum-v5 task; its fields are its `[env_options]` beside [`SimOptions`].
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct InvertedPendulum {
    /// Scale of the uniform noise on the initial state.
    pub reset_noise_scale: f64,
}

impl Task for InvertedPendulum {
    fn default_camera(_id: &str) -> DefaultCamera {
        DefaultCamera { distance: Some(2.04), ..DefaultCamera::default() }
    }

    fn defaults(_id: &str) -> (SimOptions, Self) {
        (SimOptions::new("inverted_pendulum.xml", 2, 1000), Self { reset_noise_scale: 0.01 })
    }

    fn observation(&self, sim: &MujocoSim) -> Vec<f64> {
        let data = sim.data();
        data.qpos().iter().chain(data.qvel()).copied().collect()
    }

    fn initial_state(&self, sim: &mut MujocoSim) -> (Vec<f64>, Vec<f64>) {
        sim.perturbed_init_state(self.reset_noise_scale, VelocityNoise::Uniform)
    }

    fn step(&self, sim: &mut MujocoSim, action: &[f64]) -> Result<Scored, EnvError> {
        sim.do_simulation(action)?;
        let (qpos, qvel) = (sim.data().qpos(), sim.data().qvel());
        let terminated = !qpos.iter().chain(qvel).all(|v| v.is_finite()) || qpos[1].abs() > 0.2;
        let reward = if terminated { 0.0 } else { 1.0 };
        Ok(Scored { reward, terminated, info: vec![("reward_survive".into(), reward)] })
    }
}
