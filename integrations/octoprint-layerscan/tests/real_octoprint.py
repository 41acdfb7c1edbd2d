#!/usr/bin/python3
"""The plugin inside a real OctoPrint: prints through OctoPrint onto `layerscan virtual-printer` with
`layerscan serve` as the daemon, and checks on the printer's side that every scan ran where it was planned.

    real_octoprint.py --octoprint TREE [--pylib DIR] --layerscan build/daemon/layerscan [--source CHECKOUT]
                      [--gcode FILE[:STL]]... [--scan every,5] [--kill-mid-scan] [--keep DIR]

TREE is an OctoPrint source tree (its `src/` holds the `octoprint` package), run with this machine's python3
and Debian's python3 packages; DIR holds the few pure-Python modules Debian lacks. Nothing of OctoPrint is part of
this repository: fetch it, export a tag, point --octoprint at it (see real_octoprint.sh). Without a tree the run is
skipped (exit 77).

Per print (each file, each schedule): OctoPrint is started in a fresh basedir with the plugin as a single-folder
plugin, connects to the virtual printer's pty, takes the part's STL upload (the plugin's extension_tree hook) and
the G-code with print=true. Then:
- every block the daemon planned (its job folder's scan_blocks.json) ran before its planned command: the virtual
  printer's executed log is the file with each block inserted (OctoPrint's M105/M113 aside, its M400 at the end);
- every step was captured once, after its M114 and before the block's next command, with the head at rest at the
  planned position (the virtual printer's capture log); the bed reference was taken;
- the daemon's report has every planned layer scanned and no defect; octoprint.log has no error and the plugin
  no warning; the daemon's log no error.
By default the demo part is also printed with its origin moved by `G92 X.. Y..` at layer 7 (the host's positions
are logical from there on; the capture log's are the bed's). With --kill-mid-scan the daemon is killed (SIGKILL) in the middle of a block: the print must finish, whole and in
order, with the interrupted block's finish sent after its last step.
"""
import argparse
import http.client
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
import uuid

HERE = os.path.dirname(os.path.abspath(__file__))
SOURCE = os.path.normpath(os.path.join(HERE, "..", "..", ".."))
sys.path.insert(0, os.path.join(SOURCE, "tests", "printer"))

import scan_placement  # noqa: E402
from executed_log import read_jsonl  # noqa: E402

SKIP = 77
OCTOPRINT_KEY = "layerscanrealoctoprinttest0000000"
DAEMON_KEY = "0123456789abcdef0123456789abcdef"


def free_port():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def wait_for(predicate, timeout_s, poll_s=0.1):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    return predicate()


def request(method, url, key, body=None, content_type="application/json", timeout_s=30):
    data = body
    if isinstance(body, (dict, list)):
        data = json.dumps(body).encode("utf-8")
    req = urllib.request.Request(url, data=data, method=method)
    req.add_header("X-Api-Key", key)
    if data is not None:
        req.add_header("Content-Type", content_type)
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as answer:
            payload = answer.read()
            return answer.status, json.loads(payload.decode("utf-8")) if payload.strip() else {}
    except urllib.error.HTTPError as error:
        payload = error.read()
        try:
            return error.code, json.loads(payload.decode("utf-8"))
        except ValueError:
            return error.code, {"error": payload.decode("utf-8", "replace")}
    except (urllib.error.URLError, OSError, http.client.HTTPException) as error:  # not up yet, reset, timed out
        return None, {"error": str(error)}


