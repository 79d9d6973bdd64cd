//! The `uniform` replay buffer plugin: a ring buffer of fixed capacity sampled uniformly with
//! replacement, as in the TD3 reference code.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::api::checkpoint::{f32_bytes, read_f32s_into, State};
use crate::api::replay_buffer::{Batch, ReplayBuffer, ReplayBufferChoice, ReplayBufferConfig, ReplayBufferPlugin, Transition};

impl Default for ReplayBufferChoice {
    /// The TD3 reference's buffer, `"uniform"`.
    fn default() -> Self {
        Self(Box::new(UniformReplayBufferConfig {}))
    }
}

/// A ring buffer of fixed capacity sampled uniformly with replacement, as in the TD3 reference
/// code (`np.random.randint(0, size, batch_size)`).
///
/// Storage is preallocated flat `f32` arrays; sampling gathers rows into reused host buffers and
/// makes one tensor per field.
pub struct UniformReplayBuffer {
    obs_dim: usize,
    act_dim: usize,
    capacity: usize,
    len: usize,
    next: usize,
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<f32>,
    rng: Pcg64,
}

impl UniformReplayBuffer {
    /// An empty buffer for `capacity` transitions; `seed` seeds the sampling generator.
    ///
    /// # Panics
    /// If `capacity` is zero or the memory cannot be had (see [`UniformReplayBuffer::try_new`]).
    pub fn new(capacity: usize, obs_dim: usize, act_dim: usize, seed: u64) -> Self {
        Self::try_new(capacity, obs_dim, act_dim, seed).unwrap_or_else(|e| panic!("{e}"))
    }

    /// [`UniformReplayBuffer::new`], with an allocation that fails (or a size that overflows)
    /// as an error rather than an abort.
    ///
    /// # Panics
    /// If `capacity` is zero.
    pub fn try_new(capacity: usize, obs_dim: usize, act_dim: usize, seed: u64) -> anyhow::Result<Self> {
        assert!(capacity > 0, "replay buffer capacity must be positive");
        let zeros = |width: usize| -> anyhow::Result<Vec<f32>> {
            let too_large = || anyhow::anyhow!("the replay buffer of {capacity} transitions does not fit in memory; lower agent.buffer_size");
            let len = capacity.checked_mul(width).ok_or_else(too_large)?;
            let mut column = Vec::new();
            column.try_reserve_exact(len).map_err(|_| too_large())?;
            column.resize(len, 0.0);
            Ok(column)
        };
        Ok(Self {
            obs_dim,
            act_dim,
            capacity,
            len: 0,
            next: 0,
            obs: zeros(obs_dim)?,
            action: zeros(act_dim)?,
            reward: zeros(1)?,
            next_obs: zeros(obs_dim)?,
            terminated: zeros(1)?,
            rng: Pcg64::seed_from_u64(seed),
        })
    }
}

/// The counters of a [`UniformReplayBuffer`] in a checkpoint (`buffer/meta`).
#[derive(Serialize, Deserialize)]
struct UniformMeta {
    capacity: usize,
    obs_dim: usize,
    act_dim: usize,
    len: usize,
    next: usize,
    rng: Pcg64,
}

/// Sections of a [`UniformReplayBuffer`]'s transitions, with each array's row width.
const FIELDS: [&str; 5] = ["buffer/obs", "buffer/action", "buffer/reward", "buffer/next_obs", "buffer/terminated"];

/// Copies rows `indices` of a row-major `[_, width]` array into one `[indices.len(), width]` tensor.
fn gather_rows(data: &[f32], width: usize, indices: &[usize]) -> Tensor {
    let mut rows = Vec::with_capacity(indices.len() * width);
    for &i in indices {
        rows.extend_from_slice(&data[i * width..(i + 1) * width]);
    }
    Tensor::from_slice(&rows).view([indices.len() as i64, width as i64])
}

