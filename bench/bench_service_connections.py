#!/usr/bin/python3
"""Can `layerscan serve` be starved of connections? (issue 15): while a virtual print runs, an attacker holds
slowloris connections (headers trickled a byte at a time), event streams that are never read, and pollers that
ask for the state without pause; a user asks for `/api/version` and finally cancels the job. Prints the user's
latencies (median, worst) and whether every answer came, as a table or JSON.

    /usr/bin/python3 bench/bench_service_connections.py --layerscan build/daemon/layerscan
        [--slow 300] [--streams 200] [--pollers 200] [--seconds 20] [--json]

The attackers connect from 127.0.0.2 .. 127.0.0.9 (loopback, spread over addresses as different machines
would be), the user from 127.0.0.1. Every loop is bounded in time; everything is closed at the end. Standard
library only.
"""
import argparse
import http.client
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time

HERE = os.path.dirname(os.path.abspath(__file__))
API_KEY = "bench-connections-key"


def attacker_address(index):
    return "127.0.0.{}".format(2 + index % 8)


def connect_from(address, port, timeout_s=5.0):
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    sock.bind((address, 0))
    sock.connect(("127.0.0.1", port))
    return sock


def timed_request(port, method, path, body=None, timeout_s=10.0):
    """(seconds, status) of one request from 127.0.0.1 on a new connection; status None when it failed."""
    started = time.monotonic()
    try:
        connection = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout_s, source_address=("127.0.0.1", 0))
        headers = {"X-Api-Key": API_KEY}
        payload = None
        if body is not None:
            payload = json.dumps(body).encode()
            headers["Content-Type"] = "application/json"
        connection.request(method, path, payload, headers)
        status = connection.getresponse().status
        connection.close()
    except (OSError, http.client.HTTPException):
        status = None
    return time.monotonic() - started, status


