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

use d2q_framework::{BoxSpace, ConfigError, Env, EnvError, Step};
use serde::{Deserialize, Serialize};

use super::sim::{model_path, squared_norm, MujocoSim, VelocityNoise};
use super::{parse_options, MujocoTask};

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
    sim: MujocoSim,
    main_body: usize,
    observation_space: BoxSpace,
}

impl Ant {
    /// Builds the task from `[env_options]`.
    pub fn new(options: &toml::Table) -> Result<Self, ConfigError> {
        let options = parse_options(AntOptions::default(), options)?;
        let sim = MujocoSim::load("Ant-v5", &model_path(&options.xml_file)?, options.frame_skip, options.max_episode_steps)?;
        let nbody = sim.data().xpos().len();
        let main_body = match &options.main_body {
            BodyRef::Index(i) if *i < nbody => *i,
            BodyRef::Index(i) => return Err(ConfigError::new("main_body", format!("body {i} does not exist; the model has {nbody} bodies"))),
            BodyRef::Name(name) => sim.try_body_id(name).ok_or_else(|| ConfigError::new("main_body", format!("the model has no body `{name}`")))?,
        };
        let contact_dim = if options.include_cfrc_ext_in_observation { (nbody - 1) * 6 } else { 0 };
        let obs_dim = sim.init_qpos().len() - 2 + sim.init_qvel().len() + contact_dim;
        Ok(Self { options, sim, main_body, observation_space: BoxSpace::uniform(obs_dim, f64::NEG_INFINITY, f64::INFINITY) })
    }

    fn contact_forces(&self) -> impl Iterator<Item = f64> + '_ {
        let (lo, hi) = self.options.contact_force_range;
        self.sim.data().cfrc_ext().iter().flatten().map(move |f| f.clamp(lo, hi))
    }

    fn observation(&self) -> Vec<f64> {
        let data = self.sim.data();
        let mut obs: Vec<f64> = data.qpos()[2..].iter().chain(data.qvel()).copied().collect();
        if self.options.include_cfrc_ext_in_observation {
            obs.extend(self.contact_forces().skip(6));
        }
        obs
    }

    fn is_healthy(&self) -> bool {
        let (qpos, qvel) = (self.sim.data().qpos(), self.sim.data().qvel());
        let (min_z, max_z) = self.options.healthy_z_range;
        qpos.iter().chain(qvel).all(|v| v.is_finite()) && min_z <= qpos[2] && qpos[2] <= max_z
    }

    fn main_body_xy(&self) -> [f64; 2] {
        let p = self.sim.data().xpos()[self.main_body];
        [p[0], p[1]]
    }
}

impl Env for Ant {
    fn id(&self) -> &str {
        "Ant-v5"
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
        let before = self.main_body_xy();
        self.sim.do_simulation(action)?;
        let after = self.main_body_xy();
        let dt = self.sim.dt();
        let (x_velocity, y_velocity) = ((after[0] - before[0]) / dt, (after[1] - before[1]) / dt);
        let o = &self.options;
        let healthy = self.is_healthy();
        let forward = x_velocity * o.forward_reward_weight;
        let survive = if healthy { o.healthy_reward } else { 0.0 };
        let ctrl_cost = o.ctrl_cost_weight * squared_norm(action);
        let contact_cost = o.contact_cost_weight * self.contact_forces().map(|f| f * f).sum::<f64>();
        let qpos = self.sim.data().qpos();
        let (x, y) = (qpos[0], qpos[1]);
        Ok(Step {
            obs: self.observation(),
            reward: forward + survive - ctrl_cost - contact_cost,
            terminated: !healthy && o.terminate_when_unhealthy,
            truncated: self.sim.truncated(),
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

impl MujocoTask for Ant {
    fn sim(&self) -> &MujocoSim {
        &self.sim
    }

    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Vec<f64> {
        self.sim.set_state(qpos, qvel);
        self.observation()
    }
}
