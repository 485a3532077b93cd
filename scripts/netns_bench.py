#!/usr/bin/env python3
"""Training throughput against added one-way latency, across simulated hosts on this machine.

Two actors, each in a network namespace of its own (a veth pair to the host; the actor's
address exists only inside its namespace), talk gRPC over TLS with a token to a learner and a
discriminator on the host. Each actor reaches the learner through `scripts/delay_relay.py`,
which adds a fixed one-way delay in each direction (this kernel has no `sch_netem`, so `tc
netem` cannot be used; see the relay's docstring for what that changes). For each delay, a
short run (demonstrations, then an AIRL pick phase of sync PPO rounds) is started through the
control API and its airl-pick scalars are read back: env steps/s, and where a round's time went.
`direct` rows connect the actors to the learner without a relay.

    sudo python3 scripts/netns_bench.py --delays direct,0,5,20,50 --json

Needs root, `ip netns`, `openssl`, and the `pnp` binary (`--bin`, else $PNP_BIN, else
target/release/pnp). Everything it makes (namespaces, veths, processes, a temp dir) is removed
at exit, also on Ctrl-C or an error.
"""

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def sh(*args, check=True):
    r = subprocess.run(args, stdin=subprocess.DEVNULL, capture_output=True, text=True)
    if check and r.returncode != 0:
        raise RuntimeError(f"`{' '.join(args)}` failed: {r.stdout}{r.stderr}")
    return r.stdout


def free_port(host):
    s = socket.socket()
    s.bind((host, 0))
    p = s.getsockname()[1]
    s.close()
    return p


