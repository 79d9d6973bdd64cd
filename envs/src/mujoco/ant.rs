//! Ant-v5 (Gymnasium 1.4.0's `ant_v5.py`): a quadruped rewarded for speed along x, with
//! contact forces in its observation and cost.
//!
//! ```text
//! obs    = [qpos[2:], qvel, clip(cfrc_ext[1:], lo, hi)]    (x, y excluded; 13 + 14 + 13*6 = 105)
//! reward = forward_reward_weight * dx/dt + healthy_reward * is_healthy
//!          - ctrl_cost_weight * |a|^2 - contact_cost_weight * |clip(cfrc_ext, lo, hi)|^2
//! healthy = every entry of [qpos, qvel] finite and min_z <= qpos[2] <= max_z   (closed range)
//! ```
//!
//! Forward progress is measured on the `main_body` (body 1, the torso) position `xpos`, before
//! and after the step. The contact cost sums over every body, the world body included;
//! `cfrc_ext` is current because each step ends with `mj_rnePostConstraint`.
//! Reset: `qpos0 + U(±reset_noise_scale)`, `qvel0 + reset_noise_scale * N(0, 1)`.

use d2q_framework::{ConfigError, EnvError};
use serde::{Deserialize, Serialize};

use super::native::{Scored, Task};
use super::render::DefaultCamera;
use super::shared_options::{HealthOptions, LocomotionOptions, SimOptions};
use super::sim::{MujocoSim, VelocityNoise};

/// A body given by index or by name, as Gymnasium's `main_body: int | str`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(untagged)]
pub enum BodyRef {
    /// Body id.
    Index(usize),
    /// Body name.
    Name(String),
}

/// The Ant-v5 task; its fields are its `[env_options]` beside [`SimOptions`].
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Ant {
    /// `forward_reward_weight`, `ctrl_cost_weight`, `reset_noise_scale`.
    #[serde(flatten)]
    pub locomotion: LocomotionOptions,
    /// `healthy_reward`, `terminate_when_unhealthy`, `healthy_z_range` (closed).
    #[serde(flatten)]
    pub health: HealthOptions,
    /// Weight of the clipped contact forces' `|f|^2` in the cost.
    pub contact_cost_weight: f64,
    /// Clip of each contact force component.
    pub contact_force_range: (f64, f64),
    /// Append the clipped contact forces of every body but the world to the observation.
    pub include_cfrc_ext_in_observation: bool,
    /// Body whose x-y position measures progress.
    pub main_body: BodyRef,
    /// `main_body`'s id in the model.
    #[serde(skip)]
    main_body_id: usize,
}

impl Ant {
    fn contact_forces<'a>(&self, sim: &'a MujocoSim) -> impl Iterator<Item = f64> + 'a {
        let (lo, hi) = self.contact_force_range;
        sim.data().cfrc_ext().iter().flatten().map(move |f| f.clamp(lo, hi))
    }

    fn is_healthy(&self, sim: &MujocoSim) -> bool {
        let (qpos, qvel) = (sim.data().qpos(), sim.data().qvel());
        let (min_z, max_z) = self.health.healthy_z_range;
        qpos.iter().chain(qvel).all(|v| v.is_finite()) && min_z <= qpos[2] && qpos[2] <= max_z
    }

    fn main_body_xy(&self, sim: &MujocoSim) -> [f64; 2] {
        let p = sim.data().xpos()[self.main_body_id];
        [p[0], p[1]]
    }
}

impl Task for Ant {
    fn default_camera(_id: &str) -> DefaultCamera {
        DefaultCamera { distance: Some(4.0), ..DefaultCamera::default() }
    }

    fn defaults(_id: &str) -> (SimOptions, Self) {
        let ant = Self {
            locomotion: LocomotionOptions { forward_reward_weight: 1.0, ctrl_cost_weight: 0.5, reset_noise_scale: 0.1 },
            health: HealthOptions { healthy_reward: 1.0, terminate_when_unhealthy: true, healthy_z_range: (0.2, 1.0) },
            contact_cost_weight: 5e-4,
            contact_force_range: (-1.0, 1.0),
            include_cfrc_ext_in_observation: true,
            main_body: BodyRef::Index(1),
            main_body_id: 1,
        };
        (SimOptions::new("ant.xml", 5, 1000), ant)
    }

    fn attach(&mut self, sim: &MujocoSim) -> Result<(), ConfigError> {
        let nbody = sim.data().xpos().len();
        self.main_body_id = match &self.main_body {
            BodyRef::Index(i) if *i < nbody => *i,
            BodyRef::Index(i) => return Err(ConfigError::new("main_body", format!("body {i} does not exist; the model has {nbody} bodies"))),
            BodyRef::Name(name) => sim.try_body_id(name).ok_or_else(|| ConfigError::new("main_body", format!("the model has no body `{name}`")))?,
        };
        Ok(())
    }

    fn observation(&self, sim: &MujocoSim) -> Vec<f64> {
        let data = sim.data();
        let mut obs: Vec<f64> = data.qpos()[2..].iter().chain(data.qvel()).copied().collect();
        if self.include_cfrc_ext_in_observation {
            obs.extend(self.contact_forces(sim).skip(6));
        }
        obs
    }

    fn initial_state(&self, sim: &mut MujocoSim) -> (Vec<f64>, Vec<f64>) {
        sim.perturbed_init_state(self.locomotion.reset_noise_scale, VelocityNoise::Normal)
    }

    fn step(&self, sim: &mut MujocoSim, action: &[f64]) -> Result<Scored, EnvError> {
        let before = self.main_body_xy(sim);
        sim.do_simulation(action)?;
        let after = self.main_body_xy(sim);
        let dt = sim.dt();
        let (x_velocity, y_velocity) = ((after[0] - before[0]) / dt, (after[1] - before[1]) / dt);
        let healthy = self.is_healthy(sim);
        let forward = self.locomotion.forward_reward(x_velocity);
        let survive = self.health.survive_reward(healthy);
        let ctrl_cost = self.locomotion.ctrl_cost(action);
        let contact_cost = self.contact_cost_weight * self.contact_forces(sim).map(|f| f * f).sum::<f64>();
        let qpos = sim.data().qpos();
        let (x, y) = (qpos[0], qpos[1]);
        Ok(Scored {
            reward: forward + survive - ctrl_cost - contact_cost,
            terminated: self.health.terminated(healthy),
            info: vec![
                ("x_position".into(), x),
                ("y_position".into(), y),
                ("distance_from_origin".into(), (x * x + y * y).sqrt()),
                ("x_velocity".into(), x_velocity),
                ("y_velocity".into(), y_velocity),
                ("reward_forward".into(), forward),
                ("reward_ctrl".into(), -ctrl_cost),
                ("reward_contact".into(), -contact_cost),
                ("reward_survive".into(), survive),
            ],
        })
    }
}
