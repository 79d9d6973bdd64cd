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

use super::native::{Native, Scored, Task};
use super::parse_options;
use super::sim::{model_path, squared_norm, MujocoSim, VelocityNoise};

/// A body given by index or by name, as Gymnasium's `main_body: int | str`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(untagged)]
pub enum BodyRef {
    /// Body id.
    Index(usize),
    /// Body name.
    Name(String),
}

/// Options of Ant-v5 (`[env_options]`), Gymnasium's keyword arguments and defaults.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AntOptions {
    /// Model file. Default `ant.xml`.
    pub xml_file: String,
    /// Default 5.
    pub frame_skip: usize,
    /// Default 1000.
    pub max_episode_steps: u32,
    /// Default 1.
    pub forward_reward_weight: f64,
    /// Default 0.5.
    pub ctrl_cost_weight: f64,
    /// Default 5e-4.
    pub contact_cost_weight: f64,
    /// Default 1.
    pub healthy_reward: f64,
    /// Body whose x-y position measures progress. Default 1 (the torso).
    pub main_body: BodyRef,
    /// Default true.
    pub terminate_when_unhealthy: bool,
    /// Closed range of the torso height. Default (0.2, 1.0).
    pub healthy_z_range: (f64, f64),
    /// Clip of each contact force component. Default (-1, 1).
    pub contact_force_range: (f64, f64),
    /// Default 0.1.
    pub reset_noise_scale: f64,
    /// Append the clipped contact forces of every body but the world. Default true.
    pub include_cfrc_ext_in_observation: bool,
}

impl Default for AntOptions {
    fn default() -> Self {
        Self {
            xml_file: "ant.xml".into(),
            frame_skip: 5,
            max_episode_steps: 1000,
            forward_reward_weight: 1.0,
            ctrl_cost_weight: 0.5,
            contact_cost_weight: 5e-4,
            healthy_reward: 1.0,
            main_body: BodyRef::Index(1),
            terminate_when_unhealthy: true,
            healthy_z_range: (0.2, 1.0),
            contact_force_range: (-1.0, 1.0),
            reset_noise_scale: 0.1,
            include_cfrc_ext_in_observation: true,
        }
    }
}

/// The Ant-v5 task.
pub struct Ant {
    options: AntOptions,
    main_body: usize,
}

impl Ant {
    /// Builds the env from `[env_options]`.
    pub fn env(options: &toml::Table) -> Result<Native<Self>, ConfigError> {
        let options = parse_options(AntOptions::default(), options)?;
        let sim = MujocoSim::load("Ant-v5", &model_path(&options.xml_file)?, options.frame_skip, options.max_episode_steps)?;
        let nbody = sim.data().xpos().len();
        let main_body = match &options.main_body {
            BodyRef::Index(i) if *i < nbody => *i,
            BodyRef::Index(i) => return Err(ConfigError::new("main_body", format!("body {i} does not exist; the model has {nbody} bodies"))),
            BodyRef::Name(name) => sim.try_body_id(name).ok_or_else(|| ConfigError::new("main_body", format!("the model has no body `{name}`")))?,
        };
        Ok(Native::new(Self { options, main_body }, sim))
    }

    fn contact_forces<'a>(&self, sim: &'a MujocoSim) -> impl Iterator<Item = f64> + 'a {
        let (lo, hi) = self.options.contact_force_range;
        sim.data().cfrc_ext().iter().flatten().map(move |f| f.clamp(lo, hi))
    }

    fn is_healthy(&self, sim: &MujocoSim) -> bool {
        let (qpos, qvel) = (sim.data().qpos(), sim.data().qvel());
        let (min_z, max_z) = self.options.healthy_z_range;
        qpos.iter().chain(qvel).all(|v| v.is_finite()) && min_z <= qpos[2] && qpos[2] <= max_z
    }

    fn main_body_xy(&self, sim: &MujocoSim) -> [f64; 2] {
        let p = sim.data().xpos()[self.main_body];
        [p[0], p[1]]
    }
}

impl Task for Ant {
    fn observation(&self, sim: &MujocoSim) -> Vec<f64> {
        let data = sim.data();
        let mut obs: Vec<f64> = data.qpos()[2..].iter().chain(data.qvel()).copied().collect();
        if self.options.include_cfrc_ext_in_observation {
            obs.extend(self.contact_forces(sim).skip(6));
        }
        obs
    }

    fn initial_state(&self, sim: &mut MujocoSim) -> (Vec<f64>, Vec<f64>) {
        sim.perturbed_init_state(self.options.reset_noise_scale, VelocityNoise::Normal)
    }

    fn step(&self, sim: &mut MujocoSim, action: &[f64]) -> Result<Scored, EnvError> {
        let before = self.main_body_xy(sim);
        sim.do_simulation(action)?;
        let after = self.main_body_xy(sim);
        let dt = sim.dt();
        let (x_velocity, y_velocity) = ((after[0] - before[0]) / dt, (after[1] - before[1]) / dt);
        let o = &self.options;
        let healthy = self.is_healthy(sim);
        let forward = x_velocity * o.forward_reward_weight;
        let survive = if healthy { o.healthy_reward } else { 0.0 };
        let ctrl_cost = o.ctrl_cost_weight * squared_norm(action);
        let contact_cost = o.contact_cost_weight * self.contact_forces(sim).map(|f| f * f).sum::<f64>();
        let qpos = sim.data().qpos();
        let (x, y) = (qpos[0], qpos[1]);
        Ok(Scored {
            reward: forward + survive - ctrl_cost - contact_cost,
            terminated: !healthy && o.terminate_when_unhealthy,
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
