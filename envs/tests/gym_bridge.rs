//! The `gym:` bridge against Gymnasium itself: the bridged Pendulum-v1 follows the native one,
//! spaces, seeds, `terminated`/`truncated` and `info` come through, and failures are one-line
//! errors. The test envs are in `tests/python/d2q_test_envs.py`.

use d2q_envs::pendulum::{Pendulum, PendulumOptions};
use d2q_envs::GymEnv;
use d2q_framework::{BoxSpace, Env, EnvError};
use pyo3::prelude::*;
use std::sync::Once;

fn options(text: &str) -> toml::Table {
    toml::from_str(text).unwrap()
}

/// A bridged env. `d2q_test_envs:<Name>-v0` ids import the test module, which is put on
/// `sys.path` first.
fn gym(id: &str, kwargs: &str) -> Result<GymEnv, String> {
    static TEST_MODULE_ON_PATH: Once = Once::new();
    TEST_MODULE_ON_PATH.call_once(|| {
        // The bridge starts Python its own way (see gym_bridge.rs): attach only once it has.
        drop(GymEnv::new("Pendulum-v1", &toml::Table::new()).expect("Pendulum-v1 builds"));
        Python::attach(|py| {
            let path = py.import("sys").unwrap().getattr("path").unwrap();
            path.call_method1("insert", (0, concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python"))).unwrap();
        });
    });
    GymEnv::new(id, &options(kwargs)).map_err(|e| e.to_string())
}

fn assert_close(a: &[f64], b: &[f64], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: {a:?} vs {b:?}");
    for (x, y) in a.iter().zip(b) {
        assert!((x - y).abs() <= 1e-5, "{what}: {a:?} vs {b:?}");
    }
}

#[test]
fn bridged_pendulum_follows_the_native_one_from_the_same_state() {
    // Gravity passed as gymnasium.make's keyword argument and as the native option.
    let mut bridged = gym("Pendulum-v1", "g = 9.81").unwrap();
    let mut native = Pendulum::new(PendulumOptions { g: 9.81, max_episode_steps: 200 });
    assert_eq!(bridged.observation_space(), native.observation_space());
    assert_eq!(bridged.action_space(), native.action_space());

    bridged.reset(Some(0)).unwrap();
    let (theta, theta_dot) = (2.9, -0.6);
    let native_obs = native.set_state(theta, theta_dot);
    let bridged_obs: Vec<f64> = Python::attach(|py| {
        let unwrapped = bridged.python_env().bind(py).getattr("unwrapped").unwrap();
        let state = py.import("numpy").unwrap().call_method1("array", ([theta, theta_dot],)).unwrap();
        unwrapped.setattr("state", state).unwrap();
        unwrapped.call_method0("_get_obs").unwrap().call_method0("tolist").unwrap().extract().unwrap()
    });
    assert_close(&bridged_obs, &native_obs, "start");

    for t in 1..=200 {
        // Torques beyond the +-2 limit on purpose: both envs clip.
        let action = [2.6 * (0.07 * t as f64).sin()];
        let (b, n) = (bridged.step(&action).unwrap(), native.step(&action).unwrap());
        assert_close(&b.obs, &n.obs, &format!("obs at step {t}"));
        assert!((b.reward - n.reward).abs() <= 1e-5, "reward at step {t}: {} vs {}", b.reward, n.reward);
        assert_eq!((b.terminated, b.truncated), (n.terminated, n.truncated), "step {t}");
        assert_eq!(b.truncated, t == 200, "the 200-step time limit truncates, step {t}");
        assert!(!b.terminated);
    }
    assert!(matches!(bridged.step(&[0.0]), Err(EnvError::NeedsReset { .. })), "an ended episode needs a reset");
}

#[test]
fn seeds_spaces_and_ids_come_through() {
    let mut env = gym("MountainCarContinuous-v0", "").unwrap();
    assert_eq!(env.id(), "gym:MountainCarContinuous-v0");
    assert_eq!(env.action_space(), &BoxSpace::uniform(1, -1.0, 1.0));
    assert_eq!(env.observation_space().dim(), 2);
    assert!((env.observation_space().low[0] - -1.2).abs() < 1e-6, "{:?}", env.observation_space());
    let first = env.reset(Some(7)).unwrap();
    assert_eq!(env.reset(Some(7)).unwrap(), first, "the same seed, the same start");
    assert_ne!(env.reset(None).unwrap(), first, "no seed continues the env's stream");
    assert_ne!(env.reset(Some(8)).unwrap(), first);
}

#[test]
fn matrix_shaped_spaces_are_flattened_and_info_numbers_kept() {
    let mut env = gym("d2q_test_envs:Shaped-v0", "").unwrap();
    assert_eq!(env.action_space(), &BoxSpace::new(vec![-1.0, -2.0], vec![1.0, 3.0]));
    assert_eq!(env.observation_space().dim(), 4);
    assert!(!env.observation_space().is_bounded());
    assert!(matches!(env.step(&[0.0, 0.0]), Err(EnvError::NeedsReset { .. })), "no step before reset");
    assert_eq!(env.reset(Some(3)).unwrap().len(), 4);
    assert!(matches!(env.step(&[0.1]), Err(EnvError::ActionLength { expected: 2, got: 1, .. })));

    // The env checks that it gets a float64 array of shape (1, 2) back.
    let step = env.step(&[0.25, 0.5]).unwrap();
    assert_eq!(step.obs, [0.25, 0.5, 0.75, 7.0]);
    assert_eq!(step.reward, 0.75);
    assert!(!step.terminated && !step.truncated);
    let info: Vec<(&str, f64)> = step.info.iter().map(|(k, v)| (k.as_str(), *v)).collect();
    assert_eq!(info, [("first", 0.25), ("count", 3.0), ("flag", 1.0), ("one_element", 2.5), ("nested.second", 0.5)]);

    let step = env.step(&[0.9, 0.5]).unwrap();
    assert!(step.terminated && !step.truncated, "termination is not truncation");
    env.reset(None).unwrap();
    let ends: Vec<(bool, bool)> = (0..5).map(|_| env.step(&[0.0, 0.0]).map(|s| (s.terminated, s.truncated)).unwrap()).collect();
    assert_eq!(ends.last(), Some(&(false, true)), "the registered 5-step limit truncates: {ends:?}");
}

#[test]
fn unknown_ids_and_bad_kwargs_show_gymnasiums_message() {
    let err = gym("Pendulum-v9", "").err().unwrap();
    assert_eq!(
        err,
        "gym:Pendulum-v9: VersionNotFound: Environment version `v9` for environment `Pendulum` doesn't exist. It provides versioned environments: [ `v1` ]."
    );
    let err = gym("NoSuchEnv-v0", "").err().unwrap();
    assert!(err.starts_with("gym:NoSuchEnv-v0: NameNotFound: Environment `NoSuchEnv` doesn't exist."), "{err}");
    let err = gym("Pendulum-v1", "gravity = 9.81").err().unwrap();
    assert!(err.contains("TypeError") && err.contains("unexpected keyword argument 'gravity'"), "{err}");
}

#[test]
fn non_box_spaces_are_refused() {
    let err = gym("CartPole-v1", "").err().unwrap();
    assert_eq!(err, "gym:CartPole-v1: unsupported action space Discrete(2): d2q trains continuous-action agents");
    let err = gym("FrozenLake-v1", "").err().unwrap();
    assert_eq!(err, "gym:FrozenLake-v1: unsupported observation space Discrete(16): d2q trains on continuous (Box) observations");
}

#[test]
fn exceptions_in_reset_and_step_show_type_message_and_place() {
    let module = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/d2q_test_envs.py");
    let mut env = gym("d2q_test_envs:Raising-v0", "fail_in = \"reset\"").unwrap();
    let err = env.reset(Some(0)).unwrap_err().to_string();
    assert!(err.starts_with("gym:d2q_test_envs:Raising-v0: reset raised RuntimeError: reset failed on purpose ("), "{err}");
    assert!(err.contains(module), "{err}");

    let mut env = gym("d2q_test_envs:Raising-v0", "fail_in = \"step\"").unwrap();
    env.reset(Some(0)).unwrap();
    let err = env.step(&[0.5]).unwrap_err().to_string();
    assert!(err.starts_with("gym:d2q_test_envs:Raising-v0: step raised ValueError: step failed on purpose with action [0.5] ("), "{err}");
    assert!(!err.contains('\n'), "one line: {err}");
}

#[test]
fn the_interpreter_is_the_one_built_against_with_the_venvs_packages() {
    gym("Pendulum-v1", "").unwrap();
    let (home, venv) = (env!("D2Q_PYTHON_HOME"), env!("D2Q_PYTHON_VENV"));
    Python::attach(|py| {
        let attr = |module: &str, name: &str| -> String { py.import(module).unwrap().getattr(name).unwrap().extract().unwrap() };
        assert_eq!(attr("sys", "base_prefix"), home);
        assert_eq!(attr("sys", "prefix"), venv);
        assert!(attr("os", "__file__").starts_with(home), "the standard library of {home}: {}", attr("os", "__file__"));
        assert!(attr("gymnasium", "__file__").starts_with(venv), "gymnasium from {venv}: {}", attr("gymnasium", "__file__"));
        assert!(attr("numpy", "__file__").starts_with(venv), "numpy from {venv}: {}", attr("numpy", "__file__"));
    });
}

/// A bridged MuJoCo env imports Python's `mujoco`, whose timer callback would slow the native
/// MuJoCo envs of the same process; the bridge removes it.
#[test]
fn bridged_mujoco_envs_leave_no_timer_callback_for_native_ones() {
    let mut bridged = d2q_envs::GymEnv::new("InvertedPendulum-v5", &toml::Table::new()).unwrap();
    bridged.reset(Some(0)).unwrap();
    assert!(!d2q_envs::mujoco::sim::timer_callback_installed(), "mjcb_time is cleared after `import mujoco`");
    let mut native = d2q_envs::mujoco::make("InvertedPendulum-v5", &toml::Table::new()).unwrap();
    native.reset(Some(0)).unwrap();
    assert!(native.step(&[0.1]).is_ok(), "native stepping works beside the bridged env");
}

/// MuJoCo's warnings from a bridged env's model (Gymnasium's half_cheetah.xml warns about a
/// deprecated attribute) go to stderr too, not to a MUJOCO_LOG.TXT in the working directory.
#[test]
fn bridged_mujoco_envs_write_no_mujoco_log() {
    let log = std::path::Path::new("MUJOCO_LOG.TXT");
    let size = || std::fs::metadata(log).map(|m| m.len()).ok();
    let before = size();
    drop(d2q_envs::GymEnv::new("HalfCheetah-v5", &toml::Table::new()).unwrap());
    assert_eq!(size(), before, "loading a model that warns wrote to {}", log.display());
}
