//! `gym:<id>`: any Gymnasium environment, run in a Python interpreter embedded with pyo3.
//!
//! `env = "gym:Hopper-v5"` calls `gymnasium.make("Hopper-v5", **env_options)`: every key of the
//! config's `[env_options]` table is passed to `gymnasium.make` as a keyword argument
//! (`max_episode_steps`, `g` for Pendulum-v1, `forward_reward_weight` for Hopper-v5, ...).
//!
//! - Spaces: the observation and action spaces must be Gymnasium `Box`es; they are flattened into
//!   a [`BoxSpace`], and actions are reshaped and cast back to the action space's shape and dtype
//!   (float32 for most envs) before `env.step`.
//! - `reset(seed)` calls `env.reset(seed=seed)`; `terminated` and `truncated` stay apart; the
//!   numeric values of `info` (nested dicts as dotted names) become [`Step::info`].
//! - The interpreter is the one d2q was built against (`PYO3_PYTHON`, the venv's python): the
//!   shared build script puts its libpython on the rpath and records its prefix and venv. d2q
//!   starts it itself (`start_interpreter`), so that its standard library is that prefix's whatever
//!   `PATH` holds, and then gives it the venv's site-packages as `<venv>/bin/python` would.
//!   `$D2Q_VENV` picks another venv at run time.
//! - The GIL is taken for each Python call and released right after; the Rust side never holds it
//!   while it computes.
//! - Python exceptions become one-line errors with their type, message and the line that raised.

use std::ffi::CStr;

use d2q_framework::env::check_action;
use d2q_framework::{BoxSpace, ConfigError, Env, EnvError, EnvPlugin, Frame, Step};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};
use pyo3::IntoPyObjectExt;

/// Points the embedded interpreter at a venv, as `<venv>/bin/python` starts: `site` (not run at
/// start-up) reads the venv's `pyvenv.cfg` and adds the venv's site-packages, and only those
/// unless the venv includes the system's.
const VENV_SETUP: &CStr = cr#"
import os, sys

def use_venv(venv):
    sys.executable = os.path.join(venv, "bin", "python")
    sys.prefix = sys.exec_prefix = venv
    import site
    site.PREFIXES[:] = [venv]
    site.main()
"#;

/// The Python half of the bridge: Gymnasium's objects in, plain lists and floats out, so the Rust
/// half converts nothing but lists of floats.
const GLUE: &CStr = cr#"
import numbers
import os
import traceback

import gymnasium
import numpy as np


def flat(array):
    return np.asarray(array, dtype=np.float64).ravel().tolist()


def box_bounds(space):
    """(low, high) of a Box space, flattened; None for any other space."""
    if not isinstance(space, gymnasium.spaces.Box):
        return None
    return flat(space.low), flat(space.high)


def numeric_info(info, prefix=""):
    """The numbers in an info dict as (name, value) pairs; nested dicts give dotted names."""
    items = []
    for key, value in info.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            items.extend(numeric_info(value, name + "."))
        elif isinstance(value, (numbers.Real, np.bool_)):
            items.append((name, float(value)))
        elif isinstance(value, np.ndarray) and value.size == 1 and value.dtype.kind in "biuf":
            items.append((name, float(value.item())))
    return items


def raised_at(tb):
    """file:line of a traceback's innermost frame, or None."""
    frames = traceback.extract_tb(tb)
    return f"{frames[-1].filename}:{frames[-1].lineno}" if frames else None


