//! What every native MuJoCo task shares: Gymnasium's `MujocoEnv` (`mujoco_env.py`) and its
//! `TimeLimit` wrapper.

use std::path::PathBuf;

use d2q_framework::env::check_action;
use d2q_framework::{BoxSpace, ConfigError, EnvError};
use mujoco_rs::prelude::{MjData, MjModel, MjtObjBase};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64;

use super::shared_options::SimOptions;
use crate::venv::gymnasium_mujoco_assets;

/// A MuJoCo model and its data, stepped as Gymnasium's `MujocoEnv` steps them.
pub struct MujocoSim {
    id: &'static str,
    data: MjData<Box<MjModel>>,
    frame_skip: usize,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    action_space: BoxSpace,
    max_episode_steps: u32,
    elapsed: u32,
    started: bool,
    rng: Pcg64,
}

/// The distribution of the velocity noise at reset.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VelocityNoise {
    /// `U(±scale)` (Hopper, Walker2d, InvertedPendulum).
    Uniform,
    /// `scale * N(0, 1)` (HalfCheetah, Ant, InvertedDoublePendulum).
    Normal,
}

/// Resolves a model file as Gymnasium's `expand_model_path` does: a path starting with `.`, `/`
/// or `~` is the user's own file; a bare name is one of Gymnasium's assets.
pub fn model_path(xml_file: &str) -> Result<PathBuf, ConfigError> {
    let path = if let Some(rest) = xml_file.strip_prefix("~/") {
        std::env::var_os("HOME").map(PathBuf::from).unwrap_or_default().join(rest)
    } else if is_users_own(xml_file) {
        PathBuf::from(xml_file)
    } else {
        gymnasium_mujoco_assets().map_err(|e| ConfigError::new("xml_file", e))?.join(xml_file)
    };
    if path.is_file() {
        Ok(path)
    } else {
        Err(ConfigError::new("xml_file", format!("model file {} does not exist", path.display())))
    }
}

/// Whether `xml_file` names the user's own file rather than one of Gymnasium's (see [`model_path`]).
fn is_users_own(xml_file: &str) -> bool {
    xml_file.starts_with('.') || xml_file.starts_with('/') || xml_file.starts_with("~/")
}

impl MujocoSim {
    /// Loads the model of `options` for the task `id`.
    pub fn load(id: &'static str, options: &SimOptions) -> Result<Self, ConfigError> {
        let SimOptions { xml_file, frame_skip, max_episode_steps } = options;
        let (frame_skip, max_episode_steps) = (*frame_skip, *max_episode_steps);
        if frame_skip == 0 {
            return Err(ConfigError::new("frame_skip", "must be at least 1"));
        }
        if max_episode_steps == 0 {
            return Err(ConfigError::new("max_episode_steps", "must be at least 1"));
        }
        let xml = model_path(xml_file)?;
        route_warnings_to_stderr();
        let model = loading_gymnasium_asset(!is_users_own(xml_file), || MjModel::from_xml(&xml))
            .map_err(|e| ConfigError::new("xml_file", format!("MuJoCo cannot load {}: {}", xml.display(), one_line(&e.to_string()))))?;
        let ranges = model.actuator_ctrlrange();
        // Gymnasium's Box is float32: round the bounds as it does.
        let action_space = BoxSpace::new(ranges.iter().map(|r| f64::from(r[0] as f32)).collect(), ranges.iter().map(|r| f64::from(r[1] as f32)).collect());
        let data = MjData::new(Box::new(model));
        let (init_qpos, init_qvel) = (data.qpos().to_vec(), data.qvel().to_vec());
        Ok(Self { id, data, frame_skip, init_qpos, init_qvel, action_space, max_episode_steps, elapsed: 0, started: false, rng: Pcg64::seed_from_u64(0) })
    }

