//! What a run will hold in memory, estimated from its config before anything is allocated, and
//! what the machine allows: a run that cannot fit is refused with one line instead of an abort,
//! a panic in libtorch or the kernel's out-of-memory killer.

use crate::api::config_error::ConfigError;

/// One part of a run's memory: what it is, its bytes, and the key that sizes it.
#[derive(Clone, Debug, PartialEq)]
pub struct MemoryNeed {
    /// What holds the memory ("the replay buffer").
    pub what: &'static str,
    /// Its bytes.
    pub bytes: u64,
    /// The config key that sizes it (`agent.buffer_size`).
    pub key: &'static str,
}

/// The bytes of float32 parameters, their target copies and Adam's two moments for networks of
/// `params` parameters: four copies.
pub fn trained_network_bytes(params: u64) -> u64 {
    params.saturating_mul(4 * 4)
}

/// Parameters of an MLP `input -> hidden... -> output` (weights and biases).
pub fn mlp_params(input: usize, hidden: &[i64], output: usize) -> u64 {
    let mut widths = vec![input as u64];
    widths.extend(hidden.iter().map(|&h| h.max(0) as u64));
    widths.push(output as u64);
    widths.windows(2).map(|w| w[0].saturating_mul(w[1]).saturating_add(w[1])).fold(0u64, u64::saturating_add)
}

/// What the process may use: the cgroup's memory limit where one is set, else the kernel's
/// `MemAvailable`; `None` where neither can be read.
pub fn allowed_bytes() -> Option<u64> {
    let cgroup = std::fs::read_to_string("/sys/fs/cgroup/memory.max").ok().and_then(|text| text.trim().parse::<u64>().ok());
    let available = std::fs::read_to_string("/proc/meminfo").ok().and_then(|text| {
        let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
        line.split_whitespace().nth(1)?.parse::<u64>().ok().map(|kib| kib * 1024)
    });
    match (cgroup, available) {
        (Some(limit), Some(available)) => Some(limit.min(available)),
        (limit, available) => limit.or(available),
    }
}

/// The total of `needs`, or an error at the key of the largest need when the total exceeds
/// `allowed`: `agent.buffer_size`: needs about 1.1 TiB for the replay buffer; this machine
/// allows about 22 GiB: lower agent.buffer_size`.
///
/// # Errors
/// When the needs do not fit.
pub fn check(needs: &[MemoryNeed], allowed: Option<u64>) -> Result<u64, ConfigError> {
    let total = needs.iter().map(|n| n.bytes).fold(0u64, u64::saturating_add);
    let (Some(allowed), Some(largest)) = (allowed, needs.iter().max_by_key(|n| n.bytes)) else {
        return Ok(total);
    };
    if total <= allowed {
        return Ok(total);
    }
    let rest = if total - largest.bytes > largest.bytes / 10 { format!(" (about {} in all)", human(total)) } else { String::new() };
    Err(ConfigError::new(
        largest.key,
        format!("needs about {} for {}{rest}; this machine allows about {}: lower {}", human(largest.bytes), largest.what, human(allowed), largest.key),
    ))
}

/// Bytes as a person reads them: `1.1 TiB`, `22 GiB`, `840 MiB`.
pub fn human(bytes: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut value = bytes as f64;
    let mut unit = 0;
    while value >= 1024.0 && unit + 1 < UNITS.len() {
        value /= 1024.0;
        unit += 1;
    }
    if value >= 10.0 || unit == 0 {
        format!("{value:.0} {}", UNITS[unit])
    } else {
        format!("{value:.1} {}", UNITS[unit])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn network_parameters_and_bytes_by_hand() {
        // 11 -> 400 -> 300 -> 3: 11*400+400 + 400*300+300 + 300*3+3.
        assert_eq!(mlp_params(11, &[400, 300], 3), 4400 + 400 + 120_000 + 300 + 900 + 3);
        assert_eq!(trained_network_bytes(10), 160);
    }

    #[test]
    fn a_run_that_does_not_fit_is_refused_at_its_largest_part() {
        let needs = [
            MemoryNeed { what: "the replay buffer", bytes: 1200 << 30, key: "agent.buffer_size" },
            MemoryNeed { what: "the networks", bytes: 8 << 20, key: "agent.hidden" },
        ];
        assert_eq!(check(&needs, None), Ok((1200 << 30) + (8 << 20)), "no limit known: nothing refused");
        assert!(check(&needs, Some(2 << 40)).is_ok());
        let err = check(&needs, Some(22 << 30)).unwrap_err();
        assert_eq!(err.path, "agent.buffer_size");
        assert_eq!(err.message, "needs about 1.2 TiB for the replay buffer; this machine allows about 22 GiB: lower agent.buffer_size");
        let both = [MemoryNeed { bytes: 10 << 30, ..needs[0].clone() }, MemoryNeed { bytes: 10 << 30, ..needs[1].clone() }];
        assert!(check(&both, Some(12 << 30)).unwrap_err().message.contains("(about 20 GiB in all)"), "the total where other parts weigh");
    }

    #[test]
    fn bytes_read_as_people_write_them() {
        assert_eq!((human(512), human(1536), human(840 << 20), human(22 << 30)), ("512 B".into(), "1.5 KiB".into(), "840 MiB".into(), "22 GiB".into()));
    }
}
