//! TensorBoard event files, written by hand so `tensorboard --logdir runs/` shows a run's curves.
//!
//! An event file is a sequence of TFRecords, each holding one serialised `tensorflow.Event` proto:
//!
//! ```text
//! record = length: u64 LE | masked_crc32c(length bytes): u32 LE | data | masked_crc32c(data): u32 LE
//! Event   { double wall_time = 1; int64 step = 2; string file_version = 3; Summary summary = 5; }
//! Summary { repeated Value value = 1; }
//! Value   { string tag = 1; float simple_value = 2; }
//! ```
//!
//! The first record carries `file_version = "brain.Event:2"`; every later one a summary of
//! scalars at one step. The protobuf encoding is a handful of tags, varints and little-endian
//! numbers, so no protobuf dependency is needed (the crates that write event files bring one,
//! with its code generation, for these four messages); the checksum is the `crc32c` crate's.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::Context;

/// The prefix TensorBoard looks for in file names (`events.out.tfevents.<time>.<host>`).
pub const EVENT_FILE_PREFIX: &str = "events.out.tfevents.";

/// An open TensorBoard event file.
pub struct EventFile {
    path: PathBuf,
    out: BufWriter<File>,
}

impl EventFile {
    /// Creates `events.out.tfevents.<unix seconds>.d2q` in `dir` and writes the version record.
    pub fn create(dir: &Path) -> anyhow::Result<Self> {
        let path = dir.join(format!("{EVENT_FILE_PREFIX}{}.d2q", wall_time() as u64));
        let file = File::create(&path).with_context(|| format!("cannot create {}", path.display()))?;
        let mut events = Self { path, out: BufWriter::new(file) };
        let mut event = event_header(wall_time(), 0);
        put_bytes_field(&mut event, 3, b"brain.Event:2");
        events.write_record(&event)?;
        Ok(events)
    }

