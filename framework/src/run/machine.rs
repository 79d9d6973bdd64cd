//! Which machine ran a run. The same binary, config and seed train to other numbers on another
//! CPU (MKL and the bf16 kernels pick their code by its instruction set, so sums run in another
//! order; docs/results.md), so `machine.log` in the run directory gets one line each time the
//! run starts or resumes: a study that mixes machines can tell which runs trained where.

use std::sync::OnceLock;

use crate::nn::layers::cpuinfo_field;

/// The git commit the running binary was built from, as d2q-cli's build script wrote it
/// (`58a5c03d1e2f`, or `58a5c03d1e2f+changes` for code that differs from it): set once, at start,
/// by the binary ([`set_build_commit`]); unset in a build outside a git checkout.
static BUILD_COMMIT: OnceLock<&'static str> = OnceLock::new();

/// Records the commit [`this_machine`] names. Only the first call counts.
pub fn set_build_commit(commit: &'static str) {
    let _ = BUILD_COMMIT.set(commit);
}

/// The instruction-set flags that change what a run computes: MKL's float32 kernels differ
/// between AVX2 and AVX-512, and bf16 products run natively only with `avx512_bf16` or
/// `amx_bf16`.
const NUMERIC_FLAGS: [&str; 4] = ["avx2", "avx512f", "avx512_bf16", "amx_bf16"];

/// The CPU as one line, from a `/proc/cpuinfo` text: its model name with its family and model
/// numbers (a virtual machine's name, `AMD EPYC`, hides which generation it is: family 23 model 1
/// is a first Zen, with half the float32 throughput per core of family 25's Zen 3), how many
/// logical CPUs it lists, and which of [`NUMERIC_FLAGS`] its first `flags` line has.
pub fn describe_cpu(cpuinfo: &str) -> String {
    let name = cpuinfo_field(cpuinfo, "model name").unwrap_or("unknown CPU");
    let model = match (cpuinfo_field(cpuinfo, "cpu family"), cpuinfo_field(cpuinfo, "model")) {
        (Some(family), Some(number)) => format!("{name} (family {family} model {number})"),
        _ => name.to_owned(),
    };
    let cpus = cpuinfo.lines().filter(|line| line.split_once(':').is_some_and(|(k, _)| k.trim() == "processor")).count();
    let flags: Vec<&str> =
        cpuinfo_field(cpuinfo, "flags").map_or(Vec::new(), |all| NUMERIC_FLAGS.into_iter().filter(|f| all.split_whitespace().any(|g| g == *f)).collect());
    let flags = if flags.is_empty() { format!("none of {}", NUMERIC_FLAGS.join(", ")) } else { flags.join(" ") };
    let plural = if cpus == 1 { "" } else { "s" };
    format!("{model}, {cpus} logical CPU{plural}, flags: {flags}")
}

/// This machine's line for `machine.log`: d2q's version and the commit it was built from (two
/// builds of one version can compute a run to other numbers), the binary when it is not `d2q`
/// itself (a plugin binary: `d2q 0.1.0 commit 58a5c03d1e2f (binary d2q-layernorm)`), and
/// [`describe_cpu`] of its `/proc/cpuinfo` (or the architecture alone where there is none).
pub fn this_machine() -> String {
    let cpu = match std::fs::read_to_string("/proc/cpuinfo") {
        Ok(cpuinfo) => describe_cpu(&cpuinfo),
        Err(_) => format!("{} CPU (no /proc/cpuinfo)", std::env::consts::ARCH),
    };
    let commit = BUILD_COMMIT.get().map_or(String::new(), |commit| format!(" commit {commit}"));
    let binary = plugin_binary().map_or(String::new(), |name| format!(" (binary {name})"));
    format!("d2q {}{commit}{binary}, {cpu}", env!("CARGO_PKG_VERSION"))
}

/// The name of the binary this process runs when it is not `d2q`: a plugin binary, whose runs
/// need it (or another binary with the same plugins) to be read back.
pub fn plugin_binary() -> Option<String> {
    let name = std::env::current_exe().ok()?.file_stem()?.to_str()?.to_owned();
    (name != "d2q").then_some(name)
}

/// The binary a `machine.log` line names (`d2q 0.1.0 (binary d2q-layernorm), ...`); `None` for
/// a run of `d2q` itself.
pub fn binary_of(line: &str) -> Option<&str> {
    let (_, machine) = line.split_once(": ")?;
    let (version, _) = machine.strip_prefix("d2q ")?.split_once(", ")?;
    version.split_once(" (binary ")?.1.strip_suffix(')')
}

/// The commit a `machine.log` line names (`58a5c03d1e2f`, `58a5c03d1e2f+changes`); `None` for a
/// line from before d2q recorded it or from a build outside a git checkout.
pub fn commit_of(line: &str) -> Option<&str> {
    let (_, machine) = line.split_once(": ")?;
    let (version, _) = machine.strip_prefix("d2q ")?.split_once(", ")?;
    version.split_once(" commit ")?.1.split(' ').next()
}