    /// The task's id (for example `Hopper-v5`).
    pub fn id(&self) -> &'static str {
        self.id
    }

    /// The MuJoCo data (positions, velocities, forces).
    pub fn data(&self) -> &MjData<Box<MjModel>> {
        &self.data
    }

    /// The simulation's data, mutable: for the offscreen renderer, which updates its scene from it.
    pub(crate) fn data_mut(&mut self) -> &mut MjData<Box<MjModel>> {
        &mut self.data
    }

    /// The action space: the actuators' control ranges.
    pub fn action_space(&self) -> &BoxSpace {
        &self.action_space
    }

    /// Seconds of simulated time per env step (`timestep * frame_skip`).
    pub fn dt(&self) -> f64 {
        self.data.model().opt().timestep * self.frame_skip as f64
    }

    /// `qpos` of the model's default pose.
    pub fn init_qpos(&self) -> &[f64] {
        &self.init_qpos
    }

    /// `qvel` of the model's default pose.
    pub fn init_qvel(&self) -> &[f64] {
        &self.init_qvel
    }

    /// The id of a body by name, if the model has it.
    pub fn try_body_id(&self, name: &str) -> Option<usize> {
        self.data.model().name_to_id(MjtObjBase::mjOBJ_BODY, name)
    }

    /// The id of a body the task needs, or an error naming the model file's missing body.
    pub fn body_id(&self, name: &str) -> Result<usize, ConfigError> {
        self.try_body_id(name).ok_or_else(|| ConfigError::new("xml_file", format!("{}: the model has no body `{name}`", self.id)))
    }

    /// Starts a new episode: reseeds when `seed` is given, then `mj_resetData`.
    pub fn begin_reset(&mut self, seed: Option<u64>) {
        if let Some(seed) = seed {
            self.rng = Pcg64::seed_from_u64(seed);
        }
        self.data.reset();
        self.elapsed = 0;
        self.started = true;
    }

    /// `n` draws uniform in `[low, high)` from the env's generator.
    pub fn uniform(&mut self, low: f64, high: f64, n: usize) -> Vec<f64> {
        (0..n).map(|_| self.rng.random_range(low..high)).collect()
    }

    /// `n` standard-normal draws from the env's generator.
    pub fn standard_normal(&mut self, n: usize) -> Vec<f64> {
        (0..n).map(|_| self.rng.sample(StandardNormal)).collect()
    }

    /// Gymnasium's usual reset state: `qpos0 + U(±scale)` and `qvel0` plus `U(±scale)` or
    /// `scale * N(0, 1)` noise, drawn in that order from the env's generator.
    pub fn perturbed_init_state(&mut self, scale: f64, velocity: VelocityNoise) -> (Vec<f64>, Vec<f64>) {
        let (nq, nv) = (self.init_qpos.len(), self.init_qvel.len());
        let qpos_noise = self.uniform(-scale, scale, nq);
        let qvel_noise = match velocity {
            VelocityNoise::Uniform => self.uniform(-scale, scale, nv),
            VelocityNoise::Normal => self.standard_normal(nv).into_iter().map(|z| scale * z).collect(),
        };
        let qpos = self.init_qpos.iter().zip(qpos_noise).map(|(q, n)| q + n).collect();
        let qvel = self.init_qvel.iter().zip(qvel_noise).map(|(v, n)| v + n).collect();
        (qpos, qvel)
    }

    /// Gymnasium's `set_state`: writes `qpos` and `qvel`, then `mj_forward`.
    ///
    /// # Panics
    /// If the lengths differ from the model's `nq` and `nv`.
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
    }

    /// Gymnasium's `do_simulation`: `ctrl = action`, `frame_skip` calls of `mj_step`, then
    /// `mj_rnePostConstraint` (so `cfrc_ext` is current); counts the step for the time limit.
    pub fn do_simulation(&mut self, action: &[f64]) -> Result<(), EnvError> {
        check_action(self.id, &self.action_space, action)?;
        if !self.started {
            return Err(EnvError::NeedsReset { env: self.id.to_owned() });
        }
        self.data.ctrl_mut().copy_from_slice(action);
        for _ in 0..self.frame_skip {
            self.data.step();
        }
        self.data.rne_post_constraint();
        self.elapsed += 1;
        Ok(())
    }

    /// [`Self::do_simulation`] for the tasks rewarded for moving along x: returns the x position
    /// `qpos[0]` after the step and the velocity `dx / dt` over it, as Gymnasium measures them.
    pub fn advance_along_x(&mut self, action: &[f64]) -> Result<(f64, f64), EnvError> {
        let x_before = self.data.qpos()[0];
        self.do_simulation(action)?;
        let x_after = self.data.qpos()[0];
        Ok((x_after, (x_after - x_before) / self.dt()))
    }

    /// Whether the time limit is reached (Gymnasium's `TimeLimit`: `elapsed >= max_episode_steps`).
    pub fn truncated(&self) -> bool {
        self.elapsed >= self.max_episode_steps
    }
}

/// Sends libmujoco's warnings to stderr as `warning: MuJoCo: ...`, each distinct message once
/// per process, instead of its default handler, which prints them to stdout and appends them to a
/// `MUJOCO_LOG.TXT` it creates in the working directory: a stray file in the user's folder at
/// every run. Installed once, before the first model is loaded, native or through a `gym:` env
/// (Python's `mujoco` uses the same libmujoco and leaves the handler alone).
#[allow(unsafe_code)]
pub fn route_warnings_to_stderr() {
    static INSTALL: std::sync::Once = std::sync::Once::new();
    // SAFETY: `mju_user_warning` is a plain global function pointer in libmujoco, read when it
    // warns; it is set once, before this process loads its first native model.
    INSTALL.call_once(|| unsafe { *std::ptr::addr_of_mut!(mujoco_rs::mujoco_c::mju_user_warning) = Some(print_warning) });
}

