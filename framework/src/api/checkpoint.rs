//! Checkpoints: everything a run needs to continue exactly where it stopped, in one file.
//!
//! A checkpoint is a set of named sections of bytes ([`State`]): the agent's networks, target
//! networks and optimizer moments (as tensors), its random generators and counters (as JSON),
//! the replay buffer, and the trainer's own counters. On disk:
//!
//! ```text
//! magic "D2QCKPT\0" | format version: u32 LE | section count: u32 LE
//! per section: name length: u32 LE | name (UTF-8) | data length: u64 LE | data
//! CRC-32 of every byte before it: u32 LE
//! ```
//!
//! Tensor sections are safetensors buffers (the format of a run's final weights), with their
//! tensors' order in the metadata; sections in the earlier layout of their own still read.
//!
//! Files are written atomically (a temporary file in the same folder, fsync, rename, fsync of
//! the folder), so a crash leaves either the old set of checkpoints or the new one, never a
//! half-written file under a checkpoint's name. A truncated or corrupted file fails its length
//! or checksum check on reading, with a message that says which file and what to do.

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::run::atomic_write::{is_temporary_of, PendingFile};

/// Version of the file layout and of the sections' meaning; bumped when either changes.
pub const FORMAT_VERSION: u32 = 1;

const MAGIC: &[u8; 8] = b"D2QCKPT\0";

/// Folder of a run directory that holds its checkpoints.
pub const CHECKPOINT_DIR: &str = "checkpoints";

/// The contents of a checkpoint: named sections of bytes, with helpers for JSON and tensors.
///
/// Names are paths by convention (`trainer`, `agent/actor`, `buffer`), so that a plugin's
/// sections do not collide with the trainer's.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct State {
    sections: BTreeMap<String, Vec<u8>>,
}

/// How one tensor of a tensor section is laid out after the section's header.
#[derive(Debug, Serialize, Deserialize)]
struct TensorEntry {
    name: String,
    kind: String,
    shape: Vec<i64>,
}

fn kind_name(kind: Kind) -> anyhow::Result<&'static str> {
    Ok(match kind {
        Kind::Float => "f32",
        Kind::Double => "f64",
        Kind::Int64 => "i64",
        Kind::BFloat16 => "bf16",
        other => anyhow::bail!("checkpoints hold f32, f64, i64 and bf16 tensors, not {other:?}"),
    })
}

fn kind_of(name: &str) -> anyhow::Result<Kind> {
    Ok(match name {
        "f32" => Kind::Float,
        "f64" => Kind::Double,
        "i64" => Kind::Int64,
        "bf16" => Kind::BFloat16,
        other => anyhow::bail!("unknown tensor kind {other:?}"),
    })
}

/// The safetensors metadata key under which a tensor section keeps its tensors' order.
const ORDER_KEY: &str = "d2q.order";

/// A tensor's bytes, as safetensors serialises them.
struct TensorBytes {
    data: Vec<u8>,
    shape: Vec<usize>,
    dtype: safetensors::Dtype,
}

impl TensorBytes {
    fn new(tensor: &Tensor) -> anyhow::Result<Self> {
        let dtype = match kind_name(tensor.kind())? {
            "f32" => safetensors::Dtype::F32,
            "f64" => safetensors::Dtype::F64,
            "i64" => safetensors::Dtype::I64,
            _ => safetensors::Dtype::BF16,
        };
        let tensor = tensor.detach().to_device(Device::Cpu).contiguous();
        let mut data = vec![0; tensor.numel() * tensor.kind().elt_size_in_bytes()];
        tensor.copy_data_u8(&mut data, tensor.numel());
        Ok(Self { data, shape: tensor.size().iter().map(|&d| d as usize).collect(), dtype })
    }
}

impl safetensors::View for TensorBytes {
    fn dtype(&self) -> safetensors::Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        std::borrow::Cow::Borrowed(&self.data)
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

/// Tensors of a section in the layout of the first checkpoints (a u64 header length, a JSON list
/// of `{name, kind, shape}`, the data in that order), so those checkpoints still resume.
fn legacy_tensors(bytes: &[u8]) -> Option<Vec<(String, Tensor)>> {
    let header_len = u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?) as usize;
    let entries: Vec<TensorEntry> = serde_json::from_slice(bytes.get(8..8 + header_len)?).ok()?;
    let mut offset = 8 + header_len;
    let mut tensors = Vec::with_capacity(entries.len());
    for entry in entries {
        let kind = kind_of(&entry.kind).ok()?;
        let len = entry.shape.iter().product::<i64>() as usize * kind.elt_size_in_bytes();
        tensors.push((entry.name, Tensor::from_data_size(bytes.get(offset..offset + len)?, &entry.shape, kind)));
        offset += len;
    }
    (offset == bytes.len()).then_some(tensors)
}

