//! Across hosts, simulated on one machine: two actors, each in a network namespace of its own
//! with a veth pair to the host (its address exists only inside its namespace), talk gRPC over
//! TLS with the token to a learner bound to a host address of the first veth. One actor goes
//! through `scripts/delay_relay.py` (20 ms one way; this kernel has no `sch_netem`) and loses 5%
//! of its packets both ways (nft in its namespace); the other is partitioned (nft drops all its
//! packets) for longer than the learner's heartbeat timeout, then the partition is lifted. The
//! learner must drop the partitioned actor, the run must go on with the other, the actor must
//! register again and its chunks must count again, and the run must complete with every step
//! and episode counted.
//!
//! Needs root, `ip netns`, `nft` and `python3`; without any of them the test prints why and
//! passes (CI machines). The namespaces, veths and relays are removed on drop, also when the
//! test fails. `PNP_BIN` picks the binary (default: the one cargo built). Throughput against
//! added latency is measured by `scripts/netns_bench.py`, not here.

use std::io::{BufRead, BufReader};
use std::net::{Ipv4Addr, TcpListener};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime};

use pnp_cluster::ctl::{status_name, Ctl};
use pnp_proto::v1 as pb;

const HEARTBEAT_TIMEOUT_S: f64 = 1.5;
const LOSS_PERCENT: u32 = 5;
const DELAY_MS: u32 = 20;
const ROUNDS_OF_TWO: u64 = 40;
const N_STEPS: u64 = 256;

fn bin() -> PathBuf {
    std::env::var_os("PNP_BIN").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_BIN_EXE_pnp")))
}

