//! TensorBoard event files: the scalars a run logs to `metrics.jsonl`, also written to
//! `RUN/tb/events.out.tfevents.*` so `tensorboard --logdir runs/` shows every run's curves.
//!
//! The format (TensorFlow's `TFRecord` of `Event` protocol buffers, which TensorBoard reads):
//! each record is `len: u64 LE`, `masked_crc32c(len bytes): u32 LE`, `data`,
//! `masked_crc32c(data): u32 LE`, with masked(c) = ((c >> 15) | (c << 17)) + 0xa282ead8 and
//! CRC-32C the Castagnoli CRC. `data` is one `Event`: `wall_time` (field 1, double), `step`
//! (2, int64), then either `file_version` (3, "brain.Event:2", the first record of a file),
//! a `Summary` (5: repeated `Value` {tag (1, string), simple_value (2, float)}) or a
//! `SessionLog` (6: status (1) = START). A resumed run opens a new file that starts with a
//! START session log at the resume step: TensorBoard then drops the older file's points past
//! that step, the ones the crashed attempt logged after its checkpoint.
//!
//! Small enough to write by hand: no maintained Rust crate writes this format without
//! pulling in a protobuf toolchain.

use crate::error::{Error, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

/// CRC-32C (Castagnoli, reflected polynomial 0x82F63B78) of `bytes`.
pub fn crc32c(bytes: &[u8]) -> u32 {
    static TABLE: std::sync::OnceLock<[u32; 256]> = std::sync::OnceLock::new();
    let table = TABLE.get_or_init(|| {
        let mut t = [0u32; 256];
        for (i, e) in t.iter_mut().enumerate() {
            let mut c = i as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0x82F6_3B78 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
            *e = c;
        }
        t
    });
    !bytes.iter().fold(!0u32, |c, &b| {
        table[((c ^ b as u32) & 0xff) as usize] ^ (c >> 8)
    })
}

/// The TFRecord checksum of `bytes`: CRC-32C rotated and offset ("masked") so that a CRC of
/// data that itself holds CRCs stays well spread.
pub fn masked_crc32c(bytes: &[u8]) -> u32 {
    let c = crc32c(bytes);
    ((c >> 15) | (c << 17)).wrapping_add(0xa282_ead8)
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn length_delimited(field: u32, bytes: &[u8], out: &mut Vec<u8>) {
    varint(((field << 3) | 2) as u64, out);
    varint(bytes.len() as u64, out);
    out.extend_from_slice(bytes);
}

/// What an `Event` carries besides its time and step.
enum Payload<'a> {
    FileVersion,
    Scalars(&'a [(String, f32)]),
    SessionStart,
}

fn event(wall_time: f64, step: u64, payload: Payload) -> Vec<u8> {
    let mut out = Vec::new();
    out.push(0x09); // field 1, 64-bit
    out.extend_from_slice(&wall_time.to_le_bytes());
    out.push(0x10); // field 2, varint
    varint(step, &mut out);
    match payload {
        Payload::FileVersion => length_delimited(3, b"brain.Event:2", &mut out),
        Payload::Scalars(values) => {
            let mut summary = Vec::new();
            for (tag, v) in values {
                let mut value = Vec::new();
                length_delimited(1, tag.as_bytes(), &mut value);
                value.push(0x15); // field 2, 32-bit
                value.extend_from_slice(&v.to_le_bytes());
                length_delimited(1, &value, &mut summary);
            }
            length_delimited(5, &summary, &mut out);
        }
        // SessionLog { status: START (1) }
        Payload::SessionStart => length_delimited(6, &[0x08, 0x01], &mut out),
    }
    out
}

fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc32c(data).to_le_bytes());
    out
}

/// Seconds since the Unix epoch, as TensorBoard's wall times are.
pub fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// An open event file. Each [`EventWriter::scalars`] call is one record, flushed at once, so
/// a killed run's file is whole up to its last complete record (TensorBoard stops at a torn
/// one).
pub struct EventWriter {
    file: std::fs::File,
    path: PathBuf,
}

impl EventWriter {
    /// A new event file in `dir` (created if missing). `resumed_at`: the step a resumed run
    /// continues from, recorded as a START session log.
    pub fn create(dir: &Path, resumed_at: Option<u64>) -> Result<Self> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| Error::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let now = unix_now();
        let host = crate::report::host_name();
        let mut n = 0;
        // Two writers in one second (a resume right after a stop) get different files.
        let path = loop {
            let name = format!(
                "events.out.tfevents.{}.{host}.{}.{n}",
                now as u64,
                std::process::id()
            );
            let p = dir.join(name);
            if !p.exists() {
                break p;
            }
            n += 1;
        };
        let file = std::fs::OpenOptions::new()
            .create_new(true)
            .write(true)
            .open(&path)
            .map_err(io(&path))?;
        let mut w = Self { file, path };
        w.write(&event(now, 0, Payload::FileVersion))?;
        if let Some(step) = resumed_at {
            w.write(&event(now, step, Payload::SessionStart))?;
        }
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, data: &[u8]) -> Result<()> {
        self.file
            .write_all(&record(data))
            .and_then(|()| self.file.flush())
            .map_err(|source| Error::Io {
                path: self.path.clone(),
                source,
            })
    }

    /// One event at `step` holding every (tag, value) pair.
    pub fn scalars(&mut self, step: u64, values: &[(String, f32)]) -> Result<()> {
        if values.is_empty() {
            return Ok(());
        }
        self.write(&event(unix_now(), step, Payload::Scalars(values)))
    }

    /// The numeric fields of a `metrics.jsonl` line as `kind/name` tags at its `step`
    /// (`step`, `kind` and non-numbers are not scalars).
    pub fn metrics_line(&mut self, line: &serde_json::Value) -> Result<()> {
        let Some(map) = line.as_object() else {
            return Ok(());
        };
        let Some(step) = map.get("step").and_then(|s| s.as_u64()) else {
            return Ok(());
        };
        let kind = map
            .get("kind")
            .and_then(|k| k.as_str())
            .unwrap_or("metrics");
        let values: Vec<(String, f32)> = map
            .iter()
            .filter(|(k, _)| *k != "step" && *k != "kind")
            .filter_map(|(k, v)| Some((format!("{kind}/{k}"), v.as_f64()? as f32)))
            .collect();
        self.scalars(step, &values)
    }
}
