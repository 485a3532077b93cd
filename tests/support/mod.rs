//! What the end-to-end tests share: running a command with a deadline, so that a hang fails
//! the test with what the process was doing instead of holding the suite until CI's limit.

#![allow(dead_code)] // each test binary uses its own part of this

use std::io::Read;
use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// The outcome of [`run`]: the output, and whether the deadline cut it off.
pub struct Ran {
    pub output: Output,
    pub timed_out: bool,
    /// On a time-out: every thread's stack of the process and its children (gdb), where gdb is
    /// installed, else the kernel's wait channel of each thread.
    pub stacks: String,
}

impl Ran {
    /// stdout then stderr, as text.
    pub fn text(&self) -> String {
        format!("{}{}", String::from_utf8_lossy(&self.output.stdout), String::from_utf8_lossy(&self.output.stderr))
    }
}

/// Runs `cmd` with stdin closed and stdout and stderr captured; past `timeout` records the
/// stacks of the process and its children, then kills them.
pub fn run(cmd: &mut Command, timeout: Duration) -> Ran {
    let what = format!("{cmd:?}");
    let mut child = cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap_or_else(|e| panic!("cannot start {what}: {e}"));
    let (out_t, err_t) = (drain(child.stdout.take().unwrap()), drain(child.stderr.take().unwrap()));
    let deadline = Instant::now() + timeout;
    let (status, timed_out, stacks) = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break (s, false, String::new());
        }
        if Instant::now() > deadline {
            eprintln!("timed out after {timeout:?}: {what}");
            let stacks = stacks_of_tree(child.id());
            kill_tree(&mut child);
            break (child.wait().unwrap(), true, stacks);
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    Ran { output: Output { status, stdout: out_t.join().unwrap(), stderr: err_t.join().unwrap() }, timed_out, stacks }
}

fn drain(mut r: impl Read + Send + 'static) -> std::thread::JoinHandle<Vec<u8>> {
    std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = r.read_to_end(&mut v);
        v
    })
}

/// The pids of `pid`'s children (one level: the embedded cluster's roles).
fn children(pid: u32) -> Vec<u32> {
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else { return Vec::new() };
    let mut found = Vec::new();
    for t in tasks.filter_map(|t| t.ok()) {
        if let Ok(c) = std::fs::read_to_string(t.path().join("children")) {
            found.extend(c.split_whitespace().filter_map(|p| p.parse::<u32>().ok()));
        }
    }
    found
}

fn stacks_of_tree(pid: u32) -> String {
    let mut all = String::new();
    for p in std::iter::once(pid).chain(children(pid)) {
        let cmdline = std::fs::read(format!("/proc/{p}/cmdline")).map(|c| String::from_utf8_lossy(&c).replace('\0', " ")).unwrap_or_default();
        all.push_str(&format!("==== pid {p}: {cmdline}\n"));
        let gdb = Command::new("gdb").args(["-p", &p.to_string(), "-batch", "-nx", "-ex", "thread apply all bt 30"]).stdin(Stdio::null()).output();
        match gdb {
            Ok(o) if o.status.success() => all.push_str(&String::from_utf8_lossy(&o.stdout)),
            _ => {
                for t in std::fs::read_dir(format!("/proc/{p}/task")).into_iter().flatten().filter_map(|t| t.ok()) {
                    let read = |f: &str| std::fs::read_to_string(t.path().join(f)).unwrap_or_default().trim().to_string();
                    all.push_str(&format!("thread {} {}: wchan {}\n", t.file_name().to_string_lossy(), read("comm"), read("wchan")));
                }
            }
        }
    }
    all
}

fn kill_tree(child: &mut Child) {
    for c in children(child.id()) {
        let _ = Command::new("kill").args(["-KILL", &c.to_string()]).status();
    }
    let _ = child.kill();
}

/// The last `lines` lines of every `*.log` under `dir` (recursively), for a failure message.
pub fn log_tails(dir: &Path, lines: usize) -> String {
    let mut all = String::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().filter_map(|e| e.ok()) {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "log") {
                let text = std::fs::read_to_string(&p).unwrap_or_default();
                let v: Vec<&str> = text.lines().collect();
                all.push_str(&format!("---- {} (last {} lines)\n{}\n", p.display(), lines, v[v.len().saturating_sub(lines)..].join("\n")));
            }
        }
    }
    all
}

/// The `pnp` under test with `args`, within `timeout`; a hang fails the test with the stacks.
pub fn pnp(args: &[&str], timeout: Duration) -> Ran {
    let ran = run(Command::new(env!("CARGO_BIN_EXE_pnp")).args(args), timeout);
    assert!(!ran.timed_out, "pnp {args:?} hung:\n{}\n{}", ran.text(), ran.stacks);
    ran
}

/// As [`pnp`], which must succeed; its stdout.
pub fn pnp_ok(args: &[&str], timeout: Duration) -> String {
    let ran = pnp(args, timeout);
    assert!(ran.output.status.success(), "pnp {args:?} failed:\n{}", ran.text());
    String::from_utf8_lossy(&ran.output.stdout).to_string()
}