    /// Continues the event file at `path`, already open for appending as `file`.
    pub fn append(path: PathBuf, file: File) -> Self {
        Self { path, out: BufWriter::new(file) }
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes one event holding every `(tag, value)` scalar at `step`.
    pub fn scalars(&mut self, step: u64, values: &[(String, f64)]) -> anyhow::Result<()> {
        let mut summary = Vec::new();
        for (tag, value) in values {
            let mut entry = Vec::new();
            put_bytes_field(&mut entry, 1, tag.as_bytes());
            put_key(&mut entry, 2, WIRE_FIXED32);
            entry.extend_from_slice(&(*value as f32).to_le_bytes());
            put_bytes_field(&mut summary, 1, &entry);
        }
        let mut event = event_header(wall_time(), step);
        put_bytes_field(&mut event, 5, &summary);
        self.write_record(&event)
    }

    /// Flushes buffered events to the file.
    pub fn flush(&mut self) -> anyhow::Result<()> {
        self.out.flush().with_context(|| format!("cannot write {}", self.path.display()))
    }

    fn write_record(&mut self, data: &[u8]) -> anyhow::Result<()> {
        let length = (data.len() as u64).to_le_bytes();
        let mut record = Vec::with_capacity(data.len() + 16);
        record.extend_from_slice(&length);
        record.extend_from_slice(&masked_crc32c(&length).to_le_bytes());
        record.extend_from_slice(data);
        record.extend_from_slice(&masked_crc32c(data).to_le_bytes());
        self.out.write_all(&record).with_context(|| format!("cannot write {}", self.path.display()))
    }
}

fn wall_time() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

const WIRE_VARINT: u64 = 0;
const WIRE_FIXED64: u64 = 1;
const WIRE_BYTES: u64 = 2;
const WIRE_FIXED32: u64 = 5;

/// `wall_time` (field 1, double) and `step` (field 2, int64) of an Event.
fn event_header(wall_time: f64, step: u64) -> Vec<u8> {
    let mut event = Vec::new();
    put_key(&mut event, 1, WIRE_FIXED64);
    event.extend_from_slice(&wall_time.to_le_bytes());
    put_key(&mut event, 2, WIRE_VARINT);
    put_varint(&mut event, step);
    event
}

fn put_varint(out: &mut Vec<u8>, mut value: u64) {
    while value >= 0x80 {
        out.push((value as u8 & 0x7f) | 0x80);
        value >>= 7;
    }
    out.push(value as u8);
}

fn put_key(out: &mut Vec<u8>, field: u64, wire_type: u64) {
    put_varint(out, (field << 3) | wire_type);
}

fn put_bytes_field(out: &mut Vec<u8>, field: u64, bytes: &[u8]) {
    put_key(out, field, WIRE_BYTES);
    put_varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

/// TFRecord's masked CRC: rotate right by 15 bits and add a constant, so that a CRC of data
/// that itself holds CRCs stays well distributed.
/// The CRC is CRC-32C (Castagnoli), TFRecords' checksum, from the `crc32c` crate.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    crc32c::crc32c(data).rotate_right(15).wrapping_add(0xa282_ead8)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// One decoded Event: step, file_version and the summary's scalars.
    #[derive(Debug, Default, PartialEq)]
    pub(crate) struct DecodedEvent {
        pub wall_time: f64,
        pub step: u64,
        pub file_version: Option<String>,
        pub scalars: Vec<(String, f32)>,
    }

    fn varint(bytes: &[u8], at: &mut usize) -> u64 {
        let (mut value, mut shift) = (0u64, 0);
        loop {
            let byte = bytes[*at];
            *at += 1;
            value |= u64::from(byte & 0x7f) << shift;
            if byte < 0x80 {
                return value;
            }
            shift += 7;
        }
    }

    /// The fields of a message as (field number, wire type, payload).
    fn fields(bytes: &[u8]) -> Vec<(u64, u64, Vec<u8>)> {
        let (mut out, mut at) = (Vec::new(), 0);
        while at < bytes.len() {
            let key = varint(bytes, &mut at);
            let payload = match key & 7 {
                WIRE_VARINT => {
                    let start = at;
                    varint(bytes, &mut at);
                    bytes[start..at].to_vec()
                }
                WIRE_FIXED64 | WIRE_FIXED32 | WIRE_BYTES => {
                    let len = match key & 7 {
                        WIRE_FIXED64 => 8,
                        WIRE_FIXED32 => 4,
                        _ => varint(bytes, &mut at) as usize,
                    };
                    at += len;
                    bytes[at - len..at].to_vec()
                }
                other => panic!("unexpected wire type {other}"),
            };
            out.push((key >> 3, key & 7, payload));
        }
        out
    }

    /// Reads an event file, checking every record's framing CRCs.
    pub(crate) fn decode(path: &Path) -> Vec<DecodedEvent> {
        let bytes = std::fs::read(path).unwrap();
        let (mut events, mut at) = (Vec::new(), 0);
        while at < bytes.len() {
            let length = &bytes[at..at + 8];
            let len = u64::from_le_bytes(length.try_into().unwrap()) as usize;
            assert_eq!(u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap()), masked_crc32c(length), "length CRC");
            let data = &bytes[at + 12..at + 12 + len];
            assert_eq!(u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap()), masked_crc32c(data), "data CRC");
            at += 16 + len;
            let mut event = DecodedEvent::default();
            for (field, wire, payload) in fields(data) {
                match (field, wire) {
                    (1, WIRE_FIXED64) => event.wall_time = f64::from_le_bytes(payload.try_into().unwrap()),
                    (2, WIRE_VARINT) => event.step = varint(&payload, &mut 0),
                    (3, WIRE_BYTES) => event.file_version = Some(String::from_utf8(payload).unwrap()),
                    (5, WIRE_BYTES) => {
                        for (_, _, value) in fields(&payload) {
                            let value = fields(&value);
                            let tag = String::from_utf8(value[0].2.clone()).unwrap();
                            assert_eq!((value[1].0, value[1].1), (2, WIRE_FIXED32), "simple_value is field 2, a float");
                            event.scalars.push((tag, f32::from_le_bytes(value[1].2.clone().try_into().unwrap())));
                        }
                    }
                    other => panic!("unexpected field {other:?}"),
                }
            }
            events.push(event);
        }
        assert_eq!(at, bytes.len(), "no trailing bytes");
        events
    }

    #[test]
    fn crc32c_matches_the_standard_check_values() {
        // The CRC catalogue's check value for CRC-32C, and RFC 3720's 32 bytes of zeros.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c::crc32c(&[0u8; 32]), 0x8A91_36AA);
        assert_eq!(masked_crc32c(b"123456789"), 0xE306_9283u32.rotate_right(15).wrapping_add(0xa282_ead8));
    }

    #[test]
    fn varints_encode_as_protobuf_does() {
        let encode = |v: u64| {
            let mut out = Vec::new();
            put_varint(&mut out, v);
            out
        };
        assert_eq!(encode(1), [0x01]);
        assert_eq!(encode(300), [0xac, 0x02]);
        assert_eq!(encode(1_000_000), [0xc0, 0x84, 0x3d]);
    }

    #[test]
    fn an_event_file_decodes_to_what_was_written() {
        let dir = tempfile::tempdir().unwrap();
        let mut events = EventFile::create(dir.path()).unwrap();
        events.scalars(1000, &[("train/critic_loss".into(), 0.25), ("train/steps_per_sec".into(), 150.5)]).unwrap();
        events.scalars(5000, &[("eval/return_mean".into(), -1234.5)]).unwrap();
        events.flush().unwrap();
        let name = events.path().file_name().unwrap().to_str().unwrap().to_owned();
        assert!(name.starts_with(EVENT_FILE_PREFIX) && name.ends_with(".d2q"), "{name}");

        let decoded = decode(events.path());
        assert_eq!(decoded.len(), 3);
        assert_eq!(decoded[0].file_version.as_deref(), Some("brain.Event:2"));
        assert!(decoded[0].wall_time > 1.6e9, "wall time is seconds since 1970: {}", decoded[0].wall_time);
        assert_eq!(decoded[1].step, 1000);
        assert_eq!(decoded[1].scalars, [("train/critic_loss".to_owned(), 0.25), ("train/steps_per_sec".to_owned(), 150.5)]);
        assert_eq!((decoded[2].step, decoded[2].scalars.clone()), (5000, vec![("eval/return_mean".to_owned(), -1234.5)]));
    }
}