/// What differs between two `machine.log` lines that changes what a run computes: the CPU kind
/// ([`cpu_kind`]) and the d2q commit ([`commit_of`]), each as `A, not B` (`trained`'s first);
/// empty when both agree, and a commit missing from either line is not counted as a difference.
pub fn numeric_differences(trained: &str, here: &str) -> Vec<String> {
    let mut out = Vec::new();
    if let (Some(a), Some(b)) = (cpu_kind(trained), cpu_kind(here)) {
        // Lines from before d2q wrote the family and model numbers name the same CPU without them.
        let without_numbers = |kind: &str| match kind.find(" (family ").and_then(|start| kind[start..].find(')').map(|end| (start, start + end))) {
            Some((start, end)) => format!("{}{}", &kind[..start], &kind[end + 1..]),
            None => kind.to_owned(),
        };
        let numbered = |kind: &str| kind.contains(" (family ");
        let same = if numbered(&a) == numbered(&b) { a == b } else { without_numbers(&a) == without_numbers(&b) };
        if !same {
            out.push(format!("CPU {a}, not {b}"));
        }
    }
    if let (Some(a), Some(b)) = (commit_of(trained), commit_of(here)) {
        if a != b {
            out.push(format!("d2q commit {a}, not {b}"));
        }
    }
    out
}

/// The `machine.log` line of a run that starts or resumes at `step` on this machine:
/// `step N: ` and [`this_machine`]. [`cpu_kind`] reads it back.
pub fn log_line(step: u64) -> String {
    format!("step {step}: {}", this_machine())
}

/// The CPU kind a `machine.log` line names: its model and numeric flags, without the step, d2q's
/// version or the CPU count, which change nothing a run computes. Runs of one kind train the
/// same config and seed to the same numbers. `None` for a line not of the form
/// `step N: d2q VERSION, CPU` ([`log_line`]).
pub fn cpu_kind(line: &str) -> Option<String> {
    let (step, machine) = line.split_once(": ")?;
    step.strip_prefix("step ")?.parse::<u64>().ok()?;
    let (_version, cpu) = machine.strip_prefix("d2q ")?.split_once(", ")?;
    let Some((head, flags)) = cpu.rsplit_once(", flags: ") else { return Some(cpu.trim().to_owned()) };
    let is_count = |count: &str| count.strip_suffix(" logical CPUs").or_else(|| count.strip_suffix(" logical CPU")).is_some_and(|n| n.parse::<usize>().is_ok());
    let model = head.rsplit_once(", ").filter(|(_, count)| is_count(count)).map_or(head, |(model, _)| model);
    Some(format!("{model}, flags: {}", flags.trim()))
}

#[cfg(test)]
mod tests {
    use super::{binary_of, commit_of, cpu_kind, describe_cpu, log_line, numeric_differences, this_machine};

    #[test]
    fn a_cpu_is_described_by_its_model_count_and_numeric_flags() {
        let two_xeons = "processor\t: 0\nmodel name\t: Intel(R) Xeon(R) Processor @ 2.00GHz\nflags\t\t: fpu avx2 avx512f avx512bw\n\n\
                         processor\t: 1\nmodel name\t: Intel(R) Xeon(R) Processor @ 2.00GHz\nflags\t\t: fpu avx2 avx512f avx512bw\n";
        assert_eq!(describe_cpu(two_xeons), "Intel(R) Xeon(R) Processor @ 2.00GHz, 2 logical CPUs, flags: avx2 avx512f");
        let sapphire_rapids = "processor\t: 0\nmodel name\t: Intel(R) Xeon(R) Platinum 8480+\nflags\t\t: avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n";
        assert_eq!(describe_cpu(sapphire_rapids), "Intel(R) Xeon(R) Platinum 8480+, 1 logical CPU, flags: avx2 avx512f avx512_bf16 amx_bf16");
        assert_eq!(describe_cpu("flags\t: fpu amx_bf16x\n"), "unknown CPU, 0 logical CPUs, flags: none of avx2, avx512f, avx512_bf16, amx_bf16");
        let first_zen = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 23\nmodel\t\t: 1\nmodel name\t: AMD EPYC\nflags\t\t: fpu avx2\n";
        assert_eq!(describe_cpu(first_zen), "AMD EPYC (family 23 model 1), 1 logical CPU, flags: avx2");
    }