impl State {
    /// An empty state.
    pub fn new() -> Self {
        Self::default()
    }

    /// Stores `bytes` under `name`, replacing a section of that name.
    pub fn put(&mut self, name: impl Into<String>, bytes: Vec<u8>) {
        self.sections.insert(name.into(), bytes);
    }

    /// The bytes stored under `name`.
    ///
    /// # Errors
    /// If there is no such section (a checkpoint written by another algorithm or version).
    pub fn get(&self, name: &str) -> anyhow::Result<&[u8]> {
        self.sections
            .get(name)
            .map(Vec::as_slice)
            .ok_or_else(|| anyhow::anyhow!("the checkpoint has no `{name}` section (was it written by another algorithm?)"))
    }

    /// Whether a section `name` is stored.
    pub fn contains(&self, name: &str) -> bool {
        self.sections.contains_key(name)
    }

    /// Every section name, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.sections.keys().map(String::as_str)
    }

    /// Stores `value` as JSON under `name` (counters, random generator states, small settings).
    pub fn put_json<T: Serialize>(&mut self, name: impl Into<String>, value: &T) {
        self.put(name, serde_json::to_vec(value).expect("checkpoint values serialise to JSON"));
    }

    /// Reads the JSON section `name`.
    pub fn json<T: DeserializeOwned>(&self, name: &str) -> anyhow::Result<T> {
        serde_json::from_slice(self.get(name)?).with_context(|| format!("checkpoint section `{name}` does not parse"))
    }

    /// Stores named tensors under `name`, bit for bit (each copied to the CPU first), as a
    /// safetensors buffer whose metadata keeps their order.
    ///
    /// # Errors
    /// If a tensor's kind is not one a checkpoint holds (f32, f64, i64, bf16).
    pub fn put_tensors<'a>(&mut self, name: impl Into<String>, tensors: impl IntoIterator<Item = (&'a str, &'a Tensor)>) -> anyhow::Result<()> {
        let mut views = Vec::new();
        for (tensor_name, tensor) in tensors {
            views.push((tensor_name.to_owned(), TensorBytes::new(tensor)?));
        }
        let order = serde_json::to_string(&views.iter().map(|(n, _)| n).collect::<Vec<_>>()).expect("names serialise");
        let metadata = Some(std::collections::HashMap::from([(ORDER_KEY.to_owned(), order)]));
        let bytes = safetensors::serialize(views, &metadata).map_err(|e| anyhow::anyhow!("cannot store tensors: {e:?}"))?;
        self.put(name, bytes);
        Ok(())
    }

    /// Reads the named tensors of section `name` (on the CPU), in the order they were stored.
    pub fn tensors(&self, name: &str) -> anyhow::Result<Vec<(String, Tensor)>> {
        let bytes = self.get(name)?;
        let bad = || anyhow::anyhow!("checkpoint section `{name}` is malformed");
        // A JSON list after the header length: the layout before safetensors (format 1 as first written).
        if bytes.get(8) == Some(&b'[') {
            return legacy_tensors(bytes).ok_or_else(bad);
        }
        let (_, metadata) = safetensors::SafeTensors::read_metadata(bytes).map_err(|_| bad())?;
        let order: Vec<String> = metadata.metadata().as_ref().and_then(|m| serde_json::from_str(m.get(ORDER_KEY)?).ok()).ok_or_else(bad)?;
        let tensors = safetensors::SafeTensors::deserialize(bytes).map_err(|_| bad())?;
        order
            .into_iter()
            .map(|tensor_name| {
                let view = tensors.tensor(&tensor_name).map_err(|_| bad())?;
                let kind = match view.dtype() {
                    safetensors::Dtype::F32 => Kind::Float,
                    safetensors::Dtype::F64 => Kind::Double,
                    safetensors::Dtype::I64 => Kind::Int64,
                    safetensors::Dtype::BF16 => Kind::BFloat16,
                    _ => return Err(bad()),
                };
                let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
                Ok((tensor_name, Tensor::from_data_size(view.data(), &shape, kind)))
            })
            .collect()
    }

    /// Stores every variable of `vs` (sorted by name) as the tensor section `name`.
    pub fn put_var_store(&mut self, name: impl Into<String>, vs: &tch::nn::VarStore) -> anyhow::Result<()> {
        let mut variables: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        variables.sort_by(|a, b| a.0.cmp(&b.0));
        self.put_tensors(name, variables.iter().map(|(n, t)| (n.as_str(), t)))
    }

    /// Copies the tensor section `name` into the variables of `vs`, which must have exactly the
    /// same names and shapes (a store built from the same config).
    pub fn load_var_store(&self, name: &str, vs: &mut tch::nn::VarStore) -> anyhow::Result<()> {
        let saved = self.tensors(name)?;
        let mut variables = vs.variables();
        anyhow::ensure!(
            saved.len() == variables.len(),
            "checkpoint section `{name}` holds {} tensors, the network here has {}: the checkpoint was written for other network sizes",
            saved.len(),
            variables.len()
        );
        tch::no_grad(|| {
            for (var_name, tensor) in &saved {
                let Some(variable) = variables.get_mut(var_name) else {
                    anyhow::bail!("checkpoint section `{name}` has `{var_name}`, which the network here lacks");
                };
                anyhow::ensure!(
                    variable.size() == tensor.size(),
                    "checkpoint section `{name}`: `{var_name}` is {:?} there and {:?} here: the checkpoint was written for other network sizes",
                    tensor.size(),
                    variable.size()
                );
                variable.copy_(tensor);
            }
            Ok(())
        })
    }

    /// Writes the state to `path` all or nothing ([`crate::run::atomic_write`]): a failed
    /// write leaves the previous checkpoint of that name, if any, whole.
    pub fn write(&self, path: &Path) -> anyhow::Result<()> {
        let write = |file: &mut BufWriter<File>| -> std::io::Result<()> {
            let mut out = ChecksumWriter { inner: file, crc: crc32fast::Hasher::new() };
            out.write_all(MAGIC)?;
            out.write_all(&FORMAT_VERSION.to_le_bytes())?;
            out.write_all(&(self.sections.len() as u32).to_le_bytes())?;
            for (name, data) in &self.sections {
                out.write_all(&(name.len() as u32).to_le_bytes())?;
                out.write_all(name.as_bytes())?;
                out.write_all(&(data.len() as u64).to_le_bytes())?;
                out.write_all(data)?;
            }
            let crc = out.crc.finalize();
            out.inner.write_all(&crc.to_le_bytes())
        };
        PendingFile::write(path, write).and_then(PendingFile::commit).map_err(|err| anyhow::anyhow!("cannot write checkpoint {}: {err}", path.display()))
    }

    /// Reads and verifies a checkpoint written by [`State::write`].
    ///
    /// # Errors
    /// One line naming the file when it cannot be read, is not a checkpoint, has another
    /// format version, is truncated, or fails its checksum.
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let bytes = fs::read(path).with_context(|| format!("cannot read checkpoint {}", path.display()))?;
        Self::parse(&bytes).map_err(|problem| anyhow::anyhow!("checkpoint {} {problem}", path.display()))
    }

    fn parse(bytes: &[u8]) -> Result<Self, String> {
        const TRUNCATED: &str = "is truncated (the run was probably killed while writing it)";
        if bytes.len() < MAGIC.len() + 12 || &bytes[..MAGIC.len()] != MAGIC {
            return Err(if MAGIC.starts_with(&bytes[..bytes.len().min(MAGIC.len())]) { TRUNCATED.into() } else { "is not a d2q checkpoint".into() });
        }
        let (body, crc) = bytes.split_at(bytes.len() - 4);
        let mut reader = ByteReader { bytes: &body[MAGIC.len()..] };
        let version = reader.u32().ok_or(TRUNCATED)?;
        if version != FORMAT_VERSION {
            return Err(format!("has format version {version}; this d2q reads version {FORMAT_VERSION}"));
        }
        let count = reader.u32().ok_or(TRUNCATED)?;
        let mut sections = BTreeMap::new();
        for _ in 0..count {
            let name_len = reader.u32().ok_or(TRUNCATED)? as usize;
            let name = reader.take(name_len).ok_or(TRUNCATED)?;
            let data_len = reader.u64().ok_or(TRUNCATED)? as usize;
            let data = reader.take(data_len).ok_or(TRUNCATED)?;
            let name = String::from_utf8(name.to_vec()).map_err(|_| "is corrupt (a section name is not UTF-8)".to_owned())?;
            sections.insert(name, data.to_vec());
        }
        if !reader.bytes.is_empty() {
            return Err("is corrupt (bytes after the last section)".into());
        }
        if crc32fast::hash(body).to_le_bytes() != crc {
            return Err("is corrupt (checksum mismatch)".into());
        }
        Ok(Self { sections })
    }
}

