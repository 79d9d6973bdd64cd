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

use super::native::{Native, Scored, Task};
use super::parse_options;
use super::sim::{model_path, squared_norm, MujocoSim};

/// Options of Reacher-v5 (`[env_options]`), Gymnasium's keyword arguments and defaults.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReacherOptions {
    /// Model file. Default `reacher.xml`.
    pub xml_file: String,
    /// Default 2.
    pub frame_skip: usize,
    /// Default 50.
    pub max_episode_steps: u32,
    /// Default 1.
    pub reward_dist_weight: f64,
    /// Default 1.
    pub reward_control_weight: f64,
}

impl Default for ReacherOptions {
    fn default() -> Self {
        Self { xml_file: "reacher.xml".into(), frame_skip: 2, max_episode_steps: 50, reward_dist_weight: 1.0, reward_control_weight: 1.0 }
    }
}

/// The Reacher-v5 task.
pub struct Reacher {
    options: ReacherOptions,
    fingertip: usize,
    target: usize,
}

impl Reacher {
    /// Builds the env from `[env_options]`.
    pub fn env(options: &toml::Table) -> Result<Native<Self>, ConfigError> {
        let options = parse_options(ReacherOptions::default(), options)?;
        let sim = MujocoSim::load("Reacher-v5", &model_path(&options.xml_file)?, options.frame_skip, options.max_episode_steps)?;
        let (fingertip, target) = (sim.body_id("fingertip")?, sim.body_id("target")?);
        if sim.init_qpos().len() < 4 || sim.init_qvel().len() < 2 {
            return Err(ConfigError::new("xml_file", "Reacher needs a model with two arm joints and two target joints"));
        }
        Ok(Native::new(Self { options, fingertip, target }, sim))
    }

    /// `fingertip - target`, from the bodies' frames.
    fn to_target(&self, sim: &MujocoSim) -> [f64; 3] {
        let xpos = sim.data().xpos();
        let (f, t) = (xpos[self.fingertip], xpos[self.target]);
        [f[0] - t[0], f[1] - t[1], f[2] - t[2]]
    }
}

impl Task for Reacher {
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
        let reward_dist = -(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt() * self.options.reward_dist_weight;
        let reward_ctrl = -squared_norm(action) * self.options.reward_control_weight;
        Ok(Scored {
            reward: reward_dist + reward_ctrl,
            terminated: false,
            info: vec![("reward_dist".into(), reward_dist), ("reward_ctrl".into(), reward_ctrl)],
        })
    }
}
