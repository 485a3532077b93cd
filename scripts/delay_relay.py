#!/usr/bin/env python3
"""A TCP relay that adds a fixed one-way delay, for testing the cluster across simulated hosts.

This machine's kernel has no `sch_netem` (`tc qdisc add ... netem delay` fails: the qdisc is
not built and there are no modules), so latency comes from this relay instead: it accepts
connections on --listen, opens one to --to for each, and forwards the bytes of each direction
`delay` seconds after it read them, in order (a reader task stamps each read, a writer task
waits for the stamp plus the delay, then writes). A half-close (EOF) is forwarded after the
same delay; a reset or error closes both sides.

What it is not: it delays bytes, not packets. The TCP connections on either side of it see
the short round trip to the relay, so TCP's congestion window, retransmission timer and
bandwidth-delay limits do not see the added delay (netem's would); the application (gRPC's
request/response turns, HTTP/2 flow-control updates, TLS handshakes) does see it in full:
every turn costs 2 x delay. Buffering is bounded (--max-queued-mb per direction), then the
reader waits, so a slow receiver slows the sender as TCP would.

    delay_relay.py --listen 10.77.1.1:7000 --to 10.77.1.1:50052 --delay-ms 20

Each line on stdin ("35") sets a new delay in ms for bytes read from then on (the delay of
bytes already queued is kept, so order is never broken). It prints `ready HOST:PORT` on
stdout once listening, and exits on SIGTERM or when stdin closes with --exit-on-stdin-eof.
"""

import argparse
import asyncio
import signal
import socket
import sys
import time


class Relay:
    def __init__(self, to_host, to_port, delay_s, max_queued, trace=None):
        self.trace = trace
        self.to_host, self.to_port = to_host, to_port
        self.delay_s = delay_s
        self.max_queued = max_queued
        self.connections = 0
        self.bytes = 0

    async def pump(self, reader, writer, name, conn):
        """Reads from `reader`, writes to `writer` each read `delay` after it was read."""
        queue = asyncio.Queue()
        room = asyncio.Semaphore(max(1, self.max_queued // 65536))

        async def read_side():
            try:
                while True:
                    await room.acquire()
                    data = await reader.read(65536)
                    if self.trace:
                        self.trace.write(f"{time.time():.6f} {conn} {name} {len(data)}\n")
                    queue.put_nowait((time.monotonic() + self.delay_s, data))
                    if not data:
                        return
            except (ConnectionError, OSError):
                queue.put_nowait((0.0, None))

        async def write_side():
            try:
                while True:
                    due, data = await queue.get()
                    room.release()
                    if data is None:  # the other side failed: close this one
                        writer.transport.abort()
                        return
                    wait = due - time.monotonic()
                    if wait > 0:
                        await asyncio.sleep(wait)
                    if not data:
                        if writer.can_write_eof():
                            writer.write_eof()
                        return
                    writer.write(data)
                    self.bytes += len(data)
                    await writer.drain()
            except (ConnectionError, OSError):
                reader_task.cancel()
                writer.transport.abort()

        reader_task = asyncio.ensure_future(read_side())
        await asyncio.gather(reader_task, write_side(), return_exceptions=True)

    async def handle(self, c_reader, c_writer):
        self.connections += 1
        nodelay(c_writer)
        try:
            u_reader, u_writer = await asyncio.open_connection(self.to_host, self.to_port)
        except OSError as e:
            print(f"relay: cannot reach {self.to_host}:{self.to_port}: {e}", file=sys.stderr, flush=True)
            c_writer.transport.abort()
            return
        nodelay(u_writer)
        await asyncio.gather(self.pump(c_reader, u_writer, "up", self.connections), self.pump(u_reader, c_writer, "down", self.connections), return_exceptions=True)
        for w in (c_writer, u_writer):
            w.close()


def nodelay(writer):
    sock = writer.get_extra_info("socket")
    if sock is not None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


def host_port(s):
    host, _, port = s.rpartition(":")
    return host.strip("[]"), int(port)


async def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", required=True, help="HOST:PORT to accept on")
    p.add_argument("--to", required=True, help="HOST:PORT to forward to")
    p.add_argument("--delay-ms", type=float, default=0.0, help="one-way delay added in each direction")
    p.add_argument("--max-queued-mb", type=float, default=16.0, help="bytes held per direction before reading pauses")
    p.add_argument("--exit-on-stdin-eof", action="store_true")
    p.add_argument("--trace", help="append `unix_time connection up|down bytes` for every read to this file")
    a = p.parse_args()
    relay = Relay(*host_port(a.to), a.delay_ms / 1000.0, int(a.max_queued_mb * 1024 * 1024), open(a.trace, "a", buffering=1) if a.trace else None)
    lhost, lport = host_port(a.listen)
    server = await asyncio.start_server(relay.handle, lhost, lport, reuse_address=True)
    print(f"ready {lhost}:{server.sockets[0].getsockname()[1]}", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)

    def on_stdin():
        line = sys.stdin.readline()
        if not line:
            loop.remove_reader(sys.stdin)
            if a.exit_on_stdin_eof:
                stop.set()
            return
        try:
            relay.delay_s = float(line.strip()) / 1000.0
            print(f"delay {line.strip()} ms", flush=True)
        except ValueError:
            print(f"relay: not a delay in ms: {line.strip()!r}", file=sys.stderr, flush=True)

    try:
        loop.add_reader(sys.stdin, on_stdin)
    except (OSError, ValueError, PermissionError):
        pass  # stdin is /dev/null or not pollable: the delay stays fixed
    await stop.wait()
    server.close()
    print(f"relay: {relay.connections} connections, {relay.bytes} bytes", file=sys.stderr, flush=True)


if __name__ == "__main__":
    asyncio.run(main())
