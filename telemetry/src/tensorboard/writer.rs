//! [`EventWriter`]: scalars into a TensorBoard event file.

use std::fs::{File, OpenOptions};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use prost::Message;

use super::event::{Event, Summary, SummaryValue};
use super::record::write_record;

/// What TensorBoard expects in the first event of a file.
const FILE_VERSION: &str = "brain.Event:2";

/// Appends scalar events to `events.out.tfevents.<unix_secs>.<hostname>.<pid>.pnp` in one
/// folder. Buffered: call [`flush`](Self::flush) at the points a reader should see (after each
/// update, say). Each process (and each resumption of a run) writes a file of its own;
/// TensorBoard reads all the files of a folder as one run.
#[derive(Debug)]
pub struct EventWriter {
    path: PathBuf,
    out: BufWriter<File>,
}

impl EventWriter {
    /// Creates the event file in `dir` (which must exist) and writes the file-version event.
    pub fn create(dir: &Path) -> io::Result<Self> {
        let wall_time = now_s();
        let (path, file) = create_new_event_file(dir, wall_time as u64)?;
        let mut writer = Self {
            path,
            out: BufWriter::new(file),
        };
        writer.write_event(&Event {
            wall_time,
            step: 0,
            file_version: Some(FILE_VERSION.into()),
            summary: None,
        })?;
        Ok(writer)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// One scalar at `step`. TensorBoard stores scalars as `f32`; non-finite values are written
    /// as they are.
    pub fn add_scalar(&mut self, tag: &str, step: i64, value: f64) -> io::Result<()> {
        self.add_scalars(step, &[(tag, value)])
    }

    /// Several scalars at `step`, in one event with one wall time.
    pub fn add_scalars(&mut self, step: i64, scalars: &[(&str, f64)]) -> io::Result<()> {
        self.add_scalars_at(now_s(), step, scalars)
    }

    /// As [`add_scalars`](Self::add_scalars) with a given wall time (seconds since the epoch),
    /// so that a [`RunLog`](crate::RunLog) stamps its TensorBoard and CSV rows alike.
    pub fn add_scalars_at(
        &mut self,
        wall_time_s: f64,
        step: i64,
        scalars: &[(&str, f64)],
    ) -> io::Result<()> {
        let value = scalars
            .iter()
            .map(|&(tag, value)| SummaryValue {
                tag: tag.to_owned(),
                simple_value: Some(value as f32),
            })
            .collect();
        self.write_event(&Event {
            wall_time: wall_time_s,
            step,
            file_version: None,
            summary: Some(Summary { value }),
        })
    }

    /// Flushes the buffer and syncs the file's data to disk.
    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()?;
        self.out.get_ref().sync_data()
    }

    fn write_event(&mut self, event: &Event) -> io::Result<()> {
        write_record(&mut self.out, &event.encode_to_vec())
    }
}

/// Seconds since the Unix epoch, as TensorBoard's `wall_time`.
pub(crate) fn now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Never overwrites: a second writer in the same folder, process and second (a test, a quick
/// restart with a reused pid) gets `.pnp.2`, `.pnp.3`, ..., which sort after the first.
fn create_new_event_file(dir: &Path, unix_secs: u64) -> io::Result<(PathBuf, File)> {
    let host = gethostname::gethostname()
        .to_string_lossy()
        .replace(['/', '\\'], "_");
    let stem = format!(
        "events.out.tfevents.{unix_secs}.{host}.{}.pnp",
        std::process::id()
    );
    for attempt in 1u32.. {
        let name = if attempt == 1 {
            stem.clone()
        } else {
            format!("{stem}.{attempt}")
        };
        let path = dir.join(name);
        match OpenOptions::new().write(true).create_new(true).open(&path) {
            Ok(file) => return Ok((path, file)),
            Err(err) if err.kind() == io::ErrorKind::AlreadyExists => continue,
            Err(err) => {
                return Err(io::Error::new(
                    err.kind(),
                    format!("{}: {err}", path.display()),
                ));
            }
        }
    }
    unreachable!("u32 attempts exhausted")
}
