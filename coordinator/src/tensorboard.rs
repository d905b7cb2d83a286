//! TensorBoard event files: every unit's scalars, the same as `metrics.csv`, under the job's
//! `tensorboard/<unit>/`, so `tensorboard --logdir <job dir>/tensorboard` shows one run per unit
//! (`skills/+x/maml_second_order`, ...) with CleanRL's metric namespaces as its tags.
//!
//! The format is TFRecord framing around TensorBoard's `Event` protobuf: per record a
//! little-endian u64 length, the masked CRC-32C of those 8 bytes, the payload, and the payload's
//! masked CRC-32C; the first event of a file carries `file_version` "brain.Event:2". The step
//! of a scalar is the unit's env steps (CleanRL's `global_step`; the iteration where a unit
//! does not count them), and every wall time is 0: the files are rewritten from the job's
//! database with each report, and carry nothing that differs between two runs of a job.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use metahrl_proto::tensorboard::{Event, Summary, event::What, summary::Value, summary::value};
use prost::Message;

use crate::store::MetricRow;

/// The name TensorBoard looks for (`*tfevents*`), fixed so a rewrite replaces the file.
pub const FILE_NAME: &str = "events.out.tfevents.0.metahrl";

#[derive(Debug, thiserror::Error)]
pub enum EventFileError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("event file: {0}")]
    Corrupt(String),
}