class Bridge:
    """One Gymnasium env, stepped with flat lists of floats."""

    def __init__(self, env):
        self.env = env
        self.action_dtype = env.action_space.dtype
        self.action_shape = env.action_space.shape

    def reset(self, seed):
        obs, _info = self.env.reset(seed=seed)
        return flat(obs)

    def step(self, action):
        action = np.asarray(action, dtype=self.action_dtype).reshape(self.action_shape)
        obs, reward, terminated, truncated, info = self.env.step(action)
        return flat(obs), float(reward), bool(terminated), bool(truncated), numeric_info(info)

    def start_rendering(self, gym_id, kwargs, width, height, camera):
        """Makes the env again with render_mode="rgb_array" (Gymnasium fixes the mode at make);
        a MuJoCo env also gets the frame size and the camera. Returns its render_fps."""
        if "DISPLAY" not in os.environ:
            # No X server: Gymnasium would try GLFW first, which needs one.
            os.environ.setdefault("MUJOCO_GL", "egl")
        kwargs = dict(kwargs, render_mode="rgb_array")
        env = gymnasium.make(gym_id, **kwargs)
        if is_mujoco(env):
            env.close()
            kwargs.update(width=width, height=height)
            if camera is not None:
                kwargs["camera_name"] = camera
            env = gymnasium.make(gym_id, **kwargs)
            if camera is not None and env.unwrapped.mujoco_renderer.camera_id == -1:
                env.close()
                raise ValueError(f"the model has no camera `{camera}`")
        elif camera is not None:
            env.close()
            raise ValueError("only MuJoCo envs have named cameras; leave out the camera")
        self.env.close()
        self.env = env
        fps = env.metadata.get("render_fps")
        return None if fps is None else float(fps)

    def render(self):
        """The current frame as (width, height, RGB bytes)."""
        frame = np.ascontiguousarray(self.env.render(), dtype=np.uint8)
        if frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(f"render() returned an array of shape {frame.shape}, not an RGB image")
        return frame.shape[1], frame.shape[0], frame.tobytes()


def is_mujoco(env):
    try:
        from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
    except ImportError:
        return False
    return isinstance(env.unwrapped, MujocoEnv)
"#;

/// The venv the embedded Python takes its packages from, and where that choice came from.
fn venv() -> Option<(String, &'static str)> {
    crate::venv::venv_with_source().map(|(dir, source)| (dir.to_string_lossy().into_owned(), source))
}

/// Starts the interpreter the way d2q needs it, unless something else in the process already did.
///
/// pyo3's own start-up (`Py_InitializeEx`) finds the standard library by looking for `python3` on
/// `PATH`: with pyenv's shims missing from `PATH` it finds /usr/bin/python3 and runs pyenv's
/// libpython on Debian's standard library. So the start-up is configured here instead: `home` is
/// the prefix of the interpreter d2q was built against (where its libpython and standard library
/// are, recorded as `D2Q_PYTHON_HOME` at build time; `$PYTHONHOME` wins as usual), `site` is not
/// imported yet (the venv's packages are set up by [`VENV_SETUP`]), and no signal handlers are
/// installed, so Ctrl-C still stops d2q.
#[allow(unsafe_code)]
fn start_interpreter() -> Result<(), String> {
    use pyo3::ffi;
    use std::ptr::addr_of_mut;
    let home = std::env::var_os("PYTHONHOME").is_none().then_some(option_env!("D2Q_PYTHON_HOME")).flatten();
    let home = home.map(|h| std::ffi::CString::new(h).expect("an environment variable has no NUL byte"));
    // SAFETY: the documented PyConfig sequence (init, set, initialize, clear) on a config owned
    // here, run at most once (callers go through `BRIDGE_MODULE`) and only while no interpreter
    // exists; the GIL that initialisation leaves with this thread is released at the end, so that
    // pyo3 can take it per call.
    unsafe {
        if ffi::Py_IsInitialized() != 0 {
            return Ok(());
        }
        let mut config = std::mem::MaybeUninit::<ffi::PyConfig>::uninit();
        ffi::PyConfig_InitPythonConfig(config.as_mut_ptr());
        let config = config.as_mut_ptr();
        (*config).install_signal_handlers = 0;
        (*config).site_import = 0;
        let mut status = match &home {
            Some(home) => ffi::PyConfig_SetBytesString(config, addr_of_mut!((*config).home), home.as_ptr()),
            None => ffi::PyStatus_Ok(),
        };
        if ffi::PyStatus_Exception(status) == 0 {
            status = ffi::Py_InitializeFromConfig(config);
        }
        ffi::PyConfig_Clear(config);
        if ffi::PyStatus_Exception(status) != 0 {
            let message = if status.err_msg.is_null() { "unknown error".into() } else { CStr::from_ptr(status.err_msg).to_string_lossy() };
            return Err(format!(
                "could not start the embedded Python (home {}): {message}",
                home.map_or_else(|| "unset".into(), |h| h.to_string_lossy().into_owned())
            ));
        }
        ffi::PyEval_SaveThread();
    }
    Ok(())
}

