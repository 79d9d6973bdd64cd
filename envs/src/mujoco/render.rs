//! Offscreen frames of a native MuJoCo task, drawn as Gymnasium's `render_mode="rgb_array"` draws
//! them (`OffScreenViewer` and `MujocoRenderer` in `gymnasium/envs/mujoco/mujoco_rendering.py`):
//! MuJoCo's own renderer on an EGL context, no window, from the task's default free camera.

use d2q_framework::{EnvError, Frame};
use mujoco_rs::prelude::{MjModel, MjtObjBase};
use mujoco_rs::renderer::{MjRenderer, RendererError};
use mujoco_rs::wrappers::mj_visualization::{MjtCamera, MjvCamera};

use super::sim::MujocoSim;

/// A task's default view: the `DEFAULT_CAMERA_CONFIG` of its Gymnasium v5 file. A field left
/// `None` keeps what Gymnasium's free camera starts with: looking at the median of the geoms'
/// positions from the model's extent, at MuJoCo's default azimuth (90) and elevation (-45).
///
/// Gymnasium also sets `trackbodyid`, which a free camera ignores (only a tracking camera reads
/// it), so the view does not follow the body; `--camera track` does.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DefaultCamera {
    /// Distance from the point looked at.
    pub distance: Option<f64>,
    /// The point looked at.
    pub lookat: Option<[f64; 3]>,
    /// Elevation in degrees (negative: from above).
    pub elevation: Option<f64>,
}

/// An offscreen renderer of one [`MujocoSim`].
pub struct OffscreenView {
    renderer: MjRenderer,
    /// The model the renderer was built from: the sim's with the offscreen buffer grown to the
    /// frame size, as Gymnasium grows `offwidth`/`offheight`.
    _model: MjModel,
    /// Gymnasium's default view (when no camera is named), set at the first frame, when the
    /// geoms stand where the first reset put them.
    default_view: Option<DefaultCamera>,
    width: u32,
    height: u32,
}

impl OffscreenView {
    /// A renderer of `width` x `height` frames of `sim`, from the model's camera named `camera`
    /// or from `default` (the task's Gymnasium view).
    ///
    /// # Errors
    /// One line when the model has no camera of that name, or when no EGL context opens (with
    /// the packages that provide one).
    pub fn new(sim: &MujocoSim, width: u32, height: u32, camera: Option<&str>, default: DefaultCamera) -> Result<Self, EnvError> {
        let id = sim.id();
        if width == 0 || height == 0 {
            return Err(EnvError::Other(format!("{id}: a frame of {width}x{height} pixels is empty; give a width and height of at least 1")));
        }
        let mut model = sim.data().model().clone();
        let global = &mut model.vis_mut().global;
        global.offwidth = global.offwidth.max(width as i32);
        global.offheight = global.offheight.max(height as i32);
        let fixed = match camera {
            None => None,
            Some(name) => Some(
                model
                    .name_to_id(MjtObjBase::mjOBJ_CAMERA, name)
                    .ok_or_else(|| EnvError::Other(format!("{id}: the model has no camera `{name}`; its cameras: {}", camera_names(&model))))?,
            ),
        };
        let renderer = MjRenderer::builder().width(width).height(height).build(&model).map_err(|err| no_context(id, &err))?;
        let mut view = Self { renderer, _model: model, default_view: None, width, height };
        match fixed {
            Some(camera) => view.renderer.set_camera(MjvCamera::new_fixed(camera)),
            None => view.default_view = Some(default),
        }
        Ok(view)
    }

    /// The sim's current state as a frame.
    ///
    /// # Errors
    /// One line when drawing or reading the pixels fails.
    pub fn render(&mut self, sim: &mut MujocoSim) -> Result<Frame, EnvError> {
        let id = sim.id();
        if let Some(default) = self.default_view.take() {
            self.renderer.set_camera(gymnasium_free_camera(sim, default));
        }
        let failed = |err: RendererError| EnvError::Other(format!("{id}: rendering failed: {err}"));
        self.renderer.sync_data(sim.data_mut()).map_err(failed)?;
        self.renderer.render().map_err(failed)?;
        let rgb = self.renderer.rgb_flat().ok_or_else(|| failed(RendererError::RgbDisabled))?.to_vec();
        Ok(Frame { width: self.width, height: self.height, rgb })
    }
}

/// `OffScreenViewer._init_camera` then `MujocoRenderer._set_cam_config`: a free camera looking
/// at the median geom position from the model's extent, then the task's own settings.
fn gymnasium_free_camera(sim: &MujocoSim, default: DefaultCamera) -> MjvCamera {
    let mut camera = MjvCamera { type_: MjtCamera::mjCAMERA_FREE as i32, fixedcamid: -1, ..MjvCamera::default() };
    let positions = sim.data().geom_xpos();
    for axis in 0..3 {
        camera.lookat[axis] = median(positions.iter().map(|p| p[axis]).collect());
    }
    camera.distance = sim.data().model().stat().extent;
    if let Some(distance) = default.distance {
        camera.distance = distance;
    }
    if let Some(lookat) = default.lookat {
        camera.lookat = lookat;
    }
    if let Some(elevation) = default.elevation {
        camera.elevation = elevation;
    }
    camera
}

/// numpy's median: the middle value, or the mean of the two middle ones.
fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    match n {
        0 => 0.0,
        _ if n % 2 == 1 => values[n / 2],
        _ => (values[n / 2 - 1] + values[n / 2]) / 2.0,
    }
}

fn camera_names(model: &MjModel) -> String {
    let names: Vec<String> = (0..model.ffi().ncam as usize).filter_map(|id| model.id_to_name(MjtObjBase::mjOBJ_CAMERA, id).map(str::to_owned)).collect();
    if names.is_empty() {
        "none".to_owned()
    } else {
        names.join(", ")
    }
}

/// Why no frame can be drawn, and how to get an EGL context.
fn no_context(id: &str, err: &RendererError) -> EnvError {
    let detail = match err {
        RendererError::GlutinError(inner) => format!("{err}: {inner}"),
        other => other.to_string(),
    };
    EnvError::CannotRender(format!(
        "{id}: cannot render offscreen, no EGL context opened ({detail}); install EGL with Mesa's software renderer \
         (Debian/Ubuntu: apt install libegl1 libegl-mesa0 libgl1-mesa-dri) or a GPU driver's EGL"
    ))
}

#[cfg(test)]
mod tests {
    use super::median;

    #[test]
    fn median_is_numpys() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(vec![-1.0]), -1.0);
    }
}
