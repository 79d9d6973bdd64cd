//! Native MuJoCo frames against Gymnasium's `render_mode="rgb_array"` frames of the same state
//! (the same model, camera and size), and the errors of rendering.
//!
//! The renderers are two (mujoco-rs on a glutin EGL context, Gymnasium on PyOpenGL's), the GL
//! implementation one (Mesa's here), so frames are compared within a small pixel tolerance.

use d2q_envs::mujoco::{make, MujocoTask};
use d2q_envs::GymEnv;
use d2q_framework::{Env, Frame};
use pyo3::prelude::*;

/// Whether this machine can open an EGL context at all; prints why not, for a skip.
fn egl_available() -> bool {
    let mut env = make("InvertedPendulum-v5", &toml::Table::new()).unwrap();
    match env.start_rendering(8, 8, None) {
        Ok(()) => true,
        Err(err) if err.to_string().contains("no EGL context") => {
            eprintln!("skipped: {err}");
            false
        }
        Err(err) => panic!("{err}"),
    }
}

/// A few fixed actions in `dim` dimensions.
fn actions(dim: usize) -> Vec<Vec<f64>> {
    (0..6).map(|step| (0..dim).map(|i| 0.8 * (((step * 7 + i * 3) % 5) as f64 / 2.0 - 1.0)).collect()).collect()
}

/// The frames of `env` now and after each of `actions` (until the episode ends).
fn frames(env: &mut dyn Env, actions: &[Vec<f64>]) -> Vec<Frame> {
    let mut frames = vec![env.render().unwrap()];
    for action in actions {
        let out = env.step(action).unwrap();
        frames.push(env.render().unwrap());
        if out.terminated || out.truncated {
            break;
        }
    }
    frames
}

/// The native task and Gymnasium's, both rendering, in the native task's state after a seeded
/// reset (the two envs draw their reset noise from different generators, so the state is copied).
fn same_state(id: &str, width: u32, height: u32, camera: Option<&str>) -> (Box<dyn MujocoTask>, GymEnv) {
    let mut native = make(id, &toml::Table::new()).unwrap();
    let mut gym = GymEnv::new(id, &toml::Table::new()).unwrap();
    native.start_rendering(width, height, camera).unwrap();
    gym.start_rendering(width, height, camera).unwrap();
    native.reset(Some(5)).unwrap();
    gym.reset(Some(5)).unwrap();
    let (qpos, qvel) = (native.sim().data().qpos().to_vec(), native.sim().data().qvel().to_vec());
    Python::attach(|py| {
        let np = py.import("numpy").unwrap();
        let (qpos, qvel) = (np.call_method1("array", (qpos,)).unwrap(), np.call_method1("array", (qvel,)).unwrap());
        gym.python_env().bind(py).getattr("unwrapped").unwrap().call_method1("set_state", (qpos, qvel)).unwrap();
    });
    (native, gym)
}

/// Mean absolute difference per byte, and the share of bytes that differ by more than 24.
fn difference(a: &Frame, b: &Frame) -> (f64, f64) {
    assert_eq!((a.width, a.height, a.rgb.len()), (b.width, b.height, b.rgb.len()));
    let diffs: Vec<u8> = a.rgb.iter().zip(&b.rgb).map(|(x, y)| x.abs_diff(*y)).collect();
    let n = diffs.len() as f64;
    (diffs.iter().map(|&d| f64::from(d)).sum::<f64>() / n, diffs.iter().filter(|&&d| d > 24).count() as f64 / n)
}

#[test]
fn native_frames_are_gymnasiums_frames_of_the_same_state() {
    if !egl_available() {
        return;
    }
    // Hopper: a set camera (lookat, distance, elevation); Ant: the median of the geoms;
    // InvertedDoublePendulum: the distance and lookat only.
    for (id, camera) in [("Hopper-v5", None), ("Ant-v5", None), ("InvertedDoublePendulum-v5", None), ("Walker2d-v5", Some("track"))] {
        let (width, height) = (96, 64);
        let (mut native, mut gym) = same_state(id, width, height, camera);
        let actions = actions(native.action_space().dim());
        let ours = frames(native.as_mut(), &actions);
        let theirs = frames(&mut gym, &actions);
        assert_eq!(ours.len(), theirs.len(), "{id}");
        for (index, (a, b)) in ours.iter().zip(&theirs).enumerate() {
            assert_eq!((a.width, a.height), (width, height));
            let (mean, share) = difference(a, b);
            assert!(mean < 2.0 && share < 0.01, "{id} frame {index}: mean byte difference {mean:.2}, {:.1}% of bytes off by more than 24", 100.0 * share);
        }
        // The scene is drawn, not a blank: the frame has many colours, and the body moves.
        let first = &ours[0];
        assert!(first.rgb.iter().any(|&v| v != first.rgb[0]), "{id}: a uniform frame");
        assert!(difference(&ours[0], ours.last().unwrap()).0 > 0.1, "{id}: the body did not move between the first and the last frame");
    }
}

#[test]
fn unknown_cameras_and_empty_frames_are_named() {
    if !egl_available() {
        return;
    }
    let mut env = make("Hopper-v5", &toml::Table::new()).unwrap();
    let err = env.start_rendering(32, 32, Some("top")).unwrap_err().to_string();
    assert!(err.contains("no camera `top`") && err.contains("track"), "{err}");
    let err = env.start_rendering(0, 32, None).unwrap_err().to_string();
    assert!(err.contains("0x32"), "{err}");
    let err = make("Hopper-v5", &toml::Table::new()).unwrap().render().unwrap_err().to_string();
    assert!(err.contains("before start_rendering"), "{err}");
    assert_eq!(env.render_fps(), Some(125.0), "Gymnasium's render_fps of Hopper-v5");
}

#[test]
fn a_frame_larger_than_the_models_offscreen_buffer_renders() {
    if !egl_available() {
        return;
    }
    // Hopper's model asks for a 640x480 buffer; Gymnasium grows it to the frame, and so do we.
    let mut env = make("Hopper-v5", &toml::Table::new()).unwrap();
    env.start_rendering(700, 520, None).unwrap();
    env.reset(Some(0)).unwrap();
    let frames = frames(env.as_mut(), &[]);
    assert_eq!((frames[0].width, frames[0].height, frames[0].rgb.len()), (700, 520, 700 * 520 * 3));
    let last_row = &frames[0].rgb[519 * 700 * 3..];
    assert!(last_row.iter().any(|&v| v != 0), "the bottom rows were drawn");
}