/// The bridge's Python module, loaded once per process after starting the interpreter and
/// pointing it at the venv. A failure is kept too: the interpreter cannot be started twice.
static BRIDGE_MODULE: std::sync::OnceLock<Result<Py<PyModule>, String>> = std::sync::OnceLock::new();

/// The bridge module. Call it while not attached to Python: its first call attaches itself.
fn bridge_module() -> Result<&'static Py<PyModule>, String> {
    let module = BRIDGE_MODULE.get_or_init(|| {
        start_interpreter()?;
        Python::attach(load_bridge_module)
    });
    module.as_ref().map_err(Clone::clone)
}

fn load_bridge_module(py: Python<'_>) -> Result<Py<PyModule>, String> {
    let venv = venv();
    let setup = match &venv {
        Some((path, _)) => {
            PyModule::from_code(py, VENV_SETUP, c"d2q_venv_setup.py", c"d2q_venv_setup").and_then(|setup| setup.call_method1("use_venv", (path,))).map(drop)
        }
        None => py.import("site").and_then(|site| site.call_method0("main")).map(drop),
    };
    setup.map_err(|err| format!("could not set up the embedded Python's packages: {err}"))?;
    if let Err(err) = py.import("gymnasium") {
        let place = match &venv {
            Some((path, source)) => format!("the Python venv {path} ({source})"),
            None => "the embedded Python".to_owned(),
        };
        return Err(format!(
            "gym: envs need the Python package gymnasium, which {place} cannot import ({err}): \
             run ./setup/setup.sh, or set D2Q_VENV to a venv with gymnasium installed"
        ));
    }
    PyModule::from_code(py, GLUE, c"d2q_gym_bridge.py", c"d2q_gym_bridge")
        .map(Bound::unbind)
        .map_err(|err| format!("could not load d2q's gym bridge module: {err}"))
}

/// `Type: message (file:line)` of a Python exception, on one line.
fn describe(py: Python<'_>, module: &Bound<'_, PyModule>, err: &PyErr) -> String {
    let at = err.traceback(py).and_then(|tb| module.call_method1("raised_at", (tb,)).ok()).and_then(|at| at.extract::<Option<String>>().ok().flatten());
    match at {
        Some(at) => format!("{err} ({at})"),
        None => err.to_string(),
    }
}

/// A config value as the Python object `gymnasium.make` receives (tables become dicts, arrays
/// lists, dates their TOML text).
fn to_python<'py>(py: Python<'py>, value: &toml::Value) -> PyResult<Bound<'py, PyAny>> {
    match value {
        toml::Value::String(s) => s.into_bound_py_any(py),
        toml::Value::Integer(i) => i.into_bound_py_any(py),
        toml::Value::Float(f) => f.into_bound_py_any(py),
        toml::Value::Boolean(b) => b.into_bound_py_any(py),
        toml::Value::Datetime(d) => d.to_string().into_bound_py_any(py),
        toml::Value::Array(items) => {
            let items = items.iter().map(|item| to_python(py, item)).collect::<PyResult<Vec<_>>>()?;
            PyList::new(py, items)?.into_bound_py_any(py)
        }
        toml::Value::Table(table) => Ok(to_kwargs(py, table)?.into_any()),
    }
}

fn to_kwargs<'py>(py: Python<'py>, table: &toml::Table) -> PyResult<Bound<'py, PyDict>> {
    let kwargs = PyDict::new(py);
    for (key, value) in table {
        kwargs.set_item(key, to_python(py, value)?)?;
    }
    Ok(kwargs)
}

