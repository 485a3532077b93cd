//! [`RunLog`]: one run's scalars, to TensorBoard and to CSV alike.

use std::io;
use std::path::{Path, PathBuf};

use crate::scalar_csv::ScalarCsv;
use crate::tensorboard::{EventWriter, now_s};

/// The CSV's name inside a run log folder.
pub const SCALARS_CSV: &str = "scalars.csv";

/// A run's `logs/` folder: an event file for TensorBoard and `scalars.csv`, written together
/// with the same wall time. Not shared between threads: give each writer its own `RunLog`
/// (their event files differ; their CSVs should too) or wrap it in a `Mutex`.
#[derive(Debug)]
pub struct RunLog {
    dir: PathBuf,
    events: EventWriter,
    csv: ScalarCsv,
}

impl RunLog {
    /// Creates `dir` if needed, a new event file in it, and opens (or appends to)
    /// `dir/scalars.csv`.
    pub fn open(dir: &Path) -> io::Result<Self> {
        std::fs::create_dir_all(dir)
            .map_err(|err| io::Error::new(err.kind(), format!("{}: {err}", dir.display())))?;
        let events = EventWriter::create(dir)?;
        let csv = ScalarCsv::create(&dir.join(SCALARS_CSV))?;
        Ok(Self {
            dir: dir.to_owned(),
            events,
            csv,
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn event_file(&self) -> &Path {
        self.events.path()
    }

    pub fn scalar(&mut self, tag: &str, step: i64, value: f64) -> io::Result<()> {
        self.scalars(step, &[(tag, value)])
    }

    pub fn scalars(&mut self, step: i64, scalars: &[(&str, f64)]) -> io::Result<()> {
        let wall_time_s = now_s();
        self.events.add_scalars_at(wall_time_s, step, scalars)?;
        self.csv.write_scalars_at(wall_time_s, step, scalars)
    }

    /// Makes everything written so far readable (and durable) in both files.
    pub fn flush(&mut self) -> io::Result<()> {
        self.events.flush()?;
        self.csv.flush()
    }
}
