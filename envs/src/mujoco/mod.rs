//! Native MuJoCo tasks, step for step as Gymnasium 1.4.0's v5 environments: the seven tasks of
//! the D2Q paper (HalfCheetah, Hopper, Walker2d, Ant, Reacher, InvertedPendulum,
//! InvertedDoublePendulum). The paper used the v2 tasks, which need the unmaintained mujoco-py;
//! v5 is their maintained successor.
//!
//! Each task reads Gymnasium's own model file from the venv's `gymnasium/envs/mujoco/assets`
//! (or a user's file through `[env_options] xml_file`, or `xml` for short), and takes Gymnasium's keyword arguments
//! as `[env_options]`, plus `max_episode_steps`.

pub mod ant;
pub mod half_cheetah;
pub mod inverted_double_pendulum;
pub mod inverted_pendulum;
pub mod native;
pub mod planar_walker;
pub mod reacher;
pub mod render;
pub mod shared_options;
pub mod sim;

use d2q_framework::config::parse_over;
use d2q_framework::{ConfigError, Env, EnvPlugin};
use serde::de::DeserializeOwned;
use serde::Serialize;

pub use native::{Native, Scored, Task};
pub use sim::MujocoSim;

/// A native MuJoCo task: an [`Env`] whose physical state can be set, for parity tests against
/// Gymnasium and for users who start episodes from chosen states.
pub trait MujocoTask: Env {
    /// The simulation.
    fn sim(&self) -> &MujocoSim;
    /// Gymnasium's `set_state(qpos, qvel)` (then `mj_forward`); returns the observation there.
    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Vec<f64>;
}

/// The names of the native MuJoCo tasks.
pub const TASKS: [&str; 7] = ["Ant-v5", "HalfCheetah-v5", "Hopper-v5", "InvertedDoublePendulum-v5", "InvertedPendulum-v5", "Reacher-v5", "Walker2d-v5"];

/// Builds a native MuJoCo task by name, as a [`MujocoTask`].
pub fn make(name: &str, options: &toml::Table) -> Result<Box<dyn MujocoTask>, ConfigError> {
    Ok(match name {
        "Hopper-v5" => Box::new(Native::<planar_walker::PlanarWalker>::build("Hopper-v5", options)?),
        "Walker2d-v5" => Box::new(Native::<planar_walker::PlanarWalker>::build("Walker2d-v5", options)?),
        "HalfCheetah-v5" => Box::new(Native::<half_cheetah::HalfCheetah>::build("HalfCheetah-v5", options)?),
        "Ant-v5" => Box::new(Native::<ant::Ant>::build("Ant-v5", options)?),
        "Reacher-v5" => Box::new(Native::<reacher::Reacher>::build("Reacher-v5", options)?),
        "InvertedPendulum-v5" => Box::new(Native::<inverted_pendulum::InvertedPendulum>::build("InvertedPendulum-v5", options)?),
        "InvertedDoublePendulum-v5" => Box::new(Native::<inverted_double_pendulum::InvertedDoublePendulum>::build("InvertedDoublePendulum-v5", options)?),
        other => return Err(ConfigError::new("env", format!("`{other}` is not a native MuJoCo task; known: {}", TASKS.join(", ")))),
    })
}

/// The task's options: its `defaults` with the user's `[env_options]` on top; unknown keys,
/// wrong types and bad numbers ([`crate::option_checks`]) are errors naming the key. `xml` is accepted as a short name for `xml_file`.
fn parse_options<T: Serialize + DeserializeOwned>(defaults: &T, options: &toml::Table) -> Result<T, ConfigError> {
    let options: toml::Table = options.iter().map(|(key, value)| (if key == "xml" { "xml_file" } else { key.as_str() }.to_owned(), value.clone())).collect();
    let parsed = parse_over(defaults, &options)?;
    crate::option_checks::check_options(&d2q_framework::config::to_table(&parsed))?;
    Ok(parsed)
}

fn build(name: &str, options: &toml::Table) -> Result<Box<dyn Env>, ConfigError> {
    Ok(make(name, options)?)
}

macro_rules! register {
    ($($name:literal: $description:literal),* $(,)?) => {
        $(d2q_framework::inventory::submit! { EnvPlugin { name: $name, description: $description, build } })*
    };
}

register! {
    "Ant-v5": "native MuJoCo Ant-v5 (Gymnasium 1.4.0 parity; 105-dim obs with contact forces, 8 actions)",
    "HalfCheetah-v5": "native MuJoCo HalfCheetah-v5 (Gymnasium 1.4.0 parity; 17-dim obs, 6 actions)",
    "Hopper-v5": "native MuJoCo Hopper-v5 (Gymnasium 1.4.0 parity; 11-dim obs, 3 actions)",
    "InvertedDoublePendulum-v5": "native MuJoCo InvertedDoublePendulum-v5 (Gymnasium 1.4.0 parity; 9-dim obs, 1 action)",
    "InvertedPendulum-v5": "native MuJoCo InvertedPendulum-v5 (Gymnasium 1.4.0 parity; 4-dim obs, 1 action)",
    "Reacher-v5": "native MuJoCo Reacher-v5 (Gymnasium 1.4.0 parity; 10-dim obs, 2 actions, 50 steps)",
    "Walker2d-v5": "native MuJoCo Walker2d-v5 (Gymnasium 1.4.0 parity; 17-dim obs, 6 actions)",
}

