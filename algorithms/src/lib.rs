//! d2q's algorithm plugins, registered by name: `td3`, `d2q`, `ddpg`, and the slow references
//! `td3-autograd` and `d2q-autograd` the fast path is checked against.
//!
//! Each algorithm is one file that reads top to bottom, CleanRL-style, and cites the equations it
//! implements. They share the deterministic actor ([`actor::Actor`]) and the framework's critics.

pub mod actor;
pub mod actor_critic;
mod algorithm_plugin;
pub mod autograd_reference;
pub mod d2q;
pub mod ddpg;
pub mod gaussian_actor;
pub mod hyperparameters;
pub mod networks;
pub mod sac;
pub mod td3;

#[cfg(test)]
mod test_support;

/// Makes sure this crate's registrations are linked into a binary.
///
/// The linker drops a crate that nothing references, and its `inventory` registrations with it;
/// a binary that selects algorithms by name calls this once.
pub fn link() {}
