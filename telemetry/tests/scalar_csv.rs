//! `scalars.csv` read back with the `csv` crate, and resumed runs appending to it.

use std::io::Write;
use std::path::Path;

use pnp_telemetry::{RunLog, SCALARS_CSV, ScalarCsv};

/// `(header, rows as (step, tag, value))`.
fn read(path: &Path) -> (Vec<String>, Vec<(i64, String, f64)>) {
    let mut reader = csv::Reader::from_path(path).unwrap();
    let header = reader.headers().unwrap().iter().map(String::from).collect();
    let rows = reader
        .records()
        .map(|r| {
            let r = r.unwrap();
            assert!(
                r[0].parse::<f64>().unwrap() > 1.0e9,
                "wall_time_s is seconds since the epoch: {}",
                &r[0]
            );
            (
                r[1].parse().unwrap(),
                r[2].to_owned(),
                r[3].parse().unwrap(),
            )
        })
        .collect();
    (header, rows)
}

#[test]
fn round_trip_keeps_every_value_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.csv");
    let mut csv = ScalarCsv::create(&path).unwrap();
    let values = [
        0.1,
        -3.0,
        1e-7,
        1.0e300,
        -0.0,
        f64::INFINITY,
        f64::NEG_INFINITY,
    ];
    for (step, &v) in values.iter().enumerate() {
        csv.write_scalar("a", step as i64, v).unwrap();
    }
    csv.write_scalars(-1, &[("tag, with comma", 2.5), ("b", f64::NAN)])
        .unwrap();
    csv.flush().unwrap();

    let (header, rows) = read(&path);
    assert_eq!(header, ["wall_time_s", "step", "tag", "value"]);
    for (row, (step, &v)) in rows.iter().zip(values.iter().enumerate()) {
        assert_eq!((row.0, row.1.as_str()), (step as i64, "a"));
        assert_eq!(
            row.2.to_bits(),
            v.to_bits(),
            "value {v} read back as {}",
            row.2
        );
    }
    assert_eq!(rows[values.len()].1, "tag, with comma");
    assert!(rows[values.len() + 1].2.is_nan());
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(
        text.contains(",b,nan\n") && text.contains(",a,inf\n") && text.contains(",a,-inf\n"),
        "{text}"
    );
}

#[test]
fn reopening_appends_under_one_header() {
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("run-1").join("logs");
    for step in 0..3 {
        let mut log = RunLog::open(&logs).unwrap();
        log.scalar("loss", step, step as f64).unwrap();
        log.flush().unwrap();
    }
    let path = logs.join(SCALARS_CSV);
    let (_, rows) = read(&path);
    assert_eq!(
        rows,
        vec![
            (0, "loss".into(), 0.0),
            (1, "loss".into(), 1.0),
            (2, "loss".into(), 2.0)
        ]
    );
    let text = std::fs::read_to_string(&path).unwrap();
    assert_eq!(text.matches("wall_time_s").count(), 1, "{text}");
}

#[test]
fn reopening_cuts_a_torn_last_row() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.csv");
    let mut csv = ScalarCsv::create(&path).unwrap();
    csv.write_scalar("loss", 0, 1.0).unwrap();
    csv.flush().unwrap();
    drop(csv);
    std::fs::OpenOptions::new()
        .append(true)
        .open(&path)
        .unwrap()
        .write_all(b"1767225600.0,1,lo")
        .unwrap();

    let mut csv = ScalarCsv::create(&path).unwrap();
    csv.write_scalar("loss", 1, 2.0).unwrap();
    csv.flush().unwrap();
    let (_, rows) = read(&path);
    assert_eq!(rows, vec![(0, "loss".into(), 1.0), (1, "loss".into(), 2.0)]);
}

#[test]
fn refuses_to_append_to_another_kind_of_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("other.csv");
    std::fs::write(&path, "a,b\n1,2\n").unwrap();
    let err = ScalarCsv::create(&path).unwrap_err();
    assert_eq!(err.kind(), std::io::ErrorKind::InvalidData);
    assert!(err.to_string().contains("other.csv"), "{err}");
    assert_eq!(
        std::fs::read_to_string(&path).unwrap(),
        "a,b\n1,2\n",
        "left untouched"
    );
}