fn sh(args: &[&str]) -> Result<String, String> {
    let out = Command::new(args[0]).args(&args[1..]).stdin(Stdio::null()).output().map_err(|e| format!("{}: {e}", args[0]))?;
    if out.status.success() {
        Ok(String::from_utf8_lossy(&out.stdout).into_owned())
    } else {
        Err(format!("`{}` failed: {}{}", args.join(" "), String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
    }
}

fn must(args: &[&str]) -> String {
    sh(args).unwrap_or_else(|e| panic!("{e}"))
}

fn euid() -> Option<u32> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    status.lines().find(|l| l.starts_with("Uid:"))?.split_whitespace().nth(2)?.parse().ok()
}

/// Why this machine cannot run the test, if it cannot.
fn skip_reason() -> Option<String> {
    if euid() != Some(0) {
        return Some("not root (network namespaces and nft need CAP_NET_ADMIN)".into());
    }
    for (tool, arg) in [("ip", "-V"), ("nft", "--version"), ("python3", "--version")] {
        if let Err(e) = sh(&[tool, arg]) {
            return Some(format!("`{tool}` is not usable here: {e}"));
        }
    }
    let probe = format!("pnpprobe{}", std::process::id());
    if let Err(e) = sh(&["ip", "netns", "add", &probe]) {
        return Some(format!("`ip netns add` does not work here: {e}"));
    }
    let nft = sh(&["ip", "netns", "exec", &probe, "nft", "add", "table", "inet", "probe"]);
    let _ = sh(&["ip", "netns", "del", &probe]);
    nft.err().map(|e| format!("nft does not work inside a network namespace here: {e}"))
}

/// Namespaces of earlier runs of this test whose process is gone (a test killed by a time-out
/// never ran its drop).
fn remove_stale_namespaces() {
    for line in sh(&["ip", "netns", "list"]).unwrap_or_default().lines() {
        let name = line.split_whitespace().next().unwrap_or("");
        if let Some(pid) = name.strip_prefix("pnpnet").and_then(|r| r.trim_end_matches(|c: char| c.is_ascii_alphabetic()).parse::<u32>().ok()) {
            if !Path::new(&format!("/proc/{pid}")).exists() {
                eprintln!("removing the stale namespace {name}");
                let _ = sh(&["ip", "netns", "del", name]);
            }
        }
    }
}

/// A free third octet x for 10.77.x.0/24 (nothing on this host has an address in it).
fn free_subnet() -> u8 {
    let addrs = sh(&["ip", "-4", "-o", "addr"]).unwrap_or_default();
    let start = (std::process::id() % 200) as u16 + 20;
    (0..234u16).map(|i| ((start + i - 20) % 234 + 20) as u8).find(|x| !addrs.contains(&format!("10.77.{x}."))).expect("a free 10.77.x.0/24")
}

/// One simulated host: a namespace, a veth pair, an address on each end.
struct Host {
    ns: String,
    host_if: String,
    host_addr: Ipv4Addr,
    addr: Ipv4Addr,
}

/// Everything the test made; all of it is removed on drop, processes first.
struct World {
    dir: tempfile::TempDir,
    hosts: Vec<Host>,
    procs: Vec<(String, Child)>,
    control: u16,
    metrics: u16,
    actor_port: u16,
    token: String,
    cert: PathBuf,
}

impl Drop for World {
    fn drop(&mut self) {
        for (_, c) in self.procs.iter_mut().rev() {
            let _ = c.kill();
            let _ = c.wait();
        }
        for h in &self.hosts {
            // Anything still running in the namespace is ours; then the namespace, whose
            // deletion removes its end of the veth and with it the pair.
            for pid in sh(&["ip", "netns", "pids", &h.ns]).unwrap_or_default().split_whitespace() {
                let _ = sh(&["kill", "-KILL", pid]);
            }
            if let Err(e) = sh(&["ip", "netns", "del", &h.ns]) {
                eprintln!("{e}");
            }
            let _ = sh(&["ip", "link", "del", &h.host_if]);
        }
        if std::env::var_os("PNP_TEST_KEEP").is_some() {
            let keep = Path::new("/tmp/pnp-test-keep");
            let _ = std::fs::create_dir_all(keep);
            for e in std::fs::read_dir(self.dir.path()).into_iter().flatten().flatten() {
                if e.path().extension().is_some_and(|x| x == "log") {
                    let _ = std::fs::copy(e.path(), keep.join(format!("netns-{}", e.file_name().to_string_lossy())));
                }
            }
            eprintln!("logs kept in {}", keep.display());
        }
    }
}

impl World {
    fn new(n_hosts: u8) -> World {
        let dir = tempfile::tempdir().unwrap();
        let token = format!("netns-token-{}", std::process::id());
        std::fs::write(dir.path().join("token"), &token).unwrap();
        let mut w = World { dir, hosts: Vec::new(), procs: Vec::new(), control: 0, metrics: 0, actor_port: 0, token, cert: PathBuf::new() };
        let x = free_subnet();
        let pid = std::process::id();
        for i in 0..n_hosts {
            let tag = (b'a' + i) as char;
            let h = Host {
                ns: format!("pnpnet{pid}{tag}"),
                host_if: format!("pnh{}{tag}", pid % 10_000_000),
                host_addr: Ipv4Addr::new(10, 77, x, 4 * i + 1),
                addr: Ipv4Addr::new(10, 77, x, 4 * i + 2),
            };
            must(&["ip", "netns", "add", &h.ns]);
            let (ns, hif) = (h.ns.clone(), h.host_if.clone());
            let (ha, a) = (format!("{}/30", h.host_addr), format!("{}/30", h.addr));
            w.hosts.push(h);
            must(&["ip", "link", "add", &hif, "type", "veth", "peer", "name", "eth0", "netns", &ns]);
            must(&["ip", "addr", "add", &ha, "dev", &hif]);
            must(&["ip", "link", "set", &hif, "up"]);
            for cmd in [vec!["ip", "link", "set", "lo", "up"], vec!["ip", "addr", "add", &a, "dev", "eth0"], vec!["ip", "link", "set", "eth0", "up"], vec!["ip", "route", "add", "default", "via", &ha[..ha.len() - 3]]] {
                let mut full = vec!["ip", "netns", "exec", &ns];
                full.extend(cmd);
                must(&full);
            }
        }
        // One certificate for every name the clients use: localhost (the control API, from
        // this host) and the learner's address on the first veth (the actors).
        let mut params = rcgen::CertificateParams::new(vec!["localhost".to_string()]).unwrap();
        params.subject_alt_names.push(rcgen::SanType::IpAddress(w.hosts[0].host_addr.into()));
        let key = rcgen::KeyPair::generate().unwrap();
        let cert = params.self_signed(&key).unwrap();
        w.cert = w.dir.path().join("cert.pem");
        std::fs::write(&w.cert, cert.pem()).unwrap();
        std::fs::write(w.dir.path().join("key.pem"), key.serialize_pem()).unwrap();
        w
    }

    fn path(&self, name: &str) -> String {
        self.dir.path().join(name).display().to_string()
    }

    fn runs(&self) -> PathBuf {
        self.dir.path().join("runs")
    }

    /// Starts `pnp ARGS` (in namespace `ns` if given) with the token, logging to `name.log`.
    fn spawn(&mut self, name: &str, ns: Option<&str>, args: &[String]) {
        let log = std::fs::OpenOptions::new().create(true).append(true).open(self.dir.path().join(format!("{name}.log"))).unwrap();
        let mut cmd = match ns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns]).arg(bin());
                c
            }
            None => Command::new(bin()),
        };
        cmd.args(args).arg("--token-file").arg(self.path("token")).stdin(Stdio::null()).stdout(log.try_clone().unwrap()).stderr(log);
        let child = cmd.spawn().unwrap_or_else(|e| panic!("start {name}: {e}"));
        self.procs.push((name.to_string(), child));
    }

    fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.path().join(format!("{name}.log"))).unwrap_or_default()
    }

    fn logs(&self) -> String {
        let mut s = String::new();
        for (name, _) in &self.procs {
            let text = self.log(name);
            let tail: Vec<&str> = text.lines().rev().take(30).collect();
            s.push_str(&format!("==== {name}\n{}\n", tail.into_iter().rev().collect::<Vec<_>>().join("\n")));
        }
        s
    }

    fn start_cluster(&mut self) {
        let disc = free_port("127.0.0.1");
        let args = ["discriminator", "--state", &self.path("disc"), "--listen", &format!("127.0.0.1:{disc}")].map(String::from);
        self.spawn("discriminator", None, &args);
        self.control = free_port("127.0.0.1");
        self.metrics = free_port("127.0.0.1");
        let learner_addr = self.hosts[0].host_addr.to_string();
        self.actor_port = free_port(&learner_addr);
        let args = [
            "learner",
            "--runs",
            &self.runs().display().to_string(),
            "--listen",
            &format!("127.0.0.1:{}", self.control),
            "--actor-listen",
            &format!("{learner_addr}:{}", self.actor_port),
            "--discriminator",
            &format!("http://127.0.0.1:{disc}"),
            "--heartbeat-timeout-s",
            &HEARTBEAT_TIMEOUT_S.to_string(),
            "--checkpoint-every",
            "10",
            "--metrics-listen",
            &format!("127.0.0.1:{}", self.metrics),
            "--tls-cert",
            &self.path("cert.pem"),
            "--tls-key",
            &self.path("key.pem"),
            "--log-format",
            "json",
        ]
        .map(String::from);
        self.spawn("learner", None, &args);
        let t0 = Instant::now();
        while self.ctl_opt().and_then(|c| c.health().ok()).is_none() {
            assert!(t0.elapsed() < Duration::from_secs(60), "the learner did not come up:\n{}", self.logs());
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// A delay relay on the learner's host address in front of the actor service; returns its
    /// port.
    fn start_relay(&mut self, name: &str, delay_ms: u32) -> u16 {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/delay_relay.py");
        let learner = format!("{}:{}", self.hosts[0].host_addr, self.actor_port);
        let log = std::fs::File::create(self.dir.path().join(format!("{name}.log"))).unwrap();
        let mut child = Command::new("python3")
            .arg(script)
            .args(["--listen", &format!("{}:0", self.hosts[0].host_addr), "--to", &learner, "--delay-ms", &delay_ms.to_string()])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(log)
            .spawn()
            .expect("start the delay relay");
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
        self.procs.push((name.to_string(), child));
        line.trim().strip_prefix("ready ").and_then(|a| a.rsplit(':').next()?.parse().ok()).unwrap_or_else(|| panic!("the relay said `{line}`"))
    }

    fn start_actor(&mut self, host: usize, name: &str, port: u16) {
        let h = &self.hosts[host];
        let (ns, url, metrics) = (h.ns.clone(), format!("https://{}:{port}", self.hosts[0].host_addr), format!("{}:9103", h.addr));
        let args = ["actor", "--learner", &url, "--name", name, "--transport", "grpc", "--tls-ca", &self.path("cert.pem"), "--metrics-listen", &metrics].map(String::from);
        self.spawn(&format!("actor-{name}"), Some(&ns), &args);
    }

    fn ctl_opt(&self) -> Option<Ctl> {
        Ctl::connect_tls(&format!("https://localhost:{}", self.control), Some(self.token.clone()), Some(&self.cert)).ok()
    }

    fn status(&self, run: &str) -> Option<pb::Run> {
        self.ctl_opt().and_then(|c| c.status(run).ok())
    }

    /// Polls the run until `pred` holds (or panics with the logs after `secs`).
    fn wait_for(&self, run: &str, secs: u64, what: &str, pred: impl Fn(&pb::Run) -> bool) -> pb::Run {
        let t0 = Instant::now();
        loop {
            if let Some(r) = self.status(run) {
                if pred(&r) {
                    return r;
                }
                assert_ne!(status_name(r.status), "failed", "run failed: {}\n{}", r.error, self.logs());
            }
            assert!(t0.elapsed() < Duration::from_secs(secs), "timed out waiting for {what}\n{}", self.logs());
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// Runs `nft ARGS` in host `i`'s namespace.
    fn nft(&self, i: usize, args: &str) -> String {
        let mut full = vec!["ip", "netns", "exec", &self.hosts[i].ns, "nft"];
        full.extend(args.split_whitespace());
        must(&full)
    }

    /// A table `fault` in host `i`'s namespace with input and output chains on its veth.
    fn fault_table(&self, i: usize) {
        self.nft(i, "add table inet fault");
        self.nft(i, "add chain inet fault in { type filter hook input priority 0 ; }");
        self.nft(i, "add chain inet fault out { type filter hook output priority 0 ; }");
    }

    /// Packets the table's rules dropped so far (the sum of their counters).
    fn dropped_packets(&self, i: usize) -> u64 {
        let t = self.nft(i, "list table inet fault");
        t.split_whitespace().collect::<Vec<_>>().windows(2).filter(|w| w[0] == "packets").filter_map(|w| w[1].parse::<u64>().ok()).sum()
    }

    fn metrics(&self, addr: &str) -> Option<String> {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect_timeout(&addr.parse().ok()?, Duration::from_secs(2)).ok()?;
        s.set_read_timeout(Some(Duration::from_secs(3))).ok()?;
        write!(s, "GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").ok()?;
        let mut out = String::new();
        s.read_to_string(&mut out).ok()?;
        Some(out)
    }
}

fn free_port(host: &str) -> u16 {
    TcpListener::bind((host, 0)).unwrap().local_addr().unwrap().port()
}

/// The value of the first sample of `name` in a Prometheus text page.
fn gauge(page: &str, name: &str) -> Option<f64> {
    page.lines().find(|l| l.starts_with(name) && l[name.len()..].starts_with([' ', '{']))?.rsplit(' ').next()?.parse().ok()
}

fn phase<'a>(r: &'a pb::Run, name: &str) -> &'a pb::PhaseState {
    r.phases.iter().find(|p| p.name == name).unwrap_or_else(|| panic!("no phase {name} in {r:?}"))
}

fn now_s() -> f64 {
    SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).unwrap().as_secs_f64()
}