thread_local! {
    /// Set while this thread loads one of Gymnasium's own model files (libmujoco warns on the
    /// thread that loads).
    static LOADING_GYMNASIUM_ASSET: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `load` with [`LOADING_GYMNASIUM_ASSET`] set to `gymnasiums`.
fn loading_gymnasium_asset<T>(gymnasiums: bool, load: impl FnOnce() -> T) -> T {
    let before = LOADING_GYMNASIUM_ASSET.with(|flag| flag.replace(gymnasiums));
    let loaded = load();
    LOADING_GYMNASIUM_ASSET.with(|flag| flag.set(before));
    loaded
}

/// Whether a warning is one not to show: a deprecation in one of Gymnasium's own model files
/// (`half_cheetah.xml`'s `settotalmass`, at every load). Parity means loading those files as
/// Gymnasium does, so the user can do nothing about it; in the user's own file it is shown.
fn is_hidden(warning: &str) -> bool {
    LOADING_GYMNASIUM_ASSET.with(std::cell::Cell::get) && warning.contains(" is deprecated")
}

/// How many distinct MuJoCo warnings are printed before the rest are dropped: an unstable
/// simulation warns at every step, each time with a new simulated time in the message.
const MAX_DISTINCT_WARNINGS: usize = 20;

/// libmujoco's warning handler (see [`route_warnings_to_stderr`]). It must not unwind into C, so
/// nothing in it panics: a poisoned lock is used as it is and a failed write is ignored.
#[allow(unsafe_code)]
extern "C" fn print_warning(message: *const std::os::raw::c_char) {
    use std::io::Write;
    static SEEN: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());
    let text = if message.is_null() {
        String::from("(no message)")
    } else {
        // SAFETY: libmujoco passes a NUL-terminated string that lives for the call.
        one_line(&unsafe { std::ffi::CStr::from_ptr(message) }.to_string_lossy())
    };
    if is_hidden(&text) {
        return;
    }
    let mut seen = SEEN.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    if seen.len() > MAX_DISTINCT_WARNINGS || seen.contains(&text) {
        return;
    }
    seen.push(text.clone());
    let line =
        if seen.len() > MAX_DISTINCT_WARNINGS { String::from("warning: MuJoCo: further warnings are not shown") } else { format!("warning: MuJoCo: {text}") };
    let _ = writeln!(std::io::stderr(), "{line}");
}

/// Removes libmujoco's timer callback (`mjcb_time`).
///
/// Python's `mujoco` module installs one when a `gym:` env imports it; libmujoco is shared by
/// soname with the native envs in the same process, and the callback costs native stepping about
/// 18% (toolchain notes). Neither Gymnasium nor d2q reads MuJoCo's timers. Python's
/// `mujoco.set_mjcb_time(None)` does not clear it; this does.
#[allow(unsafe_code)]
pub fn clear_timer_callback() {
    // SAFETY: `mjcb_time` is a plain global function pointer in libmujoco, read by `mj_step`.
    // d2q steps simulations on the thread that builds envs, so nothing reads it concurrently.
    unsafe { *std::ptr::addr_of_mut!(mujoco_rs::mujoco_c::mjcb_time) = None };
}

/// Whether libmujoco's timer callback (`mjcb_time`) is installed.
#[allow(unsafe_code)]
pub fn timer_callback_installed() -> bool {
    // SAFETY: a read of a global function pointer; see `clear_timer_callback`.
    unsafe { (*std::ptr::addr_of!(mujoco_rs::mujoco_c::mjcb_time)).is_some() }
}

fn one_line(message: &str) -> String {
    message.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// `sum(a_i^2)`, the control cost's core.
pub fn squared_norm(values: &[f64]) -> f64 {
    values.iter().map(|v| v * v).sum()
}

/// `values` clipped to `[-limit, limit]`.
pub fn clip(values: &[f64], limit: f64) -> impl Iterator<Item = f64> + '_ {
    values.iter().map(move |v| v.clamp(-limit, limit))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_deprecations_in_gymnasiums_own_files_are_hidden() {
        let deprecated = "compiler attribute 'settotalmass' is deprecated and will be removed in a future release";
        assert!(loading_gymnasium_asset(true, || is_hidden(deprecated)));
        assert!(!loading_gymnasium_asset(false, || is_hidden(deprecated)), "the user's own file: shown");
        assert!(!loading_gymnasium_asset(true, || is_hidden("Nan, Inf or huge value in QACC at DOF 0")), "not a deprecation: shown");
        assert!(!is_hidden(deprecated), "after the load, shown again");
    }
}