#[cfg(test)]
mod tests {
    use super::*;
    use d2q_framework::EnvError;

    fn options(text: &str) -> toml::Table {
        toml::from_str(text).unwrap()
    }

    #[test]
    fn every_task_builds_with_gymnasiums_dimensions() {
        let dims = [
            ("Ant-v5", 105, 8),
            ("HalfCheetah-v5", 17, 6),
            ("Hopper-v5", 11, 3),
            ("InvertedDoublePendulum-v5", 9, 1),
            ("InvertedPendulum-v5", 4, 1),
            ("Reacher-v5", 10, 2),
            ("Walker2d-v5", 17, 6),
        ];
        for (name, obs_dim, act_dim) in dims {
            let mut env = make(name, &toml::Table::new()).unwrap();
            assert_eq!((env.observation_space().dim(), env.action_space().dim()), (obs_dim, act_dim), "{name}");
            assert_eq!(env.reset(Some(0)).unwrap().len(), obs_dim, "{name}");
            assert!(env.action_space().is_bounded());
        }
    }

    #[test]
    fn mujoco_warnings_go_to_stderr_and_leave_no_log_file() {
        // Gymnasium's half_cheetah.xml sets `settotalmass`, which MuJoCo 3.17 warns about at every
        // load; its default handler would append the warning to MUJOCO_LOG.TXT here.
        let log = std::path::Path::new("MUJOCO_LOG.TXT");
        let size = || std::fs::metadata(log).map(|m| m.len()).ok();
        let before = size();
        make("HalfCheetah-v5", &toml::Table::new()).unwrap();
        assert_eq!(size(), before, "loading a model that warns wrote to {}", log.display());
    }

    #[test]
    fn bad_actions_are_errors_not_crashes() {
        let mut env = make("Hopper-v5", &toml::Table::new()).unwrap();
        assert!(matches!(env.step(&[0.0; 3]), Err(EnvError::NeedsReset { .. })), "step before reset");
        env.reset(Some(0)).unwrap();
        let err = env.step(&[0.0, 0.0]).unwrap_err();
        assert_eq!(err.to_string(), "Hopper-v5: action has 2 values, but the action space has 3");
        let err = env.step(&[0.0, f64::NAN, 0.0]).unwrap_err();
        assert_eq!(err.to_string(), "Hopper-v5: action[1] is NaN, actions must be finite numbers");
        assert!(env.step(&[0.1, 0.2, 0.3]).is_ok(), "the env still works after rejected actions");
    }

    #[test]
    fn bad_model_files_and_options_name_the_key() {
        let err = make("Hopper-v5", &options("xml_file = \"./no/such/model.xml\"")).err().unwrap();
        assert_eq!(err.path, "xml_file");
        assert!(err.message.contains("does not exist"), "{}", err.message);

        let dir = tempfile::tempdir().unwrap();
        let bad = dir.path().join("bad.xml");
        std::fs::write(&bad, "<mujoco><worldbody><body></mujoco>").unwrap();
        let err = make("Hopper-v5", &options(&format!("xml = \"{}\"", bad.display()))).err().unwrap();
        assert_eq!(err.path, "xml_file");
        assert!(err.message.starts_with("MuJoCo cannot load") && !err.message.contains('\n'), "{}", err.message);

        let err = make("Ant-v5", &options("healthy_z = [0.1, 2.0]")).err().unwrap();
        assert_eq!(err.path, "healthy_z");
        let err = make("Reacher-v5", &options("frame_skip = 0")).err().unwrap();
        assert_eq!(err.path, "frame_skip");
        let err = make("Ant-v5", &options("main_body = \"head\"")).err().unwrap();
        assert_eq!(err.path, "main_body");
    }

    #[test]
    fn a_users_own_model_file_is_used() {
        // Gymnasium's hopper with a longer time step: the same task, a different model.
        let assets = crate::venv::gymnasium_mujoco_assets().unwrap();
        let xml = std::fs::read_to_string(assets.join("hopper.xml")).unwrap().replace("timestep=\"0.002\"", "timestep=\"0.004\"");
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("my_hopper.xml");
        std::fs::write(&path, xml).unwrap();
        let default = make("Hopper-v5", &toml::Table::new()).unwrap();
        let custom = make("Hopper-v5", &options(&format!("xml_file = \"{}\"", path.display()))).unwrap();
        assert!((custom.sim().dt() - 2.0 * default.sim().dt()).abs() < 1e-12, "{} vs {}", custom.sim().dt(), default.sim().dt());
    }

    #[test]
    fn time_limits_truncate() {
        let mut env = make("Reacher-v5", &toml::Table::new()).unwrap();
        env.reset(Some(1)).unwrap();
        for t in 1..=50 {
            let step = env.step(&[0.0, 0.0]).unwrap();
            assert_eq!(step.truncated, t == 50, "step {t}");
            assert!(!step.terminated);
        }
        let mut env = make("HalfCheetah-v5", &options("max_episode_steps = 3")).unwrap();
        env.reset(Some(1)).unwrap();
        let truncated: Vec<bool> = (0..3).map(|_| env.step(&[0.0; 6]).unwrap().truncated).collect();
        assert_eq!(truncated, [false, false, true]);
    }

    #[test]
    fn unknown_task_names_list_the_tasks() {
        let err = make("Hopper-v4", &toml::Table::new()).err().unwrap();
        assert!(err.message.contains("Hopper-v5") && err.message.contains("Walker2d-v5"), "{}", err.message);
    }
}
