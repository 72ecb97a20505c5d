//! TensorBoard event files: scalar summaries that `tensorboard --logdir RUN_DIR/tensorboard`
//! shows, written without TensorFlow or a protobuf compiler.
//!
//! The format is TFRecord framing (length, masked CRC-32C of the length, payload, masked
//! CRC-32C of the payload) around hand-encoded `tensorflow.Event` messages: the first record
//! carries `file_version = "brain.Event:2"`, every later one a `Summary` with one
//! `Value{tag, simple_value}`. Each record is flushed as it is written, so a crashed run keeps
//! everything up to its last scalar.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), table-driven.
pub fn crc32c(bytes: &[u8]) -> u32 {
    const fn table() -> [u32; 256] {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 { 0x82F6_3B78 ^ (c >> 1) } else { c >> 1 };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    }
    const TABLE: [u32; 256] = table();
    let mut c = !0u32;
    for &b in bytes {
        c = TABLE[((c ^ u32::from(b)) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

/// TFRecord's masked CRC: rotate right by 15 and add a constant.
pub fn masked_crc(bytes: &[u8]) -> u32 {
    let c = crc32c(bytes);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn length_delimited(field: u32, payload: &[u8], out: &mut Vec<u8>) {
    varint(u64::from(field << 3 | 2), out);
    varint(payload.len() as u64, out);
    out.extend_from_slice(payload);
}

/// An `Event` with `wall_time`, `step` and either a file version or one scalar.
fn event(wall_time: f64, step: i64, body: EventBody<'_>) -> Vec<u8> {
    let mut e = Vec::new();
    e.push(1 << 3 | 1); // wall_time: double
    e.extend_from_slice(&wall_time.to_le_bytes());
    e.push(2 << 3); // step: int64 varint
    varint(step as u64, &mut e);
    match body {
        EventBody::FileVersion(v) => length_delimited(3, v.as_bytes(), &mut e),
        EventBody::Scalar(tag, value) => {
            let mut v = Vec::new();
            length_delimited(1, tag.as_bytes(), &mut v);
            v.push(2 << 3 | 5); // simple_value: float
            v.extend_from_slice(&value.to_le_bytes());
            let mut summary = Vec::new();
            length_delimited(1, &v, &mut summary);
            length_delimited(5, &summary, &mut e);
        }
    }
    e
}

enum EventBody<'a> {
    FileVersion(&'a str),
    Scalar(&'a str, f32),
}

/// One event file of scalars.
pub struct EventWriter {
    out: BufWriter<File>,
    path: PathBuf,
}

fn now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

impl EventWriter {
    /// Creates `dir/events.out.tfevents.<secs>.<host>.<pid>` (the name TensorBoard looks for).
    pub fn create(dir: &Path) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().to_string())
            .unwrap_or_else(|_| "localhost".into());
        let path = dir.join(format!("events.out.tfevents.{}.{host}.{}", now() as u64, std::process::id()));
        let mut w = Self { out: BufWriter::new(File::create(&path)?), path };
        w.record(&event(now(), 0, EventBody::FileVersion("brain.Event:2")))?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn record(&mut self, data: &[u8]) -> std::io::Result<()> {
        let len = (data.len() as u64).to_le_bytes();
        self.out.write_all(&len)?;
        self.out.write_all(&masked_crc(&len).to_le_bytes())?;
        self.out.write_all(data)?;
        self.out.write_all(&masked_crc(data).to_le_bytes())?;
        self.out.flush()
    }

    /// One scalar at `step`; non-finite values are skipped (TensorBoard plots them as gaps
    /// anyway, and a NaN loss is already logged elsewhere).
    pub fn scalar(&mut self, tag: &str, step: u64, value: f64) -> std::io::Result<()> {
        if !value.is_finite() {
            return Ok(());
        }
        self.record(&event(now(), step as i64, EventBody::Scalar(tag, value as f32)))
    }
}

/// Scalar series by tag: (step, value) in file order.
pub type Series = std::collections::BTreeMap<String, Vec<(u64, f64)>>;

/// A scalar as it was logged: its step, the wall time of its event (seconds since the Unix
/// epoch) and its value.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Logged {
    pub step: u64,
    pub wall_time: f64,
    pub value: f64,
}

/// Scalar series by tag with their wall times, in file order.
pub type TimedSeries = std::collections::BTreeMap<String, Vec<Logged>>;

/// Why an event file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("{0}: {1}")]
    Io(String, std::io::Error),
    #[error("{0}: record at byte {1}: {2}")]
    Corrupt(String, usize, String),
}

/// One protobuf field: (number, wire type, payload of a length-delimited field or the
/// integer bits of the others).
type Field<'a> = (u32, u8, &'a [u8], u64);

fn fields(mut b: &[u8]) -> Result<Vec<Field<'_>>, String> {
    fn varint(b: &mut &[u8]) -> Result<u64, String> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let (&byte, rest) = b.split_first().ok_or("truncated varint")?;
            *b = rest;
            v |= u64::from(byte & 0x7f) << shift;
            if byte & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err("varint too long".into())
    }
    let mut out = Vec::new();
    while !b.is_empty() {
        let key = varint(&mut b)?;
        let (field, wire) = ((key >> 3) as u32, (key & 7) as u8);
        let take = |b: &mut &[u8], n: usize| -> Result<u64, String> {
            if b.len() < n {
                return Err("truncated field".into());
            }
            let mut bytes = [0u8; 8];
            bytes[..n].copy_from_slice(&b[..n]);
            *b = &b[n..];
            Ok(u64::from_le_bytes(bytes))
        };
        match wire {
            0 => out.push((field, wire, &[][..], varint(&mut b)?)),
            1 => out.push((field, wire, &[][..], take(&mut b, 8)?)),
            5 => out.push((field, wire, &[][..], take(&mut b, 4)?)),
            2 => {
                let n = varint(&mut b)? as usize;
                if b.len() < n {
                    return Err("truncated length-delimited field".into());
                }
                out.push((field, wire, &b[..n], 0));
                b = &b[n..];
            }
            w => return Err(format!("unsupported wire type {w}")),
        }
    }
    Ok(out)
}

