//! d2q's native environments, each registered by its Gymnasium id.
//!
//! Environment code speaks plain `f64` slices through [`d2q_framework::Env`] and uses no tensors.

pub mod gym_bridge;
pub mod mujoco;
pub mod option_checks;
pub mod pendulum;
pub mod venv;

pub use gym_bridge::GymEnv;
pub use pendulum::Pendulum;

/// Makes sure this crate's env registrations are linked into a binary.
///
/// The linker drops a crate that nothing references, and its `inventory` registrations with it;
/// a binary that selects envs by name calls this once.
pub fn link() {}