impl ReplayBuffer for UniformReplayBuffer {
    fn push(&mut self, t: Transition<'_>) {
        assert_eq!(t.obs.len(), self.obs_dim, "observation length differs from the buffer's");
        assert_eq!(t.action.len(), self.act_dim, "action length differs from the buffer's");
        let i = self.next;
        self.obs[i * self.obs_dim..(i + 1) * self.obs_dim].copy_from_slice(t.obs);
        self.next_obs[i * self.obs_dim..(i + 1) * self.obs_dim].copy_from_slice(t.next_obs);
        self.action[i * self.act_dim..(i + 1) * self.act_dim].copy_from_slice(t.action);
        self.reward[i] = t.reward;
        self.terminated[i] = if t.terminated { 1.0 } else { 0.0 };
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    fn len(&self) -> usize {
        self.len
    }

    fn capacity(&self) -> usize {
        self.capacity
    }

    fn sample(&mut self, batch_size: usize) -> Batch {
        assert!(self.len > 0, "cannot sample from an empty replay buffer");
        let indices: Vec<usize> = (0..batch_size).map(|_| self.rng.random_range(0..self.len)).collect();
        Batch {
            obs: gather_rows(&self.obs, self.obs_dim, &indices),
            action: gather_rows(&self.action, self.act_dim, &indices),
            reward: gather_rows(&self.reward, 1, &indices),
            next_obs: gather_rows(&self.next_obs, self.obs_dim, &indices),
            terminated: gather_rows(&self.terminated, 1, &indices),
        }
    }

    fn checkpoint(&self, state: &mut State, transitions: bool) {
        let meta = UniformMeta { capacity: self.capacity, obs_dim: self.obs_dim, act_dim: self.act_dim, len: self.len, next: self.next, rng: self.rng.clone() };
        state.put_json("buffer/meta", &meta);
        if transitions {
            // Only the filled rows: a ring that has not wrapped holds rows 0..len.
            for (name, (data, width)) in FIELDS.iter().zip(self.fields()) {
                state.put(*name, f32_bytes(&data[..self.len * width]));
            }
        }
    }

    fn restore(&mut self, state: &State) -> anyhow::Result<bool> {
        let meta: UniformMeta = state.json("buffer/meta")?;
        anyhow::ensure!(
            (meta.capacity, meta.obs_dim, meta.act_dim) == (self.capacity, self.obs_dim, self.act_dim),
            "the checkpoint's replay buffer holds {} transitions of {}-dim observations and {}-dim actions, this one {} of {} and {}",
            meta.capacity,
            meta.obs_dim,
            meta.act_dim,
            self.capacity,
            self.obs_dim,
            self.act_dim
        );
        self.rng = meta.rng;
        if !state.contains(FIELDS[0]) {
            (self.len, self.next) = (0, 0);
            return Ok(false);
        }
        let len = meta.len;
        for (name, (_, width)) in FIELDS.iter().zip(self.fields()) {
            let bytes = state.get(name)?;
            anyhow::ensure!(bytes.len() == len * width * 4, "checkpoint section `{name}` holds {} bytes, not {len} rows of {width} floats", bytes.len());
        }
        for (name, field) in FIELDS.iter().zip(self.fields_mut()) {
            // Decoded in place: a full buffer's sections are as large as the buffer itself.
            read_f32s_into(state.get(name)?, &mut field[..]);
        }
        (self.len, self.next) = (len, meta.next);
        Ok(true)
    }
}

impl UniformReplayBuffer {
    /// Each stored array with its row width, in [`FIELDS`]' order.
    fn fields(&self) -> [(&[f32], usize); 5] {
        [(&self.obs, self.obs_dim), (&self.action, self.act_dim), (&self.reward, 1), (&self.next_obs, self.obs_dim), (&self.terminated, 1)]
    }

    fn fields_mut(&mut self) -> [&mut Vec<f32>; 5] {
        [&mut self.obs, &mut self.action, &mut self.reward, &mut self.next_obs, &mut self.terminated]
    }
}

/// The `uniform` replay buffer plugin: [`UniformReplayBuffer`]. It has no options of its own:
/// its capacity is the agent's `buffer_size`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UniformReplayBufferConfig {}

#[typetag::serde(name = "uniform")]
impl ReplayBufferConfig for UniformReplayBufferConfig {
    fn description(&self) -> &'static str {
        "fixed-capacity ring buffer, uniform sampling with replacement (TD3 reference)"
    }

    fn build(&self, capacity: usize, obs_dim: usize, act_dim: usize, seed: u64) -> anyhow::Result<Box<dyn ReplayBuffer>> {
        Ok(Box::new(UniformReplayBuffer::try_new(capacity, obs_dim, act_dim, seed)?))
    }
}