/// Adds the scalars of one event file to `series`. A record cut short at the end of the file
/// (a run killed mid-write) ends the file; a record whose checksum fails is an error.
pub fn read_file(path: &Path, series: &mut TimedSeries) -> Result<(), ReadError> {
    let what = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| ReadError::Io(what.clone(), e))?;
    let mut at = 0;
    while at + 12 <= bytes.len() {
        let corrupt = |why: &str| ReadError::Corrupt(what.clone(), at, why.to_string());
        let len_bytes = &bytes[at..at + 8];
        let crc = |b: &[u8]| u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        if crc(&bytes[at + 8..at + 12]) != masked_crc(len_bytes) {
            return Err(corrupt("length checksum mismatch"));
        }
        let len = u64::from_le_bytes(len_bytes.try_into().map_err(|_| corrupt("length"))?) as usize;
        let Some(end) = (at + 12).checked_add(len).filter(|e| e + 4 <= bytes.len()) else { break };
        let data = &bytes[at + 12..end];
        if crc(&bytes[end..end + 4]) != masked_crc(data) {
            return Err(corrupt("data checksum mismatch"));
        }
        let event = fields(data).map_err(|e| corrupt(&e))?;
        let step = event.iter().find(|f| f.0 == 2 && f.1 == 0).map_or(0, |f| f.3);
        let wall_time = event.iter().find(|f| f.0 == 1 && f.1 == 1).map_or(0.0, |f| f64::from_bits(f.3));
        for summary in event.iter().filter(|f| f.0 == 5 && f.1 == 2) {
            for value in fields(summary.2).map_err(|e| corrupt(&e))?.iter().filter(|f| f.0 == 1 && f.1 == 2) {
                let v = fields(value.2).map_err(|e| corrupt(&e))?;
                let tag = v.iter().find(|f| f.0 == 1 && f.1 == 2).map(|f| String::from_utf8_lossy(f.2));
                let simple = v.iter().find(|f| f.0 == 2 && f.1 == 5).map(|f| f32::from_bits(f.3 as u32));
                if let (Some(tag), Some(x)) = (tag, simple) {
                    let logged = Logged { step, wall_time, value: f64::from(x) };
                    series.entry(tag.into_owned()).or_default().push(logged);
                }
            }
        }
        at = end + 4;
    }
    Ok(())
}