/// A Gymnasium env bridged into Rust, registered as the `gym:` env family.
pub struct GymEnv {
    /// `gym:<id>`, as configs name it.
    name: String,
    /// `gymnasium.make`'s id and keyword arguments, to make the env again for rendering.
    gym_id: String,
    kwargs: toml::Table,
    /// Gymnasium's `render_fps`, once rendering started.
    render_fps: Option<f64>,
    /// The Python `Bridge` object around the Gymnasium env.
    bridge: Py<PyAny>,
    /// The bridge's Python module (for describing exceptions).
    module: Py<PyModule>,
    observation_space: BoxSpace,
    action_space: BoxSpace,
    /// Whether `reset` started an episode that has not ended yet.
    in_episode: bool,
}

impl GymEnv {
    /// `gymnasium.make(gym_id, **kwargs)` (`gym_id` without the `gym:` prefix, for example
    /// `Pendulum-v1`).
    ///
    /// Fails with a one-line message when gymnasium cannot be imported, when `gymnasium.make`
    /// raises (an unknown id, a bad keyword argument: Gymnasium's own message), or when a space is
    /// not a `Box`.
    pub fn new(gym_id: &str, kwargs: &toml::Table) -> Result<Self, ConfigError> {
        let kwargs_table = kwargs;
        let name = format!("gym:{gym_id}");
        let error = |message: String| ConfigError::new("", format!("{name}: {message}"));
        let module = bridge_module().map_err(|message| ConfigError::new("", message))?;
        // Python's `mujoco` shares libmujoco with the native envs, warning handler included.
        crate::mujoco::sim::route_warnings_to_stderr();
        Python::attach(|py| {
            let glue = module.bind(py);
            let kwargs = to_kwargs(py, kwargs).map_err(|err| error(err.to_string()))?;
            // Gymnasium's message alone: where in gymnasium.make it was raised would only be noise.
            let env =
                py.import("gymnasium").and_then(|gymnasium| gymnasium.call_method("make", (gym_id,), Some(&kwargs))).map_err(|err| error(err.to_string()))?;
            // Gymnasium's MuJoCo envs import Python's `mujoco`, which slows native MuJoCo envs.
            crate::mujoco::sim::clear_timer_callback();
            let spaces = box_space(py, glue, &env, "observation", "d2q trains on continuous (Box) observations")
                .and_then(|obs| Ok((obs, box_space(py, glue, &env, "action", "d2q trains continuous-action agents")?)));
            let (observation_space, action_space) = match spaces {
                Ok(spaces) => spaces,
                Err(message) => {
                    let _ = env.call_method0("close");
                    return Err(error(message));
                }
            };
            let bridge = glue.call_method1("Bridge", (&env,)).map_err(|err| error(describe(py, glue, &err)))?;
            Ok(Self {
                name: name.clone(),
                gym_id: gym_id.to_owned(),
                kwargs: kwargs_table.clone(),
                render_fps: None,
                bridge: bridge.unbind(),
                module: module.clone_ref(py),
                observation_space,
                action_space,
                in_episode: false,
            })
        })
    }

    /// The Python Gymnasium env object (wrappers included), for code that needs more than the
    /// [`Env`] interface, such as a test that sets `env.unwrapped.state`. Use it inside
    /// `Python::attach`.
    pub fn python_env(&self) -> Py<PyAny> {
        Python::attach(|py| self.bridge.getattr(py, "env").expect("Bridge objects have an env attribute"))
    }

    /// `Type: message (file:line)` of an exception raised by the env's `what`.
    fn python_error(&self, py: Python<'_>, what: &str, err: &PyErr) -> EnvError {
        EnvError::Other(format!("{}: {what} raised {}", self.name, describe(py, self.module.bind(py), err)))
    }
}