/// A writer that also feeds every byte to a CRC-32.
struct ChecksumWriter<W> {
    inner: W,
    crc: crc32fast::Hasher,
}

impl<W: Write> Write for ChecksumWriter<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.crc.update(&buf[..n]);
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

struct ByteReader<'a> {
    bytes: &'a [u8],
}

impl<'a> ByteReader<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        if n > self.bytes.len() {
            return None;
        }
        let (head, rest) = self.bytes.split_at(n);
        self.bytes = rest;
        Some(head)
    }

    fn u32(&mut self) -> Option<u32> {
        Some(u32::from_le_bytes(self.take(4)?.try_into().ok()?))
    }

    fn u64(&mut self) -> Option<u64> {
        Some(u64::from_le_bytes(self.take(8)?.try_into().ok()?))
    }
}

/// Encodes `f32`s as little-endian bytes (replay buffer arrays).
pub fn f32_bytes(values: &[f32]) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(values.len() * 4);
    for value in values {
        bytes.extend_from_slice(&value.to_le_bytes());
    }
    bytes
}

/// Decodes the little-endian `f32`s of `bytes` into the front of `out` (which must be long
/// enough); the check of the byte count is the caller's.
pub fn read_f32s_into(bytes: &[u8], out: &mut [f32]) {
    for (value, chunk) in out.iter_mut().zip(bytes.chunks_exact(4)) {
        *value = f32::from_le_bytes(chunk.try_into().expect("chunks of 4"));
    }
}