/// Every event file of `dir` (oldest name first, as a resumed run appends new files).
pub fn read_dir(dir: &Path) -> Result<Series, ReadError> {
    read_dir_timed(dir).map(|timed| untimed(&timed))
}

/// The (step, value) series of `timed`.
pub fn untimed(timed: &TimedSeries) -> Series {
    timed
        .iter()
        .map(|(tag, points)| (tag.clone(), points.iter().map(|p| (p.step, p.value)).collect()))
        .collect()
}

/// [`read_dir`] with each scalar's wall time.
pub fn read_dir_timed(dir: &Path) -> Result<TimedSeries, ReadError> {
    let what = dir.display().to_string();
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| ReadError::Io(what.clone(), e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("events.out.tfevents."))
        })
        .collect();
    files.sort();
    let mut series = TimedSeries::new();
    for f in &files {
        read_file(f, &mut series)?;
    }
    Ok(series)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_check_values() {
        // The standard check value of CRC-32C, and RFC 3720's 32 zero bytes.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
    }

    #[test]
    fn scalar_event_bytes_by_hand() {
        let e = event(0.0, 3, EventBody::Scalar("a", 1.0));
        let mut expected = vec![0x09];
        expected.extend_from_slice(&0.0f64.to_le_bytes());
        expected.extend_from_slice(&[0x10, 3]);
        // summary (field 5) ⊃ value (field 1) ⊃ tag "a" (field 1) + simple_value 1.0 (field 2).
        expected.extend_from_slice(&[0x2a, 10, 0x0a, 8, 0x0a, 1, b'a', 0x15]);
        expected.extend_from_slice(&1.0f32.to_le_bytes());
        assert_eq!(e, expected);
    }

    #[test]
    fn records_are_framed_with_masked_crcs() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path()).unwrap();
        w.scalar("loss", 7, 0.5).unwrap();
        w.scalar("skipped", 8, f64::NAN).unwrap();
        let bytes = std::fs::read(w.path()).unwrap();
        let mut at = 0;
        let mut records = 0;
        while at < bytes.len() {
            let len = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap()) as usize;
            let len_crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap());
            assert_eq!(len_crc, masked_crc(&bytes[at..at + 8]));
            let data = &bytes[at + 12..at + 12 + len];
            let crc = u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap());
            assert_eq!(crc, masked_crc(data));
            at += 16 + len;
            records += 1;
        }
        assert_eq!(records, 2, "the file version and one finite scalar");
        let series = read_dir(dir.path()).unwrap();
        assert_eq!(series["loss"], vec![(7, 0.5)]);
        let timed = read_dir_timed(dir.path()).unwrap();
        let written = timed["loss"][0].wall_time;
        assert!((now() - written).abs() < 60.0, "the event's wall time, {written}");
        // A record cut short ends the file; a flipped byte is a named error.
        let mut cut = bytes.clone();
        cut.truncate(bytes.len() - 3);
        std::fs::write(w.path(), &cut).unwrap();
        assert!(read_dir(dir.path()).unwrap().is_empty());
        let mut flipped = bytes.clone();
        let n = flipped.len();
        flipped[n - 6] ^= 0xff;
        std::fs::write(w.path(), &flipped).unwrap();
        let e = read_dir(dir.path()).unwrap_err().to_string();
        assert!(e.contains("checksum mismatch") && e.contains("events.out.tfevents."), "{e}");
        assert!(w.path().file_name().unwrap().to_str().unwrap().starts_with("events.out.tfevents."));
    }
}