/// The env's `<kind>_space` as a [`BoxSpace`], or the reason it is not one.
fn box_space(py: Python<'_>, module: &Bound<'_, PyModule>, env: &Bound<'_, PyAny>, kind: &str, why: &str) -> Result<BoxSpace, String> {
    let space = env.getattr(format!("{kind}_space")).map_err(|err| describe(py, module, &err))?;
    let bounds = module.call_method1("box_bounds", (&space,)).and_then(|b| b.extract::<Option<(Vec<f64>, Vec<f64>)>>());
    match bounds.map_err(|err| describe(py, module, &err))? {
        Some((low, high)) if low.len() == high.len() && low.iter().zip(&high).all(|(l, h)| l <= h) => Ok(BoxSpace::new(low, high)),
        Some(_) => Err(format!("the {kind} space {} has bounds with low > high or NaN", repr(&space))),
        None => Err(format!("unsupported {kind} space {}: {why}", repr(&space))),
    }
}

fn repr(object: &Bound<'_, PyAny>) -> String {
    object.repr().map(|r| r.to_string_lossy().into_owned()).unwrap_or_else(|_| "<unprintable>".into())
}

impl Env for GymEnv {
    fn id(&self) -> &str {
        &self.name
    }

    fn observation_space(&self) -> &BoxSpace {
        &self.observation_space
    }

    fn action_space(&self) -> &BoxSpace {
        &self.action_space
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        let obs = Python::attach(|py| {
            let obs = self.bridge.bind(py).call_method1("reset", (seed,)).and_then(|obs| obs.extract::<Vec<f64>>());
            obs.map_err(|err| self.python_error(py, "reset", &err))
        })?;
        self.in_episode = true;
        Ok(obs)
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        check_action(&self.name, &self.action_space, action)?;
        if !self.in_episode {
            return Err(EnvError::NeedsReset { env: self.name.clone() });
        }
        let (obs, reward, terminated, truncated, info) = Python::attach(|py| {
            let out = self.bridge.bind(py).call_method1("step", (action,)).and_then(|out| out.extract());
            out.map_err(|err| self.python_error(py, "step", &err))
        })?;
        self.in_episode = !(terminated || truncated);
        Ok(Step { obs, reward, terminated, truncated, info })
    }

    fn start_rendering(&mut self, width: u32, height: u32, camera: Option<&str>) -> Result<(), EnvError> {
        self.render_fps = Python::attach(|py| {
            let kwargs = to_kwargs(py, &self.kwargs).map_err(|err| self.python_error(py, "start_rendering", &err))?;
            let fps = self.bridge.bind(py).call_method1("start_rendering", (&self.gym_id, kwargs, width, height, camera)).and_then(|fps| fps.extract());
            fps.map_err(|err| self.python_error(py, "gymnasium.make(render_mode=\"rgb_array\")", &err))
        })?;
        self.in_episode = false;
        Ok(())
    }

    fn render(&mut self) -> Result<Frame, EnvError> {
        let (width, height, rgb) = Python::attach(|py| {
            let frame = self.bridge.bind(py).call_method0("render").and_then(|frame| {
                let (width, height, rgb) = frame.extract::<(u32, u32, Bound<'_, PyBytes>)>()?;
                Ok((width, height, rgb.as_bytes().to_vec()))
            });
            frame.map_err(|err| self.python_error(py, "render", &err))
        })?;
        Ok(Frame { width, height, rgb })
    }

    fn render_fps(&self) -> Option<f64> {
        self.render_fps
    }
}

impl Drop for GymEnv {
    fn drop(&mut self) {
        // Gymnasium envs may hold windows, files or simulators; close them as `with env:` would.
        Python::attach(|py| {
            let _ = self.bridge.bind(py).getattr("env").and_then(|env| env.call_method0("close"));
        });
    }
}

fn build(name: &str, options: &toml::Table) -> Result<Box<dyn Env>, ConfigError> {
    let gym_id = name.strip_prefix("gym:").unwrap_or(name);
    Ok(Box::new(GymEnv::new(gym_id, options)?))
}

d2q_framework::inventory::submit! {
    EnvPlugin {
        name: "gym:",
        description: "any Gymnasium env by id (gym:Hopper-v5), run in the venv's Python; [env_options] are gymnasium.make's kwargs",
        build,
    }
}