def upload(base_url, key, path, select=False, print_now=False):
    """POST /api/files/local as slicers do it (multipart; OctoPrint's upload API)."""
    boundary = "layerscan-" + uuid.uuid4().hex
    with open(path, "rb") as source:
        content = source.read()
    parts = [b"--" + boundary.encode() + b"\r\n" + b'Content-Disposition: form-data; name="file"; filename="'
             + os.path.basename(path).encode() + b'"\r\nContent-Type: application/octet-stream\r\n\r\n' + content
             + b"\r\n"]
    for name, value in (("select", select), ("print", print_now)):
        parts.append(b"--" + boundary.encode() + b"\r\nContent-Disposition: form-data; name=\"" + name.encode()
                     + b"\"\r\n\r\n" + (b"true" if value else b"false") + b"\r\n")
    body = b"".join(parts) + b"--" + boundary.encode() + b"--\r\n"
    return request("POST", base_url + "/api/files/local", key, body,
                   content_type="multipart/form-data; boundary=" + boundary, timeout_s=60)


class Run(object):
    """One print through a fresh OctoPrint, a fresh daemon and a fresh virtual printer."""

    def __init__(self, args, gcode, model, scan, kill_mid_scan):
        self.args, self.gcode, self.model, self.scan, self.kill_mid_scan = args, gcode, model, scan, kill_mid_scan
        self.folder = tempfile.mkdtemp(prefix="layerscan-real-octoprint-", dir=args.keep)
        self.processes = []
        self.problems = []
        self.name = "{} scan={}{}".format(os.path.basename(gcode), scan, " kill-mid-scan" if kill_mid_scan else "")

    def spawn(self, name, command, env=None, stdout=subprocess.DEVNULL):
        log_path = os.path.join(self.folder, name + ".log")
        log = open(log_path, "w")
        process = subprocess.Popen(command, stdout=stdout, stderr=log, env=env, text=True,
                                   start_new_session=True)
        self.processes.append((name, process, log_path))
        return process, log_path

    def stop_all(self):
        for _, process, _ in reversed(self.processes):
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGTERM)
                try:
                    process.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    os.killpg(process.pid, signal.SIGKILL)
                    process.wait()

    def check(self, condition, message):
        if not condition:
            self.problems.append(message)
        return condition

    # -- the pieces ---------------------------------------------------------------------------------------------

    def start_printer(self):
        self.pty = os.path.join(self.folder, "printer")
        self.executed_log = os.path.join(self.folder, "executed.jsonl")
        self.capture_log = os.path.join(self.folder, "captures.jsonl")
        printer, _ = self.spawn("virtual-printer", [
            self.args.layerscan, "virtual-printer", "--pty", self.pty, "--config", self.args.config,
            "--snapshot-port", "0", "--executed-log", self.executed_log, "--capture-log", self.capture_log,
            "--speedup", str(self.args.speedup)], stdout=subprocess.PIPE)
        announced = [printer.stdout.readline().strip() for _ in range(2)]
        if announced[0] != self.pty or not announced[1].startswith("http://127.0.0.1:"):
            raise RuntimeError("virtual-printer announced {!r}".format(announced))
        self.camera_url = announced[1]

    def start_daemon(self):
        self.daemon_port = free_port()
        self.daemon_url = "http://127.0.0.1:{}".format(self.daemon_port)
        self.daemon, self.daemon_log = self.spawn("serve", [
            self.args.layerscan, "serve", "--camera", self.camera_url, "--config", self.args.config,
            "--http-port", str(self.daemon_port), "--api-key", DAEMON_KEY, "--data", os.path.join(self.folder, "data")])
        if not wait_for(lambda: request("GET", self.daemon_url + "/api/version", DAEMON_KEY)[0] == 200
                        if self.daemon.poll() is None else None, 30):
            raise RuntimeError("layerscan serve did not answer")

    def start_octoprint(self):
        self.basedir = os.path.join(self.folder, "octoprint")
        os.makedirs(self.basedir)
        # Installed as a user installs it: `pip install --no-deps` of the plugin (a copy: pip builds in the tree).
        plugin_copy = os.path.join(self.folder, "plugin-source")
        shutil.copytree(os.path.join(SOURCE, "integrations", "octoprint-layerscan"), plugin_copy,
                        ignore=shutil.ignore_patterns("tests", "__pycache__", "build", "*.egg-info"))
        site = os.path.join(self.folder, "site-packages")
        installed = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-index",
                                    "--no-build-isolation", "--target", site, plugin_copy],
                                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        if installed.returncode != 0:
            raise RuntimeError("pip install of the plugin failed:\n" + installed.stdout)
        self.octoprint_port = free_port()
        self.octoprint_url = "http://127.0.0.1:{}".format(self.octoprint_port)
        with open(os.path.join(self.args.config_template)) as template:
            config = template.read()
        config = config.replace("@API_KEY@", OCTOPRINT_KEY).replace("@PRINTER_PORT@", self.pty)
        config = config.replace("@DAEMON_URL@", self.daemon_url).replace("@DAEMON_KEY@", DAEMON_KEY)
        config = config.replace("@SCAN@", self.scan)
        with open(os.path.join(self.basedir, "config.yaml"), "w") as out:
            out.write(config)
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (os.path.join(self.args.octoprint, "src"), self.args.pylib, site)
                                            if p)
        env["PYTHONDONTWRITEBYTECODE"] = "1"
        self.octoprint, _ = self.spawn("octoprint", [
            sys.executable, "-m", "octoprint", "serve", "--basedir", self.basedir, "--host", "127.0.0.1",
            "--port", str(self.octoprint_port)] + (["--iknowwhatimdoing"] if os.geteuid() == 0 else []), env=env)
        if not wait_for(lambda: request("GET", self.octoprint_url + "/api/version", OCTOPRINT_KEY)[0] == 200
                        if self.octoprint.poll() is None else None, self.args.startup_timeout, 0.5):
            raise RuntimeError("OctoPrint did not answer /api/version within {} s".format(self.args.startup_timeout))
        status, version = request("GET", self.octoprint_url + "/api/version", OCTOPRINT_KEY)
        self.octoprint_version = version.get("server")

    def octoprint_log(self):
        path = os.path.join(self.basedir, "logs", "octoprint.log")
        return open(path, errors="replace").read() if os.path.exists(path) else ""

    # -- the print ----------------------------------------------------------------------------------------------

    def run(self):
        started = time.monotonic()
        self.start_printer()
        self.start_daemon()
        self.start_octoprint()
        base, key = self.octoprint_url, OCTOPRINT_KEY
        status, _ = request("POST", base + "/api/connection", key, {"command": "connect", "port": self.pty,
                                                                    "baudrate": 115200, "autoconnect": False})
        self.check(status == 204, "connect answered {}".format(status))

        def operational():
            state = request("GET", base + "/api/connection", key)[1].get("current", {}).get("state")
            return state == "Operational"

        if not self.check(wait_for(operational, 60, 0.2), "OctoPrint never got Operational on the pty"):
            return
        if self.model:
            # Next to its G-code under the same name, where the plugin looks for it (part.gcode -> part.stl).
            model = os.path.join(self.folder, os.path.splitext(os.path.basename(self.gcode))[0] + ".stl")
            shutil.copyfile(self.model, model)
            status, answer = upload(base, key, model)
            self.check(status == 201, "the STL upload answered {} {}".format(status, answer))
        status, answer = upload(base, key, self.gcode, select=True, print_now=True)
        if not self.check(status == 201, "the G-code upload answered {} {}".format(status, answer)):
            return
        print_started = time.monotonic()
        killed = False

        def printing_done():
            nonlocal killed
            if self.kill_mid_scan and not killed:
                frames = len(read_jsonl(self.capture_log))
                if frames >= self.args.kill_after_frames:
                    os.killpg(self.daemon.pid, signal.SIGKILL)
                    killed = True
                    self.killed_after_frames = frames
            job = request("GET", base + "/api/job", key)[1]
            return job.get("state") == "Operational" and "Print job done" in self.octoprint_log()

        if not self.check(wait_for(printing_done, self.args.print_timeout, 0.2),
                          "the print did not finish within {} s".format(self.args.print_timeout)):
            return
        self.print_s = time.monotonic() - print_started
        if self.kill_mid_scan:
            self.check(killed, "the print ended before {} frames; nothing was killed".format(self.args.kill_after_frames))
        wait_for(lambda: self.executed_quiet(), 15, 0.2)
        self.verify(killed)
        self.total_s = time.monotonic() - started

    def executed_quiet(self, quiet_s=1.0):
        count = len(read_jsonl(self.executed_log))
        previous = getattr(self, "_quiet", (None, 0.0))
        if previous[0] != count:
            self._quiet = (count, time.monotonic())
            return False
        return time.monotonic() - previous[1] > quiet_s

    def job_folder(self):
        jobs = os.path.join(self.folder, "data", "jobs")
        folders = sorted(os.listdir(jobs)) if os.path.isdir(jobs) else []
        return os.path.join(jobs, folders[-1]) if folders else None

    def verify(self, killed):
        folder = self.job_folder()
        if not self.check(folder is not None, "the daemon has no job folder"):
            return
        with open(os.path.join(folder, "scan_blocks.json")) as source:
            blocks = {block["layer"]: block for block in json.load(source)["blocks"]}
        self.blocks = blocks
        executed = read_jsonl(self.executed_log)
        captures = read_jsonl(self.capture_log)
        self.steps_planned = sum(len(block["steps"]) for block in blocks.values())
        self.frames = len(captures)
        log = self.octoprint_log()
        errors = [line for line in log.splitlines() if " - ERROR - " in line or "Traceback" in line]
        self.check(errors == [], "octoprint.log has errors: {}".format(errors[:5]))
        self.check(re.search(r"Layerscan \(0\.1\.0\)|layerscan: ", log) is not None,
                   "octoprint.log never mentions the plugin")
        if killed:
            self.verify_killed(blocks, executed)
            return
        warnings = [line for line in log.splitlines() if "layerscan: " in line and " - WARNING - " in line]
        self.check(warnings == [], "the plugin warned: {}".format(warnings[:5]))
        difference = scan_placement.check_stream(executed, self.gcode, blocks, trailing=["M400"])
        self.check(difference is None, "executed stream: {}".format(difference))
        placement = scan_placement.check_captures(executed, captures, blocks)
        self.check(placement == [], "captures: {}".format(placement[:5]))
        self.check(-1 in blocks, "no bed reference was planned")
        self.check(os.path.getsize(os.path.join(folder, "reference.json")) > 0 if os.path.exists(
            os.path.join(folder, "reference.json")) else False, "no reference.json: the bed reference was not taken")
        report = json.load(open(os.path.join(folder, "report.json")))
        self.report = report
        self.check(report.get("state") == "finished", "the daemon's job is {}: {}".format(report.get("state"),
                                                                                         report.get("message")))
        by_index = {layer["index"]: layer for layer in report.get("layers", [])}
        unscanned = [layer for layer in blocks if layer >= 0 and not by_index.get(layer, {}).get("scanned")]
        self.check(unscanned == [], "planned layers not scanned: {}".format(unscanned))
        self.check(report.get("defect_count") == 0, "defects on a clean print: {}".format(
            report.get("defects_by_type")))
        if self.model:
            used = os.path.basename((report.get("model") or {}).get("file", ""))
            want = os.path.splitext(os.path.basename(self.gcode))[0] + ".stl"
            self.check(used == want, "the STL uploaded into OctoPrint ({}) was not the model (the daemon used {!r})"
                       .format(want, used or None))
        daemon_errors = [line for line in open(self.daemon_log, errors="replace")
                         if "[error]" in line or "[critical]" in line]
        self.check(daemon_errors == [], "the daemon logged errors: {}".format(daemon_errors[:5]))

    def verify_killed(self, blocks, executed):
        """The print finished whole and in order: the file's commands all ran once, in order, around the blocks
        that ran; the interrupted block has its finish after its last step; no block after it."""
        commands = scan_placement.without_host_commands(
            [entry["command"] for entry in executed if entry.get("line") is not None])
        ordered = sorted(blocks.values(), key=lambda block: (int(block["before_line"]), int(block["layer"])))
        # Candidates: the first `whole` blocks ran, and the next one ran `steps` steps and its finish (0: the
        # daemon was gone before it handed the block out).
        for whole in range(len(ordered) + 1):
            interrupted = ordered[whole] if whole < len(ordered) else None
            for steps in range(0, len(interrupted["steps"]) + 1 if interrupted else 1):
                ran = {block["layer"]: block for block in ordered[:whole]}
                partial = {}
                if interrupted is not None and steps > 0:
                    ran[interrupted["layer"]] = interrupted
                    partial[interrupted["layer"]] = steps
                want = scan_placement.without_host_commands(
                    scan_placement.expected_stream(self.gcode, ran, partial) + ["M400"])
                if commands == want:
                    self.killed_in = ("reference" if interrupted and interrupted["layer"] < 0 else
                                      "layer {}".format(interrupted["layer"]) if interrupted else "no block", steps)
                    return
        file_only = [c for c in commands if c in set(cmd for _, cmd in scan_placement.file_commands(self.gcode))]
        self.problems.append("after the kill the executed stream is not the file with the blocks up to the "
                             "interrupted one ({} commands executed; the file's commands alone: {})".format(
                                 len(commands), scan_placement.first_difference(
                                     file_only, [cmd for _, cmd in scan_placement.file_commands(self.gcode)])))

    def summary(self):
        if self.kill_mid_scan:
            return "{}: OctoPrint {}, daemon killed after {} frames, interrupted in {}; print finished in {:.1f} s".format(
                self.name, getattr(self, "octoprint_version", "?"), getattr(self, "killed_after_frames", "?"),
                getattr(self, "killed_in", "?"), getattr(self, "print_s", float("nan")))
        blocks = getattr(self, "blocks", {})
        return ("{}: OctoPrint {}, {} blocks (reference{}), {} of {} steps captured at their planned position, "
                "{} defects, print {:.1f} s").format(
            self.name, getattr(self, "octoprint_version", "?"), len(blocks),
            "" if -1 in blocks else " MISSING", getattr(self, "frames", 0), getattr(self, "steps_planned", 0),
            getattr(self, "report", {}).get("defect_count", "?"), getattr(self, "print_s", float("nan")))


