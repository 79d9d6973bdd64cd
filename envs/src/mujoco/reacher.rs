//! Reacher-v5 (Gymnasium 1.4.0's `reacher_v5.py`): a two-link arm reaching a random target;
//! 50-step episodes, no termination.
//!
//! ```text
//! obs    = [cos(qpos[:2]), sin(qpos[:2]), qpos[2:], qvel[:2], (fingertip - target)[:2]]
//! reward = -reward_dist_weight * |fingertip - target| - reward_control_weight * |a|^2
//! ```
//!
//! Positions are the bodies' frames (`xpos`), taken after the step (v5; v4 took them before).
//! Reset: `qpos0 + U(±0.1)`, the target drawn uniform in `[-0.2, 0.2]^2` until inside the disc of
//! radius 0.2, `qvel0 + U(±0.005)` with the target's velocity zeroed.

use d2q_framework::{ConfigError, EnvError};
use serde::{Deserialize, Serialize};

use super::native::{Scored, Task};
use super::render::DefaultCamera;
use super::shared_options::SimOptions;
use super::sim::{squared_norm, MujocoSim};

/// The Reacher-v5 task; its fields are its `[env_options]` beside [`SimOptions`].
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Reacher {
    /// Weight of the fingertip's distance to the target in the cost.
    pub reward_dist_weight: f64,
    /// Weight of `|a|^2` in the cost.
    pub reward_control_weight: f64,
    /// Body ids, read from the model.
    #[serde(skip)]
    fingertip: usize,
    #[serde(skip)]
    target: usize,
}

impl Reacher {
    /// `fingertip - target`, from the bodies' frames.
    fn to_target(&self, sim: &MujocoSim) -> [f64; 3] {
        let xpos = sim.data().xpos();
        let (f, t) = (xpos[self.fingertip], xpos[self.target]);
        [f[0] - t[0], f[1] - t[1], f[2] - t[2]]
    }
}

impl Task for Reacher {
    fn default_camera(_id: &str) -> DefaultCamera {
        DefaultCamera::default()
    }

    fn defaults(_id: &str) -> (SimOptions, Self) {
        (SimOptions::new("reacher.xml", 2, 50), Self { reward_dist_weight: 1.0, reward_control_weight: 1.0, fingertip: 0, target: 0 })
    }

    fn attach(&mut self, sim: &MujocoSim) -> Result<(), ConfigError> {
        (self.fingertip, self.target) = (sim.body_id("fingertip")?, sim.body_id("target")?);
        if sim.init_qpos().len() < 4 || sim.init_qvel().len() < 2 {
            return Err(ConfigError::new("xml_file", "Reacher needs a model with two arm joints and two target joints"));
        }
        Ok(())
    }

    fn observation(&self, sim: &MujocoSim) -> Vec<f64> {
        let (qpos, qvel) = (sim.data().qpos(), sim.data().qvel());
        let v = self.to_target(sim);
        let mut obs: Vec<f64> = qpos[..2].iter().map(|q| q.cos()).chain(qpos[..2].iter().map(|q| q.sin())).collect();
        obs.extend(&qpos[2..]);
        obs.extend(&qvel[..2]);
        obs.extend(&v[..2]);
        obs
    }

    fn initial_state(&self, sim: &mut MujocoSim) -> (Vec<f64>, Vec<f64>) {
        let (nq, nv) = (sim.init_qpos().len(), sim.init_qvel().len());
        let mut qpos: Vec<f64> = sim.uniform(-0.1, 0.1, nq).iter().zip(sim.init_qpos()).map(|(n, q)| n + q).collect();
        let goal = loop {
            let g = sim.uniform(-0.2, 0.2, 2);
            if (g[0] * g[0] + g[1] * g[1]).sqrt() < 0.2 {
                break g;
            }
        };
        qpos[nq - 2..].copy_from_slice(&goal);
        let mut qvel: Vec<f64> = sim.uniform(-0.005, 0.005, nv).iter().zip(sim.init_qvel()).map(|(n, v)| v + n).collect();
        qvel[nv - 2..].fill(0.0);
        (qpos, qvel)
    }

    fn step(&self, sim: &mut MujocoSim, action: &[f64]) -> Result<Scored, EnvError> {
        sim.do_simulation(action)?;
        let v = self.to_target(sim);
        let reward_dist = -(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt() * self.reward_dist_weight;
        let reward_ctrl = -squared_norm(action) * self.reward_control_weight;
        Ok(Scored {
            reward: reward_dist + reward_ctrl,
            terminated: false,
            info: vec![("reward_dist".into(), reward_dist), ("reward_ctrl".into(), reward_ctrl)],
        })
    }
}
