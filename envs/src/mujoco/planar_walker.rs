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

use d2q_framework::EnvError;
use serde::{Deserialize, Serialize};

use super::native::{Scored, Task};
use super::render::DefaultCamera;
use super::shared_options::{HealthOptions, LocomotionOptions, SimOptions};
use super::sim::{clip, MujocoSim, VelocityNoise};

/// Which of the two walkers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Walker {
    /// Hopper-v5: one leg, 3 actuators, 11-dim observations.
    #[default]
    Hopper,
    /// Walker2d-v5: two legs, 6 actuators, 17-dim observations.
    Walker2d,
}

impl Walker {
    fn of(id: &str) -> Self {
        if id == "Hopper-v5" {
            Self::Hopper
        } else {
            Self::Walker2d
        }
    }
}

/// The Hopper-v5 and Walker2d-v5 tasks; its fields are their `[env_options]` beside
/// [`SimOptions`], named as Gymnasium's keyword arguments (the defaults differ between the two).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PlanarWalker {
    /// `forward_reward_weight`, `ctrl_cost_weight`, `reset_noise_scale`.
    #[serde(flatten)]
    pub locomotion: LocomotionOptions,
    /// `healthy_reward`, `terminate_when_unhealthy`, `healthy_z_range` (open).
    #[serde(flatten)]
    pub health: HealthOptions,
    /// Hopper only: open range for `[qpos, qvel][2:]`.
    pub healthy_state_range: (f64, f64),
    /// Open range of the torso angle.
    pub healthy_angle_range: (f64, f64),
    /// Which walker, from the task's id.
    #[serde(skip)]
    walker: Walker,
}

fn inside((low, high): (f64, f64), v: f64) -> bool {
    low < v && v < high
}

impl PlanarWalker {
    fn is_healthy(&self, sim: &MujocoSim) -> bool {
        let (qpos, qvel) = (sim.data().qpos(), sim.data().qvel());
        let (z, angle) = (qpos[1], qpos[2]);
        let state_ok = match self.walker {
            Walker::Hopper => qpos[2..].iter().chain(qvel).all(|&v| inside(self.healthy_state_range, v)),
            Walker::Walker2d => true,
        };
        state_ok && inside(self.health.healthy_z_range, z) && inside(self.healthy_angle_range, angle)
    }
}

impl Task for PlanarWalker {
    fn default_camera(id: &str) -> DefaultCamera {
        DefaultCamera { distance: Some(if Walker::of(id) == Walker::Hopper { 3.0 } else { 4.0 }), lookat: Some([0.0, 0.0, 1.15]), elevation: Some(-20.0) }
    }

    fn defaults(id: &str) -> (SimOptions, Self) {
        let walker = Walker::of(id);
        let hopper = walker == Walker::Hopper;
        let task = Self {
            locomotion: LocomotionOptions { forward_reward_weight: 1.0, ctrl_cost_weight: 1e-3, reset_noise_scale: 5e-3 },
            health: HealthOptions {
                healthy_reward: 1.0,
                terminate_when_unhealthy: true,
                healthy_z_range: if hopper { (0.7, f64::INFINITY) } else { (0.8, 2.0) },
            },
            healthy_state_range: (-100.0, 100.0),
            healthy_angle_range: if hopper { (-0.2, 0.2) } else { (-1.0, 1.0) },
            walker,
        };
        (SimOptions::new(if hopper { "hopper.xml" } else { "walker2d_v5.xml" }, 4, 1000), task)
    }

    fn attach(&mut self, sim: &MujocoSim) -> Result<(), d2q_framework::ConfigError> {
        self.walker = Walker::of(sim.id());
        Ok(())
    }

    fn observation(&self, sim: &MujocoSim) -> Vec<f64> {
        let data = sim.data();
        data.qpos()[1..].iter().copied().chain(clip(data.qvel(), 10.0)).collect()
    }

    fn initial_state(&self, sim: &mut MujocoSim) -> (Vec<f64>, Vec<f64>) {
        sim.perturbed_init_state(self.locomotion.reset_noise_scale, VelocityNoise::Uniform)
    }

    fn step(&self, sim: &mut MujocoSim, action: &[f64]) -> Result<Scored, EnvError> {
        let (x_position, x_velocity) = sim.advance_along_x(action)?;
        let healthy = self.is_healthy(sim);
        let forward = self.locomotion.forward_reward(x_velocity);
        let survive = self.health.survive_reward(healthy);
        let ctrl_cost = self.locomotion.ctrl_cost(action);
        let z_distance = sim.data().qpos()[1] - sim.init_qpos()[1];
        Ok(Scored {
            reward: forward + survive - ctrl_cost,
            terminated: self.health.terminated(healthy),
            info: vec![
                ("x_position".into(), x_position),
                ("z_distance_from_origin".into(), z_distance),
                ("x_velocity".into(), x_velocity),
                ("reward_forward".into(), forward),
                ("reward_ctrl".into(), -ctrl_cost),
                ("reward_survive".into(), survive),
            ],
        })
    }
}