/// Decodes little-endian `f32`s written by [`f32_bytes`].
///
/// # Errors
/// If the byte count is not a multiple of 4.
pub fn f32s(bytes: &[u8]) -> anyhow::Result<Vec<f32>> {
    anyhow::ensure!(bytes.len().is_multiple_of(4), "a float32 array has {} bytes, not a multiple of 4", bytes.len());
    let mut values = vec![0.0; bytes.len() / 4];
    read_f32s_into(bytes, &mut values);
    Ok(values)
}

/// The checkpoints of one run directory, `checkpoints/step-<step>.ckpt`, newest last.
#[derive(Clone, Debug)]
pub struct Checkpoints {
    dir: PathBuf,
    keep: usize,
}

impl Checkpoints {
    /// The checkpoints under `run_dir`, keeping the newest `keep` (at least 1) when saving.
    pub fn new(run_dir: &Path, keep: usize) -> Self {
        Self { dir: run_dir.join(CHECKPOINT_DIR), keep: keep.max(1) }
    }

    /// The folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The file of the checkpoint at `step`.
    pub fn path(&self, step: u64) -> PathBuf {
        self.dir.join(format!("step-{step:012}.ckpt"))
    }

    /// Every checkpoint file with its step, oldest first (temporary files are ignored).
    pub fn list(&self) -> anyhow::Result<Vec<(u64, PathBuf)>> {
        let entries = match fs::read_dir(&self.dir) {
            Ok(entries) => entries,
            Err(err) if err.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(err) => return Err(err).with_context(|| format!("cannot list {}", self.dir.display())),
        };
        let mut found = Vec::new();
        for entry in entries {
            let path = entry?.path();
            let step = path.file_name().and_then(|n| n.to_str()).and_then(|n| n.strip_prefix("step-")?.strip_suffix(".ckpt")?.parse::<u64>().ok());
            if let Some(step) = step {
                found.push((step, path));
            }
        }
        found.sort();
        Ok(found)
    }