class World:
    def __init__(self, bin_path, keep, trace=False):
        self.bin = bin_path
        self.trace = trace
        self.keep = keep
        self.dir = Path(tempfile.mkdtemp(prefix="pnp-netns-bench-"))
        self.procs = {}
        self.hosts = []
        pid = os.getpid()
        addrs = sh("ip", "-4", "-o", "addr")
        x = next(x for x in range(30, 250) if f"10.77.{x}." not in addrs)
        for i, tag in enumerate("ab"):
            h = {"ns": f"pnpbench{pid}{tag}", "host_if": f"pnb{pid % 10_000_000}{tag}", "host_addr": f"10.77.{x}.{4 * i + 1}", "addr": f"10.77.{x}.{4 * i + 2}"}
            self.hosts.append(h)
            sh("ip", "netns", "add", h["ns"])
            sh("ip", "link", "add", h["host_if"], "type", "veth", "peer", "name", "eth0", "netns", h["ns"])
            sh("ip", "addr", "add", f"{h['host_addr']}/30", "dev", h["host_if"])
            sh("ip", "link", "set", h["host_if"], "up")
            for cmd in (["ip", "link", "set", "lo", "up"], ["ip", "addr", "add", f"{h['addr']}/30", "dev", "eth0"], ["ip", "link", "set", "eth0", "up"], ["ip", "route", "add", "default", "via", h["host_addr"]]):
                sh("ip", "netns", "exec", h["ns"], *cmd)
        self.learner_addr = self.hosts[0]["host_addr"]
        self.token = self.dir / "token"
        self.token.write_text(f"bench-token-{pid}-{os.urandom(8).hex()}")
        self.cert, self.key = self.dir / "cert.pem", self.dir / "key.pem"
        sh("openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-days", "1", "-subj", "/CN=pnp-learner",
           "-addext", f"subjectAltName=DNS:localhost,IP:{self.learner_addr}", "-addext", "basicConstraints=critical,CA:FALSE", "-keyout", str(self.key), "-out", str(self.cert))

    def spawn(self, name, args, ns=None, stdout=None):
        log = open(self.dir / f"{name}.log", "ab")
        prefix = ["ip", "netns", "exec", ns] if ns else []
        p = subprocess.Popen(prefix + args, stdin=subprocess.DEVNULL, stdout=stdout or log, stderr=log)
        self.procs[name] = p
        return p

    def stop(self, name):
        p = self.procs.pop(name, None)
        if p is not None:
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def ctl(self, *args):
        return sh(str(self.bin), "ctl", "--addr", f"https://localhost:{self.control}", "--tls-ca", str(self.cert), "--token-file", str(self.token), *args)

    def start_cluster(self):
        disc = free_port("127.0.0.1")
        self.spawn("discriminator", [str(self.bin), "discriminator", "--state", str(self.dir / "disc"), "--listen", f"127.0.0.1:{disc}", "--token-file", str(self.token)])
        self.control = free_port("127.0.0.1")
        self.actor_port = free_port(self.learner_addr)
        self.spawn("learner", [str(self.bin), "learner", "--runs", str(self.dir / "runs"), "--listen", f"127.0.0.1:{self.control}",
                               "--actor-listen", f"{self.learner_addr}:{self.actor_port}", "--discriminator", f"http://127.0.0.1:{disc}",
                               "--tls-cert", str(self.cert), "--tls-key", str(self.key), "--token-file", str(self.token)])
        t0 = time.time()
        while True:
            try:
                self.ctl("health")
                return
            except RuntimeError:
                if time.time() - t0 > 60:
                    raise RuntimeError("the learner did not come up:\n" + (self.dir / "learner.log").read_text())
                time.sleep(0.2)

    def start_actors(self, delay):
        """(Re)starts both actors, through a relay with `delay` ms each way, or direct (None)."""
        for i, h in enumerate(self.hosts):
            self.stop(f"actor-{i}")
            self.stop(f"relay-{i}")
            port = self.actor_port
            if delay is not None:
                p = self.spawn(f"relay-{i}", [sys.executable, str(ROOT / "scripts/delay_relay.py"), "--listen", f"{self.learner_addr}:0",
                                              "--to", f"{self.learner_addr}:{self.actor_port}", "--delay-ms", str(delay)]
                               + (["--trace", str(self.dir / f"relay-{i}.trace")] if self.trace else []), stdout=subprocess.PIPE)
                line = p.stdout.readline().decode().strip()
                port = int(line.rsplit(":", 1)[1])
            self.spawn(f"actor-{i}", [str(self.bin), "actor", "--learner", f"https://{self.learner_addr}:{port}", "--name", f"actor-{i}",
                                      "--transport", "grpc", "--tls-ca", str(self.cert), "--token-file", str(self.token)], ns=h["ns"])

    def close(self):
        for name in list(self.procs)[::-1]:
            self.stop(name)
        for h in self.hosts:
            for pid in sh("ip", "netns", "pids", h["ns"], check=False).split():
                sh("kill", "-KILL", pid, check=False)
            sh("ip", "netns", "del", h["ns"], check=False)
            sh("ip", "link", "del", h["host_if"], check=False)
        if self.keep:
            print(f"kept {self.dir}", file=sys.stderr)
        else:
            shutil.rmtree(self.dir, ignore_errors=True)


def spec(rounds, n_steps, epochs):
    return f"""
name = "netns-bench"
phases = ["demos", "airl-pick"]
[demos]
pick_episodes = 2
place_episodes = 1
[airl]
demo_batch_size = 64
total_timesteps_pick = {rounds * 2 * n_steps}
[ppo]
n_steps = {n_steps}
batch_size = 64
n_epochs = {epochs}
[cluster]
actors = 2
transport = "grpc"
"""


def measure(w, spec_path, timeout_s):
    run = w.ctl("start", str(spec_path)).strip().splitlines()[0].strip()
    t0 = time.time()
    while True:
        st = json.loads(w.ctl("status", run))
        if st["status"] in ("completed", "failed", "stopped"):
            break
        if time.time() - t0 > timeout_s:
            raise RuntimeError(f"run {run} did not finish in {timeout_s} s: {st}")
        time.sleep(0.5)
    if st["status"] != "completed":
        raise RuntimeError(f"run {run} did not complete: {st}")
    rows = {}
    for line in (w.dir / "runs" / run / "logs" / "scalars.csv").read_text().splitlines():
        f = line.split(",")
        if len(f) == 4 and f[2].startswith("airl-pick/"):
            rows.setdefault(f[2].split("/", 1)[1], []).append((float(f[0]), int(f[1]), float(f[3])))
    sps = rows["env_steps_per_s"]
    (t_first, s_first, _), (t_last, s_last, sps_phase) = sps[0], sps[-1]
    mean = lambda k: statistics.fmean(v for _, _, v in rows[k][1:]) if len(rows.get(k, [])) > 1 else float("nan")
    return {
        "run": run,
        "updates": len(sps),
        "env_steps": s_last,
        "env_steps_per_s": round(sps_phase, 1),
        # Between the first and the last update: without the phase's start-up.
        "env_steps_per_s_steady": round((s_last - s_first) / max(t_last - t_first, 1e-9), 1),
        "round_s": round((t_last - t_first) / max(len(sps) - 1, 1), 3),
        "wait_s": round(mean("time/wait_s"), 3),
        "update_s": round(mean("time/update_s"), 3),
        "learner_busy_fraction": round(rows["learner_busy_fraction"][-1][2], 3),
    }