/// (wall time, step) of every PPO update of `phase`, from the run's scalars.csv.
fn updates_of(runs: &Path, run: &str, phase: &str) -> Vec<(f64, u64)> {
    let csv = std::fs::read_to_string(runs.join(run).join("logs/scalars.csv")).unwrap_or_default();
    let tag = format!("{phase}/env_steps_per_s");
    csv.lines()
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f.len() == 4 && f[2] == tag).then(|| Some((f[0].parse().ok()?, f[1].parse().ok()?))).flatten()
        })
        .collect()
}

#[test]
fn actors_in_their_own_network_namespaces_survive_latency_loss_and_a_partition() {
    if let Some(why) = skip_reason() {
        eprintln!("SKIPPED actors_in_their_own_network_namespaces_survive_latency_loss_and_a_partition: {why}");
        return;
    }
    remove_stale_namespaces();
    let mut w = World::new(2);
    // The actors' addresses exist only in their namespaces: this host has no route of its own
    // to them beyond the veth, and neither namespace sees the other's address.
    let host_addrs = must(&["ip", "-4", "-o", "addr"]);
    assert!(!host_addrs.contains(&format!(" {}/", w.hosts[0].addr)) && !host_addrs.contains(&format!(" {}/", w.hosts[1].addr)), "{host_addrs}");
    let in_a = must(&["ip", "netns", "exec", &w.hosts[0].ns, "ip", "-4", "-o", "addr"]);
    assert!(in_a.contains(&w.hosts[0].addr.to_string()) && !in_a.contains(&w.hosts[1].addr.to_string()), "{in_a}");

    w.start_cluster();
    // Actor `a`: through the delay relay, with loss both ways in its namespace.
    let relay = w.start_relay("relay-a", DELAY_MS);
    w.fault_table(0);
    for (chain, dir) in [("in", "iifname"), ("out", "oifname")] {
        w.nft(0, &format!("add rule inet fault {chain} {dir} eth0 meta l4proto tcp numgen random mod 100 < {LOSS_PERCENT} counter drop"));
    }
    w.start_actor(0, "a", relay);
    // Actor `b`: straight to the learner's address; partitioned later.
    let port = w.actor_port;
    w.start_actor(1, "b", port);
    w.fault_table(1);

    let pick_episodes = 4;
    let total = ROUNDS_OF_TWO * 2 * N_STEPS;
    let spec = format!(
        r#"
name = "netns"
phases = ["demos", "airl-pick"]
[demos]
pick_episodes = {pick_episodes}
place_episodes = 2
[airl]
demo_batch_size = 64
total_timesteps_pick = {total}
[ppo]
n_steps = {N_STEPS}
batch_size = 64
n_epochs = 1
[cluster]
actors = 2
transport = "grpc"
"#
    );
    let spec_path = w.path("netns.toml");
    std::fs::write(&spec_path, spec).unwrap();
    let run = w.ctl_opt().expect("control API over TLS").start(&spec_path).unwrap().run_id;

    // Both actors work in the training phase: a round of two chunks (2 x 256 steps) comes in.
    // Actor `a` may join the phase some rounds after `b`: the heartbeat that tells it the phase
    // changed crosses the delay and the loss, and the rounds go on with `b` meanwhile.
    let updated = |r: &pb::Run, n: u64| r.current_phase == "airl-pick" && phase(r, "airl-pick").updates >= n;
    w.wait_for(&run, 120, "three updates of airl-pick", |r| updated(r, 3));
    let both = |u: &[(f64, u64)]| u.windows(2).any(|p| p[1].1 - p[0].1 == 2 * N_STEPS) || u.first().is_some_and(|f| f.1 == 2 * N_STEPS);
    let waiting = Instant::now();
    while !both(&updates_of(&w.runs(), &run, "airl-pick")) {
        assert!(waiting.elapsed() < Duration::from_secs(60), "no round with both actors: {:?}\n{}", updates_of(&w.runs(), &run, "airl-pick"), w.logs());
        std::thread::sleep(Duration::from_millis(200));
    }
    let b_metrics = format!("{}:9103", w.hosts[1].addr);
    let regs_before = w.metrics(&b_metrics).and_then(|m| gauge(&m, "pnp_actor_registrations")).expect("actor b's metrics, from this host across its veth");

    // Partition `b`: every packet on its veth dropped, both ways, for well past the timeout.
    let registered = |log: &str| log.lines().filter(|l| l.contains("actor registered") && l.contains(r#""name":"b""#)).count();
    let regs_b = registered(&w.log("learner"));
    w.nft(1, "add rule inet fault in iifname eth0 counter drop");
    w.nft(1, "add rule inet fault out oifname eth0 counter drop");
    let cut = Instant::now();
    while !w.log("learner").lines().any(|l| l.contains("dropped") && l.contains(r#""name":"b""#)) {
        assert!(cut.elapsed() < Duration::from_secs(30), "the learner never dropped the partitioned actor:\n{}", w.logs());
        std::thread::sleep(Duration::from_millis(100));
    }
    let dropped_after = cut.elapsed();
    let m = w.metrics(&format!("127.0.0.1:{}", w.metrics)).expect("the learner's metrics");
    assert!(gauge(&m, "pnp_learner_dropped_actors").is_some_and(|d| d >= 1.0), "{m}");
    // The run goes on with `a` alone: rounds of one chunk.
    let at_drop = w.status(&run).map(|r| phase(&r, "airl-pick").updates).unwrap_or(0);
    let r = w.wait_for(&run, 60, "two updates without the partitioned actor", |r| phase(r, "airl-pick").updates >= at_drop + 2 || status_name(r.status) == "completed");
    assert_eq!(status_name(r.status), "running", "the run ended before the partition was lifted: spec too short\n{}", w.logs());
    assert!(w.metrics(&b_metrics).is_none(), "actor b's metrics answered through the partition");
    while cut.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(w.dropped_packets(1) > 0, "the partition dropped nothing:\n{}", w.nft(1, "list table inet fault"));

    // Lift it: `b` registers again and its chunks count again.
    w.nft(1, "flush chain inet fault in");
    w.nft(1, "flush chain inet fault out");
    let lifted = Instant::now();
    while registered(&w.log("learner")) <= regs_b {
        assert!(lifted.elapsed() < Duration::from_secs(60), "the partitioned actor never registered again:\n{}", w.logs());
        std::thread::sleep(Duration::from_millis(100));
    }
    let rejoined_at = now_s();
    let rejoin_s = lifted.elapsed().as_secs_f64();
    // The actor's own count (its metrics mirror it every 500 ms).
    let mut regs_after = 0.0;
    while regs_after <= regs_before {
        assert!(lifted.elapsed() < Duration::from_secs(60), "actor b says it registered {regs_after} times, {regs_before} before the partition");
        std::thread::sleep(Duration::from_millis(200));
        regs_after = w.metrics(&b_metrics).and_then(|m| gauge(&m, "pnp_actor_registrations")).unwrap_or(0.0);
    }

    let r = w.wait_for(&run, 180, "completion", |r| matches!(status_name(r.status), "completed" | "stopped" | "failed"));
    assert_eq!(status_name(r.status), "completed", "{}\n{}", r.error, w.logs());
    for p in ["demos", "airl-pick"] {
        assert_eq!(status_name(phase(&r, p).status), "completed", "{p}");
    }
    // Every episode of the demonstrations, once, in order, though `a` lost packets throughout.
    let data = pnp_common::DemoDataset::read(&w.runs().join(&run).join("demos/pick.safetensors"), None).unwrap();
    assert_eq!((data.len(), data.horizon()), (pick_episodes as usize, 600));
    // Every update counted once: each took one chunk of 256 steps per live actor (1 or 2), the
    // counters add up to the phase's, and the phase stopped at the first round past its total.
    let ups = updates_of(&w.runs(), &run, "airl-pick");
    let p = phase(&r, "airl-pick");
    assert_eq!(ups.len() as u64, p.updates, "{ups:?}");
    let steps: Vec<u64> = std::iter::once(ups[0].1).chain(ups.windows(2).map(|u| u[1].1 - u[0].1)).collect();
    assert!(steps.iter().all(|s| *s == N_STEPS || *s == 2 * N_STEPS), "rounds of {steps:?} steps");
    assert_eq!(steps.iter().sum::<u64>(), p.env_steps);
    assert_eq!(ups.last().unwrap().1, p.env_steps);
    assert!(p.env_steps >= total && p.env_steps - steps.last().unwrap() < total, "{} steps for a total of {total}", p.env_steps);
    // Some rounds ran without `b` (the partition), and after it rejoined its chunks were in
    // rounds again.
    let alone = steps.iter().filter(|s| **s == N_STEPS).count();
    assert!(alone >= 2, "no round ran without the partitioned actor: {steps:?}");
    let both_after = ups.iter().zip(&steps).filter(|((t, _), s)| *t > rejoined_at && **s == 2 * N_STEPS).count();
    assert!(both_after >= 1, "no round with both actors after the rejoin: {ups:?} {steps:?}");
    let lossy = w.dropped_packets(0);
    assert!(lossy > 0, "the loss rule dropped nothing");
    let m = w.metrics(&format!("127.0.0.1:{}", w.metrics)).unwrap_or_default();
    eprintln!(
        "netns: {} updates, {} env steps ({} rounds without b); b dropped {:.1} s after the cut, registered again {:.1} s after the lift; {} packets of a lost; learner dropped chunks: {}",
        p.updates,
        p.env_steps,
        alone,
        dropped_after.as_secs_f64(),
        rejoin_s,
        lossy,
        m.lines().filter(|l| l.starts_with("pnp_learner_dropped_chunks_total")).collect::<Vec<_>>().join("; ")
    );
}