    /// Writes `state` as the checkpoint of `step`, then removes all but the newest `keep`.
    pub fn save(&self, step: u64, state: &State) -> anyhow::Result<PathBuf> {
        fs::create_dir_all(&self.dir).with_context(|| format!("cannot create {}", self.dir.display()))?;
        let path = self.path(step);
        state.write(&path)?;
        self.prune(self.keep)?;
        Ok(path)
    }

    /// Removes all but the newest `keep` checkpoints (0: all of them), and the temporary file
    /// of a write that a kill interrupted.
    pub fn prune(&self, keep: usize) -> anyhow::Result<()> {
        if let Ok(entries) = fs::read_dir(&self.dir) {
            for path in entries.flatten().map(|e| e.path()) {
                // `.step-N.ckpt.tmp` is what versions before the shared atomic write left.
                if path
                    .file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| is_temporary_of(n, "step-", ".ckpt") || (n.starts_with(".step-") && n.ends_with(".ckpt.tmp")))
                {
                    let _ = fs::remove_file(path);
                }
            }
        }
        let all = self.list()?;
        for (_, old) in &all[..all.len().saturating_sub(keep)] {
            fs::remove_file(old).with_context(|| format!("cannot remove old checkpoint {}", old.display()))?;
        }
        Ok(())
    }

    /// The newest checkpoint that reads and verifies, with its step. A newer one that fails is
    /// reported on stderr and skipped (it is left on disk, for inspection).
    ///
    /// # Errors
    /// When there is no checkpoint, or none verifies (the message names the newest one's problem).
    pub fn latest_good(&self) -> anyhow::Result<(u64, PathBuf, State)> {
        let all = self.list()?;
        let mut newest_problem = None;
        for (step, path) in all.iter().rev() {
            match State::read(path) {
                Ok(state) => {
                    if let Some(problem) = &newest_problem {
                        eprintln!("warning: {problem}; resuming from the older {} instead", path.display());
                    }
                    return Ok((*step, path.clone(), state));
                }
                Err(err) => {
                    newest_problem.get_or_insert(format!("{err:#}"));
                }
            }
        }
        match newest_problem {
            Some(problem) => anyhow::bail!("{problem}; no earlier checkpoint verifies, so the run cannot be resumed (start it again with --force)"),
            None => anyhow::bail!("{} holds no checkpoint to resume from (a run writes one every `checkpoint_every` steps)", self.dir.display()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_state() -> State {
        let mut state = State::new();
        state.put_json("trainer", &serde_json::json!({"step": 42, "seed": u64::MAX}));
        let w = Tensor::from_slice(&[1.5f32, -0.0, f32::MIN_POSITIVE, 3.0e38]).view([2, 2]);
        let steps = Tensor::from_slice(&[7i64]);
        state.put_tensors("agent/actor", [("w", &w), ("steps", &steps)]).unwrap();
        state.put("buffer", f32_bytes(&[0.25, 1.0 / 3.0]));
        state
    }

    #[test]
    fn tensor_sections_are_safetensors_and_the_earlier_layout_still_reads() {
        let state = sample_state();
        let bytes = state.get("agent/actor").unwrap();
        let parsed = safetensors::SafeTensors::deserialize(bytes).expect("a safetensors buffer");
        let mut names = parsed.names();
        names.sort();
        assert_eq!(names, ["steps", "w"]);
        assert_eq!(parsed.tensor("w").unwrap().shape(), [2, 2]);

        // The first checkpoints' layout: u64 header length, JSON list of entries, the data.
        let header = br#"[{"name":"b","kind":"f32","shape":[2]},{"name":"a","kind":"i64","shape":[1]}]"#;
        let mut legacy = (header.len() as u64).to_le_bytes().to_vec();
        legacy.extend_from_slice(header);
        legacy.extend(f32_bytes(&[0.5, -2.0]));
        legacy.extend(9i64.to_le_bytes());
        let mut old = State::new();
        old.put("agent/critic", legacy);
        let tensors = old.tensors("agent/critic").unwrap();
        assert_eq!(tensors.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>(), ["b", "a"], "in their stored order");
        assert_eq!(Vec::<f32>::try_from(&tensors[0].1).unwrap(), [0.5, -2.0]);
        assert_eq!(tensors[1].1.int64_value(&[0]), 9);
    }

    #[test]
    fn round_trips_bit_for_bit_and_leaves_no_temporary_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.ckpt");
        let state = sample_state();
        state.write(&path).unwrap();
        let back = State::read(&path).unwrap();
        assert_eq!(back, state);
        let tensors = back.tensors("agent/actor").unwrap();
        assert_eq!(tensors[0].0, "w");
        assert_eq!(Vec::<f32>::try_from(tensors[0].1.flatten(0, -1)).unwrap(), [1.5, -0.0, f32::MIN_POSITIVE, 3.0e38]);
        assert!(Vec::<f32>::try_from(tensors[0].1.flatten(0, -1)).unwrap()[1].is_sign_negative(), "-0.0 keeps its sign");
        assert_eq!(tensors[1].1.int64_value(&[0]), 7);
        assert_eq!(f32s(back.get("buffer").unwrap()).unwrap(), [0.25, 1.0 / 3.0]);
        assert_eq!(back.json::<serde_json::Value>("trainer").unwrap()["seed"], u64::MAX);
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1, "only the checkpoint itself is left");
        assert!(back.get("missing").unwrap_err().to_string().contains("no `missing` section"));
    }

    #[test]
    fn truncation_corruption_and_foreign_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.ckpt");
        sample_state().write(&path).unwrap();
        let bytes = fs::read(&path).unwrap();

        for cut in [3, 20, bytes.len() / 2, bytes.len() - 1] {
            fs::write(&path, &bytes[..cut]).unwrap();
            let err = State::read(&path).unwrap_err().to_string();
            assert!(err.contains("a.ckpt") && (err.contains("truncated") || err.contains("corrupt")), "cut at {cut}: {err}");
        }
        let mut flipped = bytes.clone();
        let middle = flipped.len() / 2;
        flipped[middle] ^= 0x10;
        fs::write(&path, &flipped).unwrap();
        assert!(State::read(&path).unwrap_err().to_string().contains("checksum mismatch"));

        let mut other_version = bytes.clone();
        other_version[8..12].copy_from_slice(&99u32.to_le_bytes());
        fs::write(&path, &other_version).unwrap();
        assert!(State::read(&path).unwrap_err().to_string().contains("format version 99"));

        fs::write(&path, b"algo = \"td3\"\nsteps = 1000\n").unwrap();
        assert!(State::read(&path).unwrap_err().to_string().contains("is not a d2q checkpoint"));
    }

    #[test]
    fn keeps_the_newest_and_falls_back_past_a_bad_one() {
        let dir = tempfile::tempdir().unwrap();
        let checkpoints = Checkpoints::new(dir.path(), 2);
        assert!(checkpoints.latest_good().unwrap_err().to_string().contains("holds no checkpoint"));
        for step in [100, 200, 300] {
            let mut state = State::new();
            state.put_json("step", &step);
            checkpoints.save(step, &state).unwrap();
        }
        fs::write(checkpoints.dir().join(".step-000000000400.ckpt.tmp"), "killed while writing").unwrap();
        checkpoints.prune(2).unwrap();
        let steps: Vec<u64> = checkpoints.list().unwrap().into_iter().map(|(s, _)| s).collect();
        assert_eq!(steps, [200, 300], "only the newest two are kept");
        assert_eq!(fs::read_dir(checkpoints.dir()).unwrap().count(), 2, "and the temporary file of an interrupted write is gone");

        let (step, _, state) = checkpoints.latest_good().unwrap();
        assert_eq!((step, state.json::<u64>("step").unwrap()), (300, 300));

        let newest = checkpoints.path(300);
        let len = fs::metadata(&newest).unwrap().len();
        File::options().write(true).open(&newest).unwrap().set_len(len - 3).unwrap();
        let (step, _, _) = checkpoints.latest_good().unwrap();
        assert_eq!(step, 200, "a truncated newest checkpoint is skipped");
        assert!(newest.exists(), "and left on disk");

        fs::write(checkpoints.path(200), b"garbage").unwrap();
        let err = checkpoints.latest_good().unwrap_err().to_string();
        assert!(err.contains("step-000000000300.ckpt is truncated") && err.contains("cannot be resumed"), "{err}");
    }
}