def summary(results, delays):
    """Per delay, the median over passes of steady env steps/s and round time."""
    out = []
    for d in delays:
        key = "direct" if d is None else d
        rs = [r for r in results if r["one_way_delay_ms"] == key]
        if rs:
            out.append({
                "one_way_delay_ms": key,
                "passes": len(rs),
                "env_steps_per_s_steady": round(statistics.median(r["env_steps_per_s_steady"] for r in rs), 1),
                "env_steps_per_s_min_max": [min(r["env_steps_per_s_steady"] for r in rs), max(r["env_steps_per_s_steady"] for r in rs)],
                "round_s": round(statistics.median(r["round_s"] for r in rs), 3),
                "wait_s": round(statistics.median(r["wait_s"] for r in rs), 3),
                "update_s": round(statistics.median(r["update_s"] for r in rs), 3),
            })
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bin", default=os.environ.get("PNP_BIN", str(ROOT / "target/release/pnp")))
    p.add_argument("--delays", default="direct,0,5,20,50", help="one-way delays in ms, comma-separated; `direct` for no relay")
    p.add_argument("--rounds", type=int, default=20, help="PPO rounds of both actors per run")
    p.add_argument("--n-steps", type=int, default=512)
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--repeat", type=int, default=1, help="passes over the delays")
    p.add_argument("--warmup", type=int, default=1, help="runs before the first measured one, not recorded (the first run of a learner pays start-up costs)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--keep", action="store_true", help="keep the temp dir (logs, runs)")
    p.add_argument("--trace", action="store_true", help="the relays log every read (relay-N.trace in the kept dir)")
    a = p.parse_args()
    if os.geteuid() != 0:
        sys.exit("netns_bench.py needs root (network namespaces)")
    delays = [None if d.strip() == "direct" else float(d) for d in a.delays.split(",")]
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    w = World(Path(a.bin), a.keep or a.trace, a.trace)
    results = []
    try:
        w.start_cluster()
        spec_path = w.dir / "bench.toml"
        spec_path.write_text(spec(a.rounds, a.n_steps, a.epochs))
        for _ in range(a.warmup):
            w.start_actors(delays[0])
            measure(w, spec_path, 600)
        for rep in range(a.repeat):
            # Each pass starts one delay later, so slow drift in the machine's load spreads
            # over every delay instead of landing on one.
            for d in delays[rep % len(delays):] + delays[:rep % len(delays)]:
                w.start_actors(d)
                r = {"one_way_delay_ms": "direct" if d is None else d, "pass": rep, **measure(w, spec_path, 600)}
                results.append(r)
                print(json.dumps(r) if a.json else f"{r['one_way_delay_ms']!s:>6} ms: {r['env_steps_per_s_steady']:8.1f} env steps/s (round {r['round_s']} s, wait {r['wait_s']} s, update {r['update_s']} s)", file=sys.stderr, flush=True)
    finally:
        w.close()
    out = {
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "command": " ".join(["python3", "scripts/netns_bench.py"] + sys.argv[1:]),
        "actors": 2,
        "n_steps": a.n_steps,
        "rounds": a.rounds,
        "epochs": a.epochs,
        "cpus": os.cpu_count(),
        "load_avg_at_end": os.getloadavg(),
        "results": results,
        "median": summary(results, delays),
    }
    print(json.dumps(out, indent=1) if a.json else json.dumps(out))


if __name__ == "__main__":
    main()