    #[test]
    fn a_machine_log_line_gives_its_cpu_kind_without_step_version_or_count() {
        let line = "step 55000: d2q 0.1.0, Intel(R) Xeon(R) Processor @ 2.00GHz, 2 logical CPUs, flags: avx2 avx512f";
        assert_eq!(cpu_kind(line).as_deref(), Some("Intel(R) Xeon(R) Processor @ 2.00GHz, flags: avx2 avx512f"));
        let other = "step 0: d2q 0.2.0, Intel(R) Xeon(R) Processor @ 2.00GHz, 16 logical CPUs, flags: avx2 avx512f";
        assert_eq!(cpu_kind(other), cpu_kind(line), "the step, version and CPU count do not change the kind");
        let one = "step 0: d2q 0.1.0, AMD EPYC 7B13, 1 logical CPU, flags: avx2";
        assert_eq!(cpu_kind(one).as_deref(), Some("AMD EPYC 7B13, flags: avx2"));
        assert_eq!(cpu_kind("step 0: d2q 0.1.0, aarch64 CPU (no /proc/cpuinfo)").as_deref(), Some("aarch64 CPU (no /proc/cpuinfo)"));
        let this = cpu_kind(&log_line(0)).expect("this machine's own line parses");
        assert!(!this.contains("logical CPU") && !this.contains("d2q"), "{this}");
        assert_eq!(cpu_kind(&log_line(123_000)), Some(this), "the step does not change the kind");
        assert_eq!(log_line(7), format!("step 7: {}", this_machine()));
        let plugin = "step 0: d2q 0.1.0 (binary d2q-layernorm), AMD EPYC 7B13, 2 logical CPUs, flags: avx2";
        assert_eq!(cpu_kind(plugin), cpu_kind(one), "the binary does not change the kind");
        assert_eq!(binary_of(plugin), Some("d2q-layernorm"));
        assert_eq!(binary_of(one), None);
        let built = "step 0: d2q 0.1.0 commit 58a5c03d1e2f+changes (binary d2q-layernorm), AMD EPYC 7B13, 2 logical CPUs, flags: avx2";
        assert_eq!(cpu_kind(built), cpu_kind(one), "the commit does not change the kind");
        assert_eq!(binary_of(built), Some("d2q-layernorm"));
        assert_eq!(commit_of(built), Some("58a5c03d1e2f+changes"));
        assert_eq!(commit_of("step 0: d2q 0.1.0 commit 58a5c03d1e2f, AMD EPYC 7B13, 1 logical CPU, flags: avx2"), Some("58a5c03d1e2f"));
        assert_eq!(commit_of(one), None);
        assert_eq!(commit_of(plugin), None);
        assert_eq!(binary_of("step 0: d2q 0.1.0 commit 58a5c03d1e2f, AMD EPYC 7B13, 1 logical CPU, flags: avx2"), None);
        assert_eq!(numeric_differences(built, &built.replace("step 0", "step 9")), Vec::<String>::new(), "the step changes nothing");
        assert_eq!(numeric_differences(built, one), Vec::<String>::new(), "a line without a commit is not a difference");
        let other_build = built.replace("58a5c03d1e2f+changes", "62e7670b1c9c");
        assert_eq!(numeric_differences(built, &other_build), ["d2q commit 58a5c03d1e2f+changes, not 62e7670b1c9c"]);
        let xeon = "step 0: d2q 0.1.0 commit 62e7670b1c9c, Intel Xeon, 2 logical CPUs, flags: avx2 avx512f";
        assert_eq!(
            numeric_differences(built, xeon),
            ["CPU AMD EPYC 7B13, flags: avx2, not Intel Xeon, flags: avx2 avx512f", "d2q commit 58a5c03d1e2f+changes, not 62e7670b1c9c"]
        );
        let numbered = "step 0: d2q 0.1.0, AMD EPYC (family 23 model 1), 2 logical CPUs, flags: avx2";
        let unnumbered = "step 0: d2q 0.1.0, AMD EPYC, 2 logical CPUs, flags: avx2";
        assert_eq!(numeric_differences(unnumbered, numbered), Vec::<String>::new(), "a line without the numbers may be the same CPU");
        let intel = "step 0: d2q 0.1.0, Intel(R) Xeon(R) CPU @ 2.20GHz, 2 logical CPUs, flags: avx2";
        let intel_numbered = intel.replace("2.20GHz,", "2.20GHz (family 6 model 79),");
        assert_eq!(numeric_differences(intel, &intel_numbered), Vec::<String>::new(), "a name with parentheses of its own, too");
        assert_eq!(numeric_differences(numbered, &numbered.replace("model 1", "model 49")).len(), 1, "another generation is another kind");
        assert_eq!(cpu_kind(numbered).as_deref(), Some("AMD EPYC (family 23 model 1), flags: avx2"));
        for bad in ["", "d2q 0.1.0, x", "step x: d2q 0.1.0, cpu", "step 0: torch 2.5, cpu", "step 0: d2q 0.1.0"] {
            assert_eq!(cpu_kind(bad), None, "{bad:?}");
        }
    }
}
