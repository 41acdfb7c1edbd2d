#!/usr/bin/python3
"""Soak of `layerscan serve`'s event stream (issue 6, acceptance 4): while virtual prints run, N concurrent
event subscribers read every event, a slow client never reads its stream, and churning clients connect and drop
their connections mid-stream (half of them with a TCP reset); a probe keeps asking for the state. Prints the
daemon's resident memory (VmRSS from /proc/PID/status) before, during and after, per job, and the event counts.

    /usr/bin/python3 bench/soak_service.py --layerscan build/daemon/layerscan [--subscribers 100] [--jobs 3]
                                           [--churn 20] [--scan every] [--json] [--check]

With --check (the ctest run) it exits 1 unless: every subscriber received every layer event of every job, every
state probe was answered, no subscription is left once the clients are gone and SIGTERM ends the daemon with exit
status 0. The memory and time numbers (RSS growth over idle and from job 2 on, job and probe times) are the
benchmark's output, printed (and in the JSON), not checked: they follow the machine's load and the allocator.
Standard library only.
"""
import argparse
import json
import os
import random
import re
import selectors
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request

API_KEY = "soak-service-key"
HERE = os.path.dirname(os.path.abspath(__file__))


def rss_kb(pid):
    values = {}
    with open(f"/proc/{pid}/status") as status:
        for line in status:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM", "RssAnon", "Threads"):
                values[key] = int(value.split()[0])
    return values


def request(method, url, body=None, timeout=10):
    data = None if body is None else json.dumps(body).encode()
    headers = {"X-Api-Key": API_KEY}
    if data is not None:
        headers["Content-Type"] = "application/json"
    with urllib.request.urlopen(urllib.request.Request(url, data=data, method=method, headers=headers),
                                timeout=timeout) as response:
        text = response.read()
    return json.loads(text) if text else None


class Stream:
    """One event-stream client on a non-blocking socket; counts the events by type."""

    def __init__(self, port, receive_buffer=None):
        self.socket = socket.socket()
        if receive_buffer:
            self.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer)
        self.socket.connect(("127.0.0.1", port))
        self.socket.sendall(b"GET /api/layerscan/events HTTP/1.1\r\nHost: 127.0.0.1\r\nAccept: text/event-stream\r\n\r\n")
        self.socket.setblocking(False)
        self.buffer = b""
        self.headers_done = False
        self.status = None
        self.events = {}
        self.layers = {}  # job -> set of layer indices received
        self.bytes = 0
        self.ended = False

    def read(self):
        try:
            chunk = self.socket.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except ConnectionError:
            chunk = b""
        if not chunk:
            self.ended = True
            return
        self.bytes += len(chunk)
        self.buffer += chunk
        if not self.headers_done:
            end = self.buffer.find(b"\r\n\r\n")
            if end < 0:
                return
            self.status = int(self.buffer.split(b" ", 2)[1])
            self.buffer = self.buffer[end + 4:]
            self.headers_done = True
        # Chunked framing is left in the buffer; events are found by their "event:" and "data:" lines.
        while True:
            end = self.buffer.find(b"\n\n")
            if end < 0:
                break
            block, self.buffer = self.buffer[:end], self.buffer[end + 2:]
            kind = data = None
            for line in block.split(b"\n"):
                if line.startswith(b"event: "):
                    kind = line[7:].decode()
                elif line.startswith(b"data: "):
                    data = line[6:]
            if kind:
                self.events[kind] = self.events.get(kind, 0) + 1
                if kind == "layer":
                    layer = json.loads(data)
                    self.layers.setdefault(layer["job"], set()).add(layer["index"])

    def drop(self, reset):
        if reset:  # abortive close: the server sees a reset, not an orderly end
            self.socket.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        self.socket.close()


class Probe(threading.Thread):
    """Asks for the state every 0.25 s; records the slowest answer and any failure."""

    def __init__(self, base):
        super().__init__(daemon=True)
        self.base = base
        self.stop = threading.Event()
        self.answered = 0
        self.failed = []
        self.slowest_s = 0.0

    def run(self):
        while not self.stop.wait(0.25):
            started = time.monotonic()
            try:
                request("GET", self.base + "/api/layerscan/state", timeout=10)
                self.answered += 1
                self.slowest_s = max(self.slowest_s, time.monotonic() - started)
            except (OSError, urllib.error.URLError) as error:
                self.failed.append(str(error))


