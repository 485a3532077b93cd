//! Half a minute of `pnp bench load` with two actors of two workcells over iceoryx2 (the
//! 10-minute runs with 8 actors are in docs/cluster.md): every chunk the learner took from its
//! transports was used in a round or dropped with a reason, the actors' sent chunks are all
//! accounted for, and the control API answered every call.

use std::process::Command;
use std::time::Duration;

mod support;

#[test]
fn under_load_every_chunk_is_used_or_counted_and_the_control_api_answers() {
    let dir = tempfile::tempdir().unwrap();
    let ran = support::run(
        Command::new(env!("CARGO_BIN_EXE_pnp"))
            .args(["bench", "load", "--minutes", "0.5", "--actors", "2", "--workcells", "2", "--transport", "iceoryx2", "--json", "--runs"])
            .arg(dir.path().join("runs")),
        Duration::from_secs(10 * 60),
    );
    assert!(!ran.timed_out, "the load run hung:\n{}\n{}", ran.text(), ran.stacks);
    let text = ran.text();
    let json = String::from_utf8_lossy(&ran.output.stdout).lines().find(|l| l.starts_with('{')).map(str::to_string);
    let r: serde_json::Value = serde_json::from_str(&json.unwrap_or_else(|| panic!("no report: {text}"))).unwrap();
    assert!(ran.output.status.success(), "{r:#}\n{text}");
    let n = |k: &str| r[k].as_i64().unwrap_or_else(|| panic!("{k} missing: {r:#}"));
    assert!(n("updates") >= 3 && n("env_steps") > 0, "{r:#}");
    assert_eq!(n("unaccounted"), 0, "{r:#}");
    let dropped: i64 = r["chunks_dropped"].as_object().unwrap().values().map(|v| v.as_i64().unwrap()).sum();
    assert_eq!(n("chunks_received"), n("chunks_used") + dropped, "{r:#}");
    // What the actors sent and the learner never took was queued when the run stopped: at most
    // a queue's worth per workcell (iceoryx2 holds 4 chunks per actor, plus one being sent).
    assert!((0..=2 * 2 * 5).contains(&n("in_flight_at_stop")), "{r:#}");
    assert_eq!(n("control_failures"), 0, "{r:#}");
    assert!(n("control_calls") >= 100, "{r:#}");
    assert_eq!(n("actors_dropped"), 0, "{r:#}");
}