/// TFRecord's CRC mask: rotate right by 15 and add a constant.
fn masked_crc(bytes: &[u8]) -> u32 {
    let c = crc32c::crc32c(bytes);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn push_record(out: &mut Vec<u8>, payload: &[u8]) {
    let len = (payload.len() as u64).to_le_bytes();
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(payload);
    out.extend_from_slice(&masked_crc(payload).to_le_bytes());
}

/// One unit's event file: the version event, then one event per recorded step with all of
/// that step's scalars (non-finite values are kept: TensorBoard shows NaN as a gap).
pub fn encode_unit(rows: &[&MetricRow]) -> Vec<u8> {
    let mut out = Vec::new();
    let version = Event { wall_time: 0.0, step: 0, what: Some(What::FileVersion("brain.Event:2".into())) };
    push_record(&mut out, &version.encode_to_vec());
    for r in rows {
        let step = if r.unit_env_steps > 0 { r.unit_env_steps } else { r.iteration };
        let value = r
            .metrics
            .iter()
            .map(|(tag, v)| Value { tag: tag.clone(), value: Some(value::Value::SimpleValue(*v as f32)) })
            .collect();
        let event = Event {
            wall_time: 0.0,
            step: i64::try_from(step).unwrap_or(i64::MAX),
            what: Some(What::Summary(Summary { value })),
        };
        push_record(&mut out, &event.encode_to_vec());
    }
    out
}

/// Reads an event file back, checking both CRCs of every record.
pub fn decode(mut bytes: &[u8]) -> Result<Vec<Event>, EventFileError> {
    let corrupt = |m: String| EventFileError::Corrupt(m);
    let mut events = Vec::new();
    while !bytes.is_empty() {
        if bytes.len() < 12 {
            return Err(corrupt(format!("a record header of {} bytes", bytes.len())));
        }
        let (len_bytes, rest) = bytes.split_at(8);
        let len = u64::from_le_bytes(len_bytes.try_into().expect("split at 8"));
        let crc = u32::from_le_bytes(rest[..4].try_into().expect("at least 4 bytes left"));
        if crc != masked_crc(len_bytes) {
            return Err(corrupt("a record length's CRC does not match".into()));
        }
        let rest = &rest[4..];
        let len = usize::try_from(len).ok().filter(|&l| l.checked_add(4).is_some_and(|n| n <= rest.len()));
        let len = len.ok_or_else(|| corrupt("a record runs past the end of the file".into()))?;
        let (payload, rest) = rest.split_at(len);
        let crc = u32::from_le_bytes(rest[..4].try_into().expect("length checked above"));
        if crc != masked_crc(payload) {
            return Err(corrupt("a record's CRC does not match".into()));
        }
        events.push(Event::decode(payload).map_err(|e| corrupt(e.to_string()))?);
        bytes = &rest[4..];
    }
    Ok(events)
}

/// Writes `<dir>/<unit>/events...` for every unit of `metrics` (atomically, each replacing the
/// previous one); returns the files written.
pub fn write_job(dir: &Path, metrics: &[MetricRow]) -> Result<Vec<PathBuf>, EventFileError> {
    let mut units: BTreeMap<&str, Vec<&MetricRow>> = BTreeMap::new();
    for r in metrics {
        units.entry(r.unit.as_str()).or_default().push(r);
    }
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| EventFileError::Io { path, source }
    };
    let mut written = Vec::new();
    for (unit, rows) in units {
        // Unit keys are `stage/skill/method` words; anything else becomes `_`, so a key can never
        // leave the directory.
        let rel: PathBuf = unit
            .split('/')
            .map(|part| {
                let clean: String = part
                    .chars()
                    .map(|c| if c.is_ascii_alphanumeric() || "+-_.".contains(c) { c } else { '_' })
                    .collect();
                if clean.is_empty() || clean.chars().all(|c| c == '.') { "_".to_owned() } else { clean }
            })
            .collect();
        let unit_dir = dir.join(rel);
        std::fs::create_dir_all(&unit_dir).map_err(io(&unit_dir))?;
        let path = unit_dir.join(FILE_NAME);
        metahrl_core::fs::write_atomic(&path, &encode_unit(&rows)).map_err(io(&path))?;
        written.push(path);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(unit: &str, iteration: u64, steps: u64, metrics: &[(&str, f64)]) -> MetricRow {
        MetricRow {
            unit_index: 0,
            unit: unit.into(),
            stage: "skills".into(),
            iteration,
            env_steps: steps,
            unit_env_steps: steps,
            metrics: metrics.iter().map(|&(k, v)| (k.to_owned(), v)).collect(),
        }
    }

    #[test]
    fn a_unit_round_trips_and_corruption_is_caught() {
        let rows = [
            row("skills/+x/ppo", 0, 2000, &[("charts/episodic_return", -12.5), ("losses/approx_kl", 0.01)]),
            row("skills/+x/ppo", 1, 4000, &[("charts/episodic_return", 40.0)]),
        ];
        let bytes = encode_unit(&rows.iter().collect::<Vec<_>>());
        let events = decode(&bytes).unwrap();
        assert_eq!(events.len(), 3);
        assert_eq!(events[0].what, Some(What::FileVersion("brain.Event:2".into())));
        assert_eq!(events[2].step, 4000);
        let Some(What::Summary(s)) = &events[1].what else { panic!("a summary: {:?}", events[1]) };
        assert_eq!(s.value[1].tag, "losses/approx_kl");
        assert_eq!(s.value[1].value, Some(value::Value::SimpleValue(0.01)));
        // Castagnoli's CRC (check value 0xe3069283), not the IEEE one (0xcbf43926), masked as
        // TensorFlow's `crc32c::Mask`, `((c >> 15) | (c << 17)) + 0xa282ead8`, worked by hand.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(masked_crc(b"123456789"), 0xc78a_b0e5);
        for i in [3, 12, bytes.len() - 1] {
            let mut bad = bytes.clone();
            bad[i] ^= 1;
            assert!(decode(&bad).is_err(), "a flipped bit at {i} must be caught");
        }
        assert!(decode(&bytes[..bytes.len() - 2]).is_err());
    }

    #[test]
    fn every_unit_gets_its_own_run_directory() {
        let dir = tempfile::tempdir().unwrap();
        let rows = [
            row("skills/+x/ppo", 0, 10, &[("a", 1.0)]),
            row("skills/-y/maml_second_order", 0, 10, &[("a", 2.0)]),
            row("../escape", 0, 10, &[("a", 3.0)]),
        ];
        let files = write_job(dir.path(), &rows).unwrap();
        assert_eq!(files.len(), 3);
        assert!(dir.path().join("skills/+x/ppo").join(FILE_NAME).exists());
        assert!(dir.path().join("skills/-y/maml_second_order").join(FILE_NAME).exists());
        assert!(files.iter().all(|f| f.starts_with(dir.path())), "{files:?}");
    }
}
