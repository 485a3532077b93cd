//! [`ScalarCsv`]: scalars in a long-format CSV, `wall_time_s,step,tag,value`, one row per
//! scalar, for pandas (`pd.read_csv(...).pivot(index="step", columns="tag", values="value")`).

use std::fs::{File, OpenOptions};
use std::io::{self, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use crate::tensorboard::now_s;

const HEADER: [&str; 4] = ["wall_time_s", "step", "tag", "value"];

/// Appends scalar rows to one CSV file. Buffered: rows reach the file on
/// [`flush`](Self::flush).
#[derive(Debug)]
pub struct ScalarCsv {
    path: PathBuf,
    out: ::csv::Writer<File>,
}

impl ScalarCsv {
    /// Creates the file with its header, or, if it exists (a resumed run), appends to it after
    /// checking its header and cutting a torn last row left by a crash mid-write.
    pub fn create(path: &Path) -> io::Result<Self> {
        let with_context =
            |err: io::Error| io::Error::new(err.kind(), format!("{}: {err}", path.display()));
        let mut file = OpenOptions::new()
            .read(true)
            .append(true)
            .create(true)
            .open(path)
            .map_err(with_context)?;
        let is_new = prepare_for_append(&mut file).map_err(with_context)?;
        let mut out = ::csv::WriterBuilder::new()
            .has_headers(false)
            .from_writer(file);
        if is_new {
            out.write_record(HEADER)?;
            out.flush()?;
        }
        Ok(Self {
            path: path.to_owned(),
            out,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn write_scalar(&mut self, tag: &str, step: i64, value: f64) -> io::Result<()> {
        self.write_scalars_at(now_s(), step, &[(tag, value)])
    }

    pub fn write_scalars(&mut self, step: i64, scalars: &[(&str, f64)]) -> io::Result<()> {
        self.write_scalars_at(now_s(), step, scalars)
    }

    /// Rows stamped with `wall_time_s` (seconds since the epoch). Non-finite values are written
    /// `nan`, `inf`, `-inf`, which pandas and Rust's `f64::from_str` both read back.
    pub fn write_scalars_at(
        &mut self,
        wall_time_s: f64,
        step: i64,
        scalars: &[(&str, f64)],
    ) -> io::Result<()> {
        let wall_time = format!("{wall_time_s:.6}");
        let step = step.to_string();
        for &(tag, value) in scalars {
            self.out.write_record([
                wall_time.as_str(),
                step.as_str(),
                tag,
                format_value(value).as_str(),
            ])?;
        }
        Ok(())
    }

    /// Flushes the buffered rows and syncs the file's data to disk.
    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()?;
        self.out.get_ref().sync_data()
    }
}

/// Shortest text that reads back to the same `f64` (`0.1`, `-3.0`, `1e-7`).
fn format_value(value: f64) -> String {
    if value.is_nan() {
        "nan".into()
    } else if value.is_infinite() {
        if value > 0.0 {
            "inf".into()
        } else {
            "-inf".into()
        }
    } else {
        format!("{value:?}")
    }
}

/// Returns whether the file is empty (needs a header). For a non-empty file, checks the header
/// and truncates after the last complete line, so a row torn by a crash does not glue itself to
/// the first row of the resumed run.
fn prepare_for_append(file: &mut File) -> io::Result<bool> {
    let mut text = Vec::new();
    file.seek(SeekFrom::Start(0))?;
    file.read_to_end(&mut text)?;
    if text.is_empty() {
        return Ok(true);
    }
    let expected = HEADER.join(",");
    let header = text.split(|&b| b == b'\n').next().unwrap_or_default();
    if header.strip_suffix(b"\r").unwrap_or(header) != expected.as_bytes() {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            format!("not a scalar CSV: its header is not `{expected}`"),
        ));
    }
    let complete_len = text.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    if complete_len < text.len() {
        file.set_len(complete_len as u64)?;
    }
    Ok(complete_len == 0)
}
