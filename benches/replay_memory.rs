//! Memory of a full 1M-transition replay buffer at Ant-v5's sizes (105-dim observations,
//! 8-dim actions): fills the buffer and prints the process's resident memory before and after;
//! then writes and reads back a checkpoint of it, with the time, the file size and the peak
//! memory.
//!
//! `cargo run --release -p d2q-benches --bin replay_memory`

use std::time::Instant;

use d2q_framework::checkpoint::State;
use d2q_framework::{ReplayBuffer, Transition, UniformReplayBuffer};

/// A field of /proc/self/status in MiB (`VmRSS`: resident now, `VmHWM`: peak).
fn status_mib(field: &str) -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let kib: f64 = status.lines().find(|l| l.starts_with(field)).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse().ok()).unwrap_or(0.0);
    kib / 1024.0
}

fn rss_mib() -> f64 {
    status_mib("VmRSS:")
}

fn main() {
    const CAPACITY: usize = 1_000_000;
    const OBS: usize = 105;
    const ACT: usize = 8;
    let before = rss_mib();
    let mut buffer = UniformReplayBuffer::new(CAPACITY, OBS, ACT, 0);
    let obs = vec![0.5f32; OBS];
    let action = vec![0.1f32; ACT];
    for i in 0..CAPACITY {
        buffer.push(Transition { obs: &obs, action: &action, reward: i as f32, next_obs: &obs, terminated: false });
    }
    let after = rss_mib();
    let expected = (CAPACITY * (2 * OBS + ACT + 2) * 4) as f64 / (1024.0 * 1024.0);
    println!("1M Ant-v5 transitions: {:.0} MiB resident for the buffer ({:.0} MiB before, {:.0} MiB after; 4 bytes x (2 x {OBS} + {ACT} + 2) x 1M = {expected:.0} MiB)", after - before, before, after);
    assert_eq!(buffer.len(), CAPACITY);

    let path = std::env::temp_dir().join(format!("d2q-replay-memory-{}.ckpt", std::process::id()));
    let started = Instant::now();
    let mut state = State::new();
    buffer.checkpoint(&mut state, true);
    state.write(&path).expect("the checkpoint is written");
    drop(state);
    let written = started.elapsed().as_secs_f64();
    let size = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0) as f64 / (1024.0 * 1024.0);
    let started = Instant::now();
    let state = State::read(&path).expect("the checkpoint reads back");
    let mut restored = UniformReplayBuffer::new(CAPACITY, OBS, ACT, 1);
    assert!(restored.restore(&state).expect("the buffer restores"));
    let read = started.elapsed().as_secs_f64();
    let _ = std::fs::remove_file(&path);
    println!(
        "its checkpoint: {size:.0} MiB, written (fsync included) in {written:.1} s, read and restored in {read:.1} s; peak resident {:.0} MiB",
        status_mib("VmHWM:")
    );
}