class Attack(object):
    def __init__(self, port, slow, streams, pollers):
        self.port, self.slow, self.streams, self.pollers = port, slow, streams, pollers
        self.stop = threading.Event()
        self.sockets = []
        self.opened = {"slow": 0, "streams": 0}
        self.polls = [0, 0]  # answered, failed
        self.threads = []

    def start(self):
        for index in range(self.slow):
            try:
                sock = connect_from(attacker_address(index), self.port)
                sock.sendall(b"GET /api/version HTTP/1.1\r\nHost: 127.0.0.1\r\n")
                self.sockets.append(sock)
                self.opened["slow"] += 1
            except OSError:
                pass
        for index in range(self.streams):
            try:
                sock = connect_from(attacker_address(index + 3), self.port)
                sock.sendall("GET /api/layerscan/events HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Api-Key: {}\r\n\r\n".format(
                    API_KEY).encode())
                self.sockets.append(sock)  # never read: its buffers fill up
                self.opened["streams"] += 1
            except OSError:
                pass
        trickle = threading.Thread(target=self._trickle, daemon=True)
        trickle.start()
        self.threads.append(trickle)
        for index in range(self.pollers):
            thread = threading.Thread(target=self._poll, args=(attacker_address(index + 5),), daemon=True)
            thread.start()
            self.threads.append(thread)

    def _trickle(self):
        """A header byte every second on each slow connection: never a complete request."""
        slow = self.sockets[:self.opened["slow"]]
        while not self.stop.wait(1.0):
            for sock in slow:
                try:
                    sock.send(b"X")
                except OSError:
                    pass

    def _poll(self, address):
        while not self.stop.is_set():
            try:
                connection = http.client.HTTPConnection("127.0.0.1", self.port, timeout=5,
                                                        source_address=(address, 0))
                connection.request("GET", "/api/printer", headers={"X-Api-Key": API_KEY})
                connection.getresponse().read()
                connection.close()
                self.polls[0] += 1
            except (OSError, http.client.HTTPException):
                self.polls[1] += 1
                self.stop.wait(0.05)

    def close(self):
        self.stop.set()
        for thread in self.threads:
            thread.join(10)
        for sock in self.sockets:
            try:
                sock.close()
            except OSError:
                pass


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layerscan", required=True)
    parser.add_argument("--source", default=os.path.dirname(HERE))
    parser.add_argument("--slow", type=int, default=300)
    parser.add_argument("--streams", type=int, default=200)
    parser.add_argument("--pollers", type=int, default=200)
    parser.add_argument("--seconds", type=float, default=20.0, help="how long the user probes under attack")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    folder = tempfile.mkdtemp(prefix="layerscan-bench-connections-")
    log = open(os.path.join(folder, "serve.log"), "w")
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    daemon = subprocess.Popen([args.layerscan, "serve", "--virtual", "--config",
                               os.path.join(args.source, "configs", "ender3-virtual.json"), "--http-port", str(port),
                               "--api-key", API_KEY, "--data", os.path.join(folder, "data")],
                              stdout=subprocess.DEVNULL, stderr=log, start_new_session=True)
    result = {"slow": args.slow, "streams": args.streams, "pollers": args.pollers}
    attack = None
    try:
        deadline = time.monotonic() + 30
        while timed_request(port, "GET", "/api/version", timeout_s=1)[1] != 200:
            if time.monotonic() > deadline or daemon.poll() is not None:
                raise RuntimeError("layerscan serve did not start (see {})".format(log.name))
            time.sleep(0.2)
        # A print that runs for the whole measurement (speed-up 1: the virtual printer heats and prints slowly).
        gcode = os.path.join(args.source, "daemon", "demo", "demo_step.gcode")
        with open(gcode, "rb") as source:
            content = source.read()
        boundary = "benchboundary"
        body = (b"--" + boundary.encode() + b"\r\nContent-Disposition: form-data; name=\"file\"; filename=\"demo.gcode\"\r\n"
                b"Content-Type: application/octet-stream\r\n\r\n" + content + b"\r\n--" + boundary.encode()
                + b"\r\nContent-Disposition: form-data; name=\"print\"\r\n\r\ntrue\r\n--" + boundary.encode() + b"--\r\n")
        connection = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        connection.request("POST", "/api/files/local", body, {
            "X-Api-Key": API_KEY, "Content-Type": "multipart/form-data; boundary=" + boundary})
        result["upload_status"] = connection.getresponse().status
        connection.close()

        baseline = [timed_request(port, "GET", "/api/version")[0] for _ in range(10)]
        attack = Attack(port, args.slow, args.streams, args.pollers)
        attack.start()
        result["opened"] = dict(attack.opened)
        latencies, failures = [], 0
        end = time.monotonic() + args.seconds
        while time.monotonic() < end:
            seconds, status = timed_request(port, "GET", "/api/version", timeout_s=10)
            if status == 200:
                latencies.append(seconds)
            else:
                failures += 1
            time.sleep(0.2)
        cancel_s, cancel_status = timed_request(port, "POST", "/api/job", {"command": "cancel"}, timeout_s=10)
        result.update({
            "baseline_version_median_s": statistics.median(baseline),
            "version_requests": len(latencies) + failures,
            "version_failures": failures,
            "version_median_s": statistics.median(latencies) if latencies else None,
            "version_worst_s": max(latencies) if latencies else None,
            "cancel_s": cancel_s,
            "cancel_status": cancel_status,
            "polls_answered": attack.polls[0],
            "polls_failed": attack.polls[1],
        })
        with open("/proc/{}/status".format(daemon.pid)) as status:
            for line in status:
                if line.startswith(("Threads:", "VmRSS:")):
                    key, value = line.split(":", 1)
                    result["daemon_" + key.lower()] = value.strip()
    finally:
        if attack is not None:
            attack.close()
        daemon.send_signal(signal.SIGTERM)
        try:
            daemon.wait(timeout=30)
        except subprocess.TimeoutExpired:
            daemon.kill()
        log.close()
        shutil.rmtree(folder, ignore_errors=True)
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        for key, value in result.items():
            print("{:28} {}".format(key, "{:.3f}".format(value) if isinstance(value, float) else value))
    return 0


if __name__ == "__main__":
    sys.exit(main())
