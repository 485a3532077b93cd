//! A few minutes of `pnp bench soak` (the longer runs are in docs/cluster.md): training runs
//! while the learner, the discriminator and the actor are killed at random, and nothing is lost
//! or counted twice. Over iceoryx2, the main job's transport (the hour over each transport is in
//! docs/cluster.md).

use std::process::Command;
use std::time::Duration;

mod support;

#[test]
fn runs_under_random_kills_complete_with_nothing_lost_or_counted_twice() {
    let dir = tempfile::tempdir().unwrap();
    let ran = support::run(
        Command::new(env!("CARGO_BIN_EXE_pnp"))
            .args(["bench", "soak", "--minutes", "2.5", "--seed", "3", "--mean-gap", "12", "--transport", "iceoryx2", "--json", "--runs"])
            .arg(dir.path().join("runs")),
        Duration::from_secs(20 * 60),
    );
    assert!(!ran.timed_out, "the soak hung:\n{}\n{}", ran.text(), ran.stacks);
    let text = ran.text();
    let json = String::from_utf8_lossy(&ran.output.stdout).lines().find(|l| l.starts_with('{')).map(str::to_string);
    let r: serde_json::Value = serde_json::from_str(&json.unwrap_or_else(|| panic!("no report: {text}"))).unwrap();
    assert!(ran.output.status.success(), "{r:#}\n{text}");
    assert_eq!(r["completed"], true, "{r:#}");
    assert_eq!(r["lost"], 0, "{r:#}");
    assert_eq!(r["double_counted"], 0, "{r:#}");
    assert!(r["kills"].as_u64().unwrap() >= 3, "too few kills to say much: {r:#}");
    let recoveries = r["recovery_s"].as_array().unwrap();
    assert_eq!(recoveries.len() as u64, r["kills"].as_u64().unwrap(), "every kill was recovered from: {r:#}");
    assert!(r["restarts"].as_u64().unwrap() >= 1, "{r:#}");
    assert_eq!(r["stalls"], 0, "{r:#}");
}
