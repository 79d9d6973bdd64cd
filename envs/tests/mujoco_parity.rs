//! Native MuJoCo tasks against Gymnasium 1.4.0 itself (Python, same venv, same libmujoco):
//! step-for-step parity from the same states with the same actions, and random-policy
//! statistics over 100 seeded episodes.

use std::io::Write;
use std::process::{Command, Stdio};

use d2q_envs::mujoco::{make, MujocoTask, TASKS};
use d2q_envs::venv::venv_dir;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde_json::{json, Value};

/// Runs `envs/tests/gymnasium_reference.py` in the venv's Python on one request.
fn gymnasium(request: &Value) -> Value {
    let python = venv_dir().expect("the venv is known (run ./setup/setup.sh)").join("bin/python");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/gymnasium_reference.py");
    let mut child = Command::new(&python)
        .arg(script)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {}: {e}", python.display()));
    child.stdin.take().unwrap().write_all(request.to_string().as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "gymnasium_reference.py failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// `a` and `b` agree within 1e-6 relative or 1e-9 absolute error.
fn agree(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 || (a - b).abs() <= 1e-6 * a.abs().max(b.abs())
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

/// One native segment: start state, the actions taken, and what the native env returned.
struct Segment {
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    actions: Vec<Vec<f64>>,
    obs0: Vec<f64>,
    steps: Vec<(Vec<f64>, f64, bool, bool)>,
}

/// Drives the native task through segments from perturbed start states with random actions
/// (a little beyond the bounds, so MuJoCo's control clamping is exercised), until at least 200
/// steps are done and, for tasks that terminate, at least one segment ended in termination.
fn native_segments(task: &mut dyn MujocoTask, name: &str, rng: &mut Pcg64) -> Vec<Segment> {
    let can_terminate = !matches!(name, "HalfCheetah-v5" | "Reacher-v5");
    let (low, high) = (task.action_space().low.clone(), task.action_space().high.clone());
    let mut segments = Vec::new();
    let (mut total, mut terminated_once) = (0, false);
    while total < 200 || (can_terminate && !terminated_once) {
        assert!(segments.len() < 200, "{name}: {total} steps in 200 segments, terminated: {terminated_once}");
        task.reset(Some(segments.len() as u64)).unwrap();
        let sim = task.sim();
        let mut qpos: Vec<f64> = sim.init_qpos().iter().map(|q| q + rng.random_range(-0.1..0.1)).collect();
        let mut qvel: Vec<f64> = sim.init_qvel().iter().map(|v| v + rng.random_range(-0.1..0.1)).collect();
        if name == "Ant-v5" && segments.len() % 2 == 1 {
            qvel[2] = 6.0; // a jump that takes the torso above the healthy range
        }
        if name == "Reacher-v5" {
            let n = qpos.len();
            qpos[n - 2..].copy_from_slice(&[0.1, -0.1]);
        }
        let obs0 = task.set_state(&qpos, &qvel);
        let (mut actions, mut steps) = (Vec::new(), Vec::new());
        for _ in 0..150 {
            let action: Vec<f64> = low.iter().zip(&high).map(|(l, h)| rng.random_range(1.2 * l..1.2 * h)).collect();
            let step = task.step(&action).unwrap();
            actions.push(action);
            let done = step.terminated || step.truncated;
            terminated_once |= step.terminated;
            steps.push((step.obs, step.reward, step.terminated, step.truncated));
            if done {
                break;
            }
        }
        total += steps.len();
        segments.push(Segment { qpos, qvel, actions, obs0, steps });
    }
    segments
}

fn check_parity(name: &str) {
    let mut task = make(name, &toml::Table::new()).unwrap();
    let mut rng = Pcg64::seed_from_u64(42);
    let segments = native_segments(task.as_mut(), name, &mut rng);
    let request = json!({
        "mode": "trajectory",
        "env": name,
        "segments": segments.iter().map(|s| json!({"qpos": s.qpos, "qvel": s.qvel, "actions": s.actions})).collect::<Vec<_>>(),
    });
    let answer = gymnasium(&request);
    let reference = answer["segments"].as_array().unwrap();
    for (k, (native, gym)) in segments.iter().zip(reference).enumerate() {
        let gym_obs0 = floats(&gym["obs0"]);
        assert!(
            native.obs0.iter().zip(&gym_obs0).all(|(a, b)| agree(*a, *b)),
            "{name} segment {k}: obs after set_state\n native {:?}\n gym    {gym_obs0:?}",
            native.obs0
        );
        let gym_steps = gym["steps"].as_array().unwrap();
        assert_eq!(native.steps.len(), gym_steps.len(), "{name} segment {k}: episode lengths differ");
        for (t, ((obs, reward, terminated, truncated), g)) in native.steps.iter().zip(gym_steps).enumerate() {
            let g_obs = floats(&g[0]);
            assert_eq!(obs.len(), g_obs.len(), "{name}: observation sizes differ");
            for (i, (a, b)) in obs.iter().zip(&g_obs).enumerate() {
                assert!(agree(*a, *b), "{name} segment {k} step {t}: obs[{i}] native {a} gym {b}");
            }
            let g_reward = g[1].as_f64().unwrap();
            assert!(agree(*reward, g_reward), "{name} segment {k} step {t}: reward native {reward} gym {g_reward}");
            assert_eq!(*terminated, g[2].as_bool().unwrap(), "{name} segment {k} step {t}: terminated");
            assert_eq!(*truncated, g[3].as_bool().unwrap(), "{name} segment {k} step {t}: truncated");
        }
    }
    let steps: usize = segments.iter().map(|s| s.steps.len()).sum();
    assert!(steps >= 200, "{name}: only {steps} steps compared");
}

#[test]
fn hopper_matches_gymnasium() {
    check_parity("Hopper-v5");
}

#[test]
fn walker2d_matches_gymnasium() {
    check_parity("Walker2d-v5");
}

#[test]
fn half_cheetah_matches_gymnasium() {
    check_parity("HalfCheetah-v5");
}

#[test]
fn ant_matches_gymnasium() {
    check_parity("Ant-v5");
}

#[test]
fn reacher_matches_gymnasium() {
    check_parity("Reacher-v5");
}

#[test]
fn inverted_pendulum_matches_gymnasium() {
    check_parity("InvertedPendulum-v5");
}

#[test]
fn inverted_double_pendulum_matches_gymnasium() {
    check_parity("InvertedDoublePendulum-v5");
}

/// Mean and standard error of the mean.
fn mean_se(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, (var / n).sqrt())
}

/// Random-policy episode lengths and returns of native and Gymnasium envs agree: their means
/// differ by less than 3 combined standard errors (independent seeded samples of 100 episodes).
#[test]
fn random_policy_statistics_match_gymnasium() {
    const EPISODES: usize = 100;
    let mut report = Vec::new();
    for name in TASKS {
        let mut env = make(name, &toml::Table::new()).unwrap();
        let mut rng = Pcg64::seed_from_u64(7);
        let (low, high) = (env.action_space().low.clone(), env.action_space().high.clone());
        let (mut lengths, mut returns) = (Vec::new(), Vec::new());
        for episode in 0..EPISODES {
            env.reset(if episode == 0 { Some(7) } else { None }).unwrap();
            let (mut length, mut ret) = (0.0, 0.0);
            loop {
                let action: Vec<f64> = low.iter().zip(&high).map(|(l, h)| f64::from(rng.random_range(*l as f32..*h as f32))).collect();
                let step = env.step(&action).unwrap();
                length += 1.0;
                ret += step.reward;
                if step.terminated || step.truncated {
                    break;
                }
            }
            lengths.push(length);
            returns.push(ret);
        }
        let gym = gymnasium(&json!({"mode": "random_stats", "env": name, "episodes": EPISODES, "seed": 7}));
        for (what, native, reference) in [("length", &lengths, floats(&gym["lengths"])), ("return", &returns, floats(&gym["returns"]))] {
            let ((m1, s1), (m2, s2)) = (mean_se(native), mean_se(&reference));
            let combined = (s1 * s1 + s2 * s2).sqrt();
            report.push(format!("{name} {what}: native {m1:.2} ± {s1:.2}, gymnasium {m2:.2} ± {s2:.2}"));
            assert!((m1 - m2).abs() <= 3.0 * combined + 1e-9, "{name}: mean episode {what} native {m1:.3} ± {s1:.3} vs gymnasium {m2:.3} ± {s2:.3}");
        }
    }
    eprintln!("{}", report.join("\n"));
}