inventory::submit! { ReplayBufferPlugin::of::<UniformReplayBufferConfig>() }

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_buffer_too_large_for_memory_is_an_error_not_an_abort() {
        let config = UniformReplayBufferConfig {};
        let message = |capacity: usize| config.build(capacity, 11, 3, 0).err().expect("an error").to_string();
        assert_eq!(message(usize::MAX / 4), format!("the replay buffer of {} transitions does not fit in memory; lower agent.buffer_size", usize::MAX / 4));
        // Within usize, but more than any allocator gives (2^60 floats).
        assert!(message(1 << 56).starts_with("the replay buffer of 72057594037927936 transitions does not fit"));
        assert!(config.build(10, 11, 3, 0).is_ok());
    }

    #[test]
    fn a_replay_buffer_is_a_name_or_a_table_and_bad_ones_are_named() {
        #[derive(Debug, Deserialize, Serialize)]
        struct Agent {
            replay_buffer: ReplayBufferChoice,
        }
        let parse = |text: &str| crate::api::config_error::parse_table::<Agent>(&toml::from_str(text).unwrap()).map(|a| a.replay_buffer);
        let uniform = parse("replay_buffer = \"uniform\"").unwrap();
        assert_eq!((uniform.name(), &uniform), ("uniform", &ReplayBufferChoice::default()));
        assert_eq!(parse("replay_buffer = { type = \"uniform\" }").unwrap(), uniform);
        assert_eq!(toml::to_string(&Agent { replay_buffer: uniform.clone() }).unwrap().trim(), "replay_buffer = \"uniform\"");
        let buffer = uniform.0.build(7, 3, 2, 0).unwrap();
        assert_eq!((buffer.capacity(), buffer.len()), (7, 0));
        let err = parse("replay_buffer = \"prioritized\"").unwrap_err();
        assert_eq!((err.path.as_str(), err.message.as_str()), ("replay_buffer", "unknown replay buffer `prioritized`; known: uniform"));
        let err = parse("replay_buffer = { type = \"uniform\", alpha = 0.6 }").unwrap_err();
        assert_eq!(err.message, "unknown option `alpha`, this plugin has no options");
    }

    fn push_numbered(buffer: &mut UniformReplayBuffer, k: f32) {
        buffer.push(Transition { obs: &[k, -k], action: &[k / 10.0], reward: k, next_obs: &[k + 1.0, 0.0], terminated: k == 2.0 });
    }

    #[test]
    fn sampled_rows_stay_together() {
        let mut buffer = UniformReplayBuffer::new(10, 2, 1, 0);
        for k in 0..5 {
            push_numbered(&mut buffer, k as f32);
        }
        let batch = buffer.sample(64);
        assert_eq!(batch.obs.size(), vec![64, 2]);
        assert_eq!(batch.action.size(), vec![64, 1]);
        assert_eq!(batch.reward.size(), vec![64, 1]);
        assert_eq!(batch.terminated.size(), vec![64, 1]);
        let obs = Vec::<f32>::try_from(batch.obs.flatten(0, -1)).unwrap();
        let reward = Vec::<f32>::try_from(batch.reward.flatten(0, -1)).unwrap();
        let action = Vec::<f32>::try_from(batch.action.flatten(0, -1)).unwrap();
        let next = Vec::<f32>::try_from(batch.next_obs.flatten(0, -1)).unwrap();
        let done = Vec::<f32>::try_from(batch.terminated.flatten(0, -1)).unwrap();
        for i in 0..64 {
            let k = reward[i];
            assert!((0.0..5.0).contains(&k), "only stored rows are sampled");
            assert_eq!([obs[2 * i], obs[2 * i + 1]], [k, -k]);
            assert_eq!(action[i], k / 10.0);
            assert_eq!(next[2 * i], k + 1.0);
            assert_eq!(done[i], if k == 2.0 { 1.0 } else { 0.0 });
        }
    }

    #[test]
    fn ring_overwrites_oldest_when_full() {
        let mut buffer = UniformReplayBuffer::new(3, 2, 1, 1);
        for k in 0..5 {
            push_numbered(&mut buffer, k as f32);
        }
        assert_eq!(buffer.len(), 3);
        let rewards = Vec::<f32>::try_from(buffer.sample(200).reward.flatten(0, -1)).unwrap();
        for k in [0.0, 1.0] {
            assert!(!rewards.contains(&k), "transition {k} was evicted");
        }
        for k in [2.0, 3.0, 4.0] {
            assert!(rewards.contains(&k), "transition {k} is still stored and gets sampled");
        }
    }

    #[test]
    fn checkpoint_restores_transitions_and_the_sampling_stream() {
        let mut original = UniformReplayBuffer::new(4, 2, 1, 3);
        for k in 0..6 {
            push_numbered(&mut original, k as f32);
        }
        original.sample(5);
        let mut state = State::new();
        original.checkpoint(&mut state, true);
        let mut restored = UniformReplayBuffer::new(4, 2, 1, 99);
        assert!(restored.restore(&state).unwrap());
        assert_eq!(restored.len(), 4);
        for _ in 0..3 {
            let (a, b) = (original.sample(8), restored.sample(8));
            assert_eq!((a.obs, a.action, a.reward), (b.obs, b.action, b.reward));
            assert_eq!((a.next_obs, a.terminated), (b.next_obs, b.terminated));
        }
        // The next push lands in the same slot in both: the ring position was restored.
        push_numbered(&mut original, 9.0);
        push_numbered(&mut restored, 9.0);
        assert_eq!(original.reward, restored.reward);

        let mut without = State::new();
        original.checkpoint(&mut without, false);
        let mut empty = UniformReplayBuffer::new(4, 2, 1, 0);
        assert!(!empty.restore(&without).unwrap());
        assert!(empty.is_empty());
        let err = UniformReplayBuffer::new(5, 2, 1, 0).restore(&state).unwrap_err().to_string();
        assert!(err.contains("holds 4 transitions"), "{err}");
    }

    #[test]
    fn same_seed_same_samples() {
        let mut a = UniformReplayBuffer::new(100, 2, 1, 7);
        let mut b = UniformReplayBuffer::new(100, 2, 1, 7);
        for k in 0..50 {
            push_numbered(&mut a, k as f32);
            push_numbered(&mut b, k as f32);
        }
        assert_eq!(a.sample(32).reward, b.sample(32).reward);
    }
}