def origin_moved(source, target, layer=7, by=(10.0, 5.0)):
    """`source` with its coordinate origin moved mid-print: at the start of layer `layer` (its LAYER_CHANGE
    comment) a `G92 X.. Y..` makes logical = machine - by, and every later move is written in the new coordinates,
    so the part is printed exactly where it was. The daemon must plan its blocks in those coordinates."""
    lines, out, changes, last = open(source).read().split("\n"), [], 0, {"X": 0.0, "Y": 0.0}

    def shifted(line, axis, offset):
        match = re.search(r" " + axis + r"(-?[\d.]+)", line)
        if not match:
            return line
        last[axis] = float(match.group(1))
        return line[:match.start(1)] + "{:.3f}".format(last[axis] - offset) + line[match.end(1):]

    for line in lines:
        if line == ";LAYER_CHANGE":
            changes += 1
            if changes == layer + 1:
                out += [line, "G92 X{:.3f} Y{:.3f} ; the origin moves: logical = machine - ({}, {})".format(
                    last["X"] - by[0], last["Y"] - by[1], by[0], by[1])]
                continue
        if line.startswith(("G0 ", "G1 ")):
            moved = changes > layer
            line = shifted(shifted(line, "X", by[0] if moved else 0.0), "Y", by[1] if moved else 0.0)
        out.append(line)
    with open(target, "w") as moved_file:
        moved_file.write("\n".join(out))
    return target


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--octoprint", help="an OctoPrint source tree (with src/octoprint)")
    parser.add_argument("--pylib", default="", help="extra pure-Python modules for OctoPrint (PYTHONPATH)")
    parser.add_argument("--layerscan", required=True, help="the layerscan executable")
    parser.add_argument("--config", default=os.path.join(SOURCE, "configs", "ender3-virtual.json"))
    parser.add_argument("--config-template", default=os.path.join(HERE, "real_octoprint_config.yaml"))
    parser.add_argument("--gcode", action="append", help="FILE[:STL] to print (default: the demo part and the "
                        "shared hex nut)")
    parser.add_argument("--scan", default="every,5", help="comma-separated schedules, one run each")
    parser.add_argument("--kill-mid-scan", action="store_true", help="also a run whose daemon is killed mid-block")
    parser.add_argument("--no-g92", action="store_true", help="leave out the run of the demo part whose origin "
                        "moves with G92 X Y at layer 7")
    parser.add_argument("--kill-after-frames", type=int, default=40)
    parser.add_argument("--speedup", type=float, default=400)
    parser.add_argument("--startup-timeout", type=float, default=120)
    parser.add_argument("--print-timeout", type=float, default=900)
    parser.add_argument("--keep", help="keep each run's folder under this directory")
    args = parser.parse_args()
    if not args.octoprint or not os.path.isfile(os.path.join(args.octoprint, "src", "octoprint", "__init__.py")):
        print("skipped: no OctoPrint source tree (give --octoprint TREE; see real_octoprint.sh)")
        return SKIP
    args.layerscan = os.path.abspath(args.layerscan)
    if args.keep:
        os.makedirs(args.keep, exist_ok=True)
    prints = []
    for spec in args.gcode or [os.path.join(SOURCE, "daemon", "demo", "demo_step.gcode"),
                               os.path.join(SOURCE, "..", "shared", "data", "gcode", "hexnut_prusa_absE.gcode")
                               + ":" + os.path.join(SOURCE, "..", "shared", "data", "models", "M3_hex_nut.stl")]:
        gcode, _, model = spec.partition(":")
        if not model:
            candidate = os.path.splitext(gcode)[0] + ".stl"
            model = candidate if os.path.exists(candidate) else ""
        if not os.path.exists(gcode):
            print("skipped: {} is absent".format(gcode))
            continue
        prints.append((os.path.abspath(gcode), os.path.abspath(model) if model else ""))
    runs = [(gcode, model, scan, False) for gcode, model in prints for scan in args.scan.split(",")]
    if not args.gcode and not args.no_g92:  # the host's M114 is logical: blocks after a G92 X Y must follow it
        moved_folder = tempfile.mkdtemp(prefix="layerscan-g92-")
        runs.append((origin_moved(prints[0][0], os.path.join(moved_folder, "demo_step_g92.gcode")), "", "every",
                     False))
    if args.kill_mid_scan and prints:
        runs.append((prints[0][0], prints[0][1], "every", True))
    if not runs:
        print("skipped: nothing to print")
        return SKIP
    failed = passed = 0
    for gcode, model, scan, kill in runs:
        run = Run(args, gcode, model, scan, kill)
        try:
            run.run()
        except Exception as error:  # a run that could not even start is a failure, with its reason
            run.problems.append("{}: {}".format(type(error).__name__, error))
        finally:
            run.stop_all()
        print(run.summary())
        if run.problems:
            failed += 1
            for problem in run.problems:
                print("  FAILED: " + problem)
            print("  (logs in {})".format(run.folder))
        else:
            passed += 1
            if not args.keep:
                shutil.rmtree(run.folder, ignore_errors=True)
    print("{} passed, {} failed".format(passed, failed))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