def start_server(args, work):
    data = os.path.join(work, "data")
    os.makedirs(os.path.join(data, "uploads"))
    for name in ("demo_step.gcode", "demo_step.stl"):
        shutil.copy(os.path.join(args.source, "daemon", "demo", name), os.path.join(data, "uploads", name))
    log_path = os.path.join(work, "serve.log")
    with open(log_path, "w") as log:
        server = subprocess.Popen([args.layerscan, "serve", "--virtual", "--http-port", "0", "--data", data,
                                   "--api-key", API_KEY, "--speedup", str(args.speedup), "--scan", args.scan,
                                   "--max-subscribers", str(args.subscribers + args.churn + 20),
                                   "--heartbeat-s", str(args.heartbeat_s)],
                                  stdout=log, stderr=log)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        match = re.search(r"layerscan serve: http://127\.0\.0\.1:(\d+)/", open(log_path).read())
        if match:
            return server, int(match.group(1)), log_path
        if server.poll() is not None:
            break
        time.sleep(0.05)
    raise RuntimeError("layerscan serve did not start:\n" + open(log_path).read())


def soak(args, server, port):
    base = f"http://127.0.0.1:{port}"
    selector = selectors.DefaultSelector()
    results = {"subscribers": args.subscribers, "churn_clients": args.churn, "jobs": []}
    time.sleep(0.5)
    idle = rss_kb(server.pid)
    results["rss_idle_kb"] = idle["VmRSS"]
    results["rss_anonymous_idle_kb"] = idle["RssAnon"]

    subscribers = [Stream(port) for _ in range(args.subscribers)]
    slow = Stream(port, receive_buffer=4096)  # connects, then never reads
    for stream in subscribers:
        selector.register(stream.socket, selectors.EVENT_READ, stream)
    churners = []
    drops = resets = 0
    probe = Probe(base)
    probe.start()
    rng = random.Random(1)

    def pump(seconds):
        nonlocal drops, resets
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            for key, _ in selector.select(timeout=0.05):
                key.data.read()
                if key.data.ended:
                    selector.unregister(key.fileobj)
            # Churn: keep args.churn clients around, each dropped after a random short while.
            while len(churners) < args.churn:
                stream = Stream(port)
                churners.append((stream, time.monotonic() + rng.uniform(0.05, 1.5)))
            for entry in list(churners):
                stream, until = entry
                try:
                    stream.read()
                except OSError:
                    pass
                if time.monotonic() >= until or stream.ended:
                    reset = rng.random() < 0.5
                    stream.drop(reset)
                    churners.remove(entry)
                    drops += 1
                    resets += reset

    pump(1.0)
    results["rss_connected_kb"] = rss_kb(server.pid)["VmRSS"]
    for number in range(args.jobs):
        job = request("POST", base + "/api/layerscan/jobs", {"file": "demo_step.gcode", "scan": args.scan})
        started = time.monotonic()
        peak = 0
        while True:
            pump(0.5)
            peak = max(peak, rss_kb(server.pid)["VmRSS"])
            state = request("GET", base + "/api/layerscan/state")
            if not state["job"]["running"]:
                break
            if time.monotonic() - started > args.job_timeout:
                raise RuntimeError(f"job {number + 1} did not finish in {args.job_timeout} s")
        pump(0.5)  # the last events
        after = rss_kb(server.pid)
        received = [len(stream.layers.get(job["id"], ())) for stream in subscribers]
        results["jobs"].append({
            "job": job["id"], "state": state["job"]["state"], "seconds": round(time.monotonic() - started, 1),
            "layers_scanned": state["job"]["layers_scanned"], "rss_peak_kb": peak, "rss_after_kb": after["VmRSS"],
            "threads": after["Threads"],
            "subscribers_with_every_layer": sum(count == state["job"]["layers_scanned"] for count in received),
            "fewest_layers_received": min(received) if received else 0,
        })
        print(f"job {number + 1}: {state['job']['state']} in {results['jobs'][-1]['seconds']} s, "
              f"{state['job']['layers_scanned']} layers; every layer reached "
              f"{results['jobs'][-1]['subscribers_with_every_layer']}/{args.subscribers} subscribers; "
              f"RSS peak {peak / 1024:.1f} MB, after {after['VmRSS'] / 1024:.1f} MB", flush=True)

    probe.stop.set()
    probe.join()
    slow.read()  # what the never-reading client got in the end (its first bytes)
    results["slow_client"] = {"bytes_read": slow.bytes, "stream_ended_by_server": slow.ended}
    results["churn_drops"] = drops
    results["churn_resets"] = resets
    results["probes_answered"] = probe.answered
    results["probes_failed"] = len(probe.failed)
    results["slowest_probe_s"] = round(probe.slowest_s, 3)
    results["events_per_subscriber"] = subscribers[0].events if subscribers else {}
    for stream in subscribers + [slow]:
        stream.drop(False)
    for stream, _ in churners:
        stream.drop(False)
    # The server notices a closed stream at its next write: an event or the heartbeat (--heartbeat-s).
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        state = request("GET", base + "/api/layerscan/state")
        if state["subscribers"] == 0:
            break
        time.sleep(1)
    results["subscribers_left"] = state["subscribers"]
    results["seconds_until_subscriptions_gone"] = round(time.monotonic() - (deadline - 30), 1)
    final = rss_kb(server.pid)
    results["rss_final_kb"] = final["VmRSS"]
    results["rss_anonymous_final_kb"] = final["RssAnon"]
    results["rss_high_water_kb"] = final["VmHWM"]
    return results


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layerscan", required=True)
    parser.add_argument("--source", default=os.path.join(HERE, ".."))
    parser.add_argument("--subscribers", type=int, default=100)
    parser.add_argument("--churn", type=int, default=20, help="clients that keep connecting and dropping")
    parser.add_argument("--jobs", type=int, default=3)
    parser.add_argument("--scan", default="every")
    parser.add_argument("--speedup", type=float, default=4000)
    parser.add_argument("--heartbeat-s", type=float, default=1.0, help="the daemon's idle-stream heartbeat")
    parser.add_argument("--job-timeout", type=float, default=240)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--check", action="store_true")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="layerscan-soak-") as work:
        server, port, log_path = start_server(args, work)
        try:
            results = soak(args, server, port)
        finally:
            stopping = time.monotonic()
            server.send_signal(signal.SIGTERM)
            try:
                server.wait(timeout=30)
            except subprocess.TimeoutExpired:
                server.kill()
        results["exit_status_on_sigterm"] = server.returncode
        results["seconds_to_stop_on_sigterm"] = round(time.monotonic() - stopping, 1)
        log_tail = open(log_path).readlines()[-5:]

    jobs = results["jobs"]
    results["rss_growth_kb"] = jobs[-1]["rss_after_kb"] - results["rss_idle_kb"] if jobs else 0
    if len(jobs) >= 2:
        results["rss_growth_from_job_2_kb"] = jobs[-1]["rss_after_kb"] - jobs[1]["rss_after_kb"]
    mb = lambda kb: round(kb / 1024, 1)
    print(f"RSS: idle {mb(results['rss_idle_kb'])} MB, with {args.subscribers} subscribers + slow + "
          f"{args.churn} churning {mb(results['rss_connected_kb'])} MB, after the jobs "
          f"{[mb(job['rss_after_kb']) for job in results['jobs']]} MB, final {mb(results['rss_final_kb'])} MB, "
          f"high water {mb(results['rss_high_water_kb'])} MB; growth over idle {mb(results['rss_growth_kb'])} MB"
          + (f", from job 2 on {mb(results['rss_growth_from_job_2_kb'])} MB" if "rss_growth_from_job_2_kb" in results
             else ""))
    print(f"churn: {results['churn_drops']} mid-stream disconnects ({results['churn_resets']} with a reset); "
          f"slow client read {results['slow_client']['bytes_read']} bytes, ended by the server: "
          f"{results['slow_client']['stream_ended_by_server']}")
    print(f"state probes: {results['probes_answered']} answered, {results['probes_failed']} failed, slowest "
          f"{results['slowest_probe_s']} s; subscriptions left after the clients closed: {results['subscribers_left']} "
          f"(after {results['seconds_until_subscriptions_gone']} s); anonymous RSS idle "
          f"{mb(results['rss_anonymous_idle_kb'])} MB, final {mb(results['rss_anonymous_final_kb'])} MB; "
          f"SIGTERM to exit {results['seconds_to_stop_on_sigterm']} s")
    if args.json:
        print(json.dumps(results, indent=1))

    if not args.check:
        return 0
    problems = []
    for job in results["jobs"]:
        if job["state"] != "finished":
            problems.append(f"{job['job']} ended {job['state']}")
        if job["subscribers_with_every_layer"] != args.subscribers:
            problems.append(f"{job['job']}: only {job['subscribers_with_every_layer']} subscribers got every layer")
    if results["probes_failed"] or results["probes_answered"] == 0:
        problems.append(f"state probes failed: {results['probes_failed']}")
    if results["subscribers_left"] != 0:
        problems.append(f"{results['subscribers_left']} subscriptions left after every client closed")
    if results["exit_status_on_sigterm"] != 0:
        problems.append(f"exit status {results['exit_status_on_sigterm']} on SIGTERM")
    for problem in problems:
        print("FAIL: " + problem)
    if problems:
        print("".join(log_tail), end="")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
