#!/usr/bin/python3
"""layerscan as a Moonraker agent on a real Klipper (simulavr MCU) and a real Moonraker (issue 19).

Starts the stack with integrations/klipper/setup_stack.sh (layerscan.cfg included, and a user PAUSE macro that
parks the head, renamed base PAUSE_BASE, as Mainsail's and Fluidd's configs have), `layerscan virtual-camera`
(the virtual scanner head riding on Klipper's toolhead.position, looking at what Klipper has printed of the file)
and `layerscan serve --moonraker unix:...`. Uploads the demo part's first layers, with LAYERSCAN_LAYER where
PrusaSlicer's "After layer change G-code" puts it, through Moonraker's [octoprint_compat] with print=true, as a
slicer does, and checks:

  hold (default)   the print completes; every planned block ran (the frames are exactly the plan's snapshot
                   positions, from `layerscan inject` on the same file, as Klipper reported the toolhead at each);
                   no frame refused; every hold resumed at the position, E, feed rate, G90/G91, M82/M83 and
                   M220/M221 it was held at (the macros' RESPOND lines in Moonraker's G-code store); the parking
                   PAUSE never moved the head during a hold; the job saw no defect; no error in klippy.log,
                   moonraker.log or the G-code store ("!!").
  --injected       the file carries its blocks (`layerscan inject --klipper`): the same checks, and the print is
                   never reported paused; the macros call by RESPOND lines (the path for Moonraker before v0.9).
  --kill           the daemon is killed in the middle of a block: the watchdog resumes the print within its
                   time-out, the print completes, and the resume is exact.

Exit 0 pass, 1 fail, 77 skipped (the fetched source trees are absent).
"""
import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
import uuid

HERE = os.path.dirname(os.path.abspath(__file__))
SOURCE = os.path.abspath(os.path.join(HERE, "..", "..", ".."))

# A user PAUSE that parks (Mainsail's mainsail.cfg and Fluidd's client.cfg rename the base PAUSE_BASE / RESUME_BASE
# and park in theirs): during a scan hold it must not run.
PARKING_PAUSE = """
[gcode_macro PAUSE]
rename_existing: PAUSE_BASE
gcode:
  PAUSE_BASE
  G91
  G1 Z5 F600
  G90
  G1 X190 Y190 F6000
  RESPOND PREFIX=user MSG="parked"

[gcode_macro RESUME]
rename_existing: RESUME_BASE
gcode:
  RESUME_BASE
"""


def log(message):
    print("[real_klipper_agent %s] %s" % (time.strftime("%H:%M:%S"), message), flush=True)


def test_gcode(layers):
    """The demo part's first `layers` layers, feed rates x3 (the simulated MCU runs ~10x slower than real time),
    LAYERSCAN_LAYER after each layer's Z move (PrusaSlicer's "After layer change G-code") and first in the end
    G-code."""
    lines = open(os.path.join(SOURCE, "daemon", "demo", "demo_step.gcode")).read().split("\n")
    out, changes, pending = [], 0, False
    for line in lines:
        if line.startswith(";LAYER_CHANGE"):
            changes += 1
            if changes > layers:
                break
            pending = True
        if line.startswith("G1"):
            line = re.sub(r"F(\d+(\.\d*)?)", lambda m: "F%d" % min(float(m.group(1)) * 3, 6000), line)
        out.append(line)
        if pending and line.startswith("G1 Z"):
            out.append("LAYERSCAN_LAYER")
            pending = False
    # The end G-code begins with the line too: after the last layer there is no layer change to scan at.
    out += ["LAYERSCAN_LAYER", "M104 S0", "G91", "G1 Z5 F600", "G90", "G1 X0 Y200 F6000", "M84", ""]
    return "\n".join(out)


class Moonraker:
    def __init__(self, url):
        self.url = url

    def get(self, path):
        with urllib.request.urlopen(self.url + path, timeout=30) as reply:
            return json.load(reply)["result"]

    def post(self, path):
        request = urllib.request.Request(self.url + path, data=b"", method="POST")
        with urllib.request.urlopen(request, timeout=60) as reply:
            return json.load(reply)["result"]

    def query(self, *objects):
        return self.get("/printer/objects/query?" + "&".join(urllib.parse.quote(o) for o in objects))["status"]

    def gcode_store(self):
        return self.get("/server/gcode_store?count=100000")["gcode_store"]

    def script(self, gcode):
        return self.post("/printer/gcode/script?script=" + urllib.parse.quote(gcode))

    def upload_and_print(self, name, content):
        """As PrusaSlicer's "Send to printer" (OctoPrint type): POST /api/files/local, multipart, print=true."""
        boundary = uuid.uuid4().hex
        body = ("--%s\r\nContent-Disposition: form-data; name=\"print\"\r\n\r\ntrue\r\n"
                "--%s\r\nContent-Disposition: form-data; name=\"file\"; filename=\"%s\"\r\n"
                "Content-Type: application/octet-stream\r\n\r\n" % (boundary, boundary, name)).encode()
        body += content.encode() + ("\r\n--%s--\r\n" % boundary).encode()
        request = urllib.request.Request(self.url + "/api/files/local", data=body, method="POST",
                                         headers={"Content-Type": "multipart/form-data; boundary=" + boundary})
        with urllib.request.urlopen(request, timeout=60) as reply:
            return json.load(reply)


def planned_snapshots(layerscan, profile, gcode_path):
    """(layer, x, y, z) of every planned snapshot, in order, from `layerscan inject` on the file Klipper prints."""
    injected = gcode_path + ".injected"
    subprocess.run([layerscan, "inject", gcode_path, "-o", injected, "--config", profile, "--scan", "every",
                    "--method", "stepped"], check=True, capture_output=True)
    snapshots = []
    for line in open(injected):
        m = re.match(r"@layerscan snapshot layer=(\S+) step=\d+ x=(\S+) y=(\S+) z=(\S+)", line)
        if m:
            snapshots.append((m.group(1), float(m.group(2)), float(m.group(3)), float(m.group(4))))
    os.remove(injected)
    return snapshots


def hold_reports(store):
    """The macros' "layerscan held ..." and "layerscan resumed ..." lines, in order."""
    reports = []
    for entry in store:
        m = re.match(r"// layerscan (held|resumed) (.*)", entry["message"]) or \
            re.match(r"layerscan (held|resumed) (.*)", entry["message"])
        if m:
            reports.append((m.group(1), m.group(2).strip()))
    return reports


def scan_logs(env):
    benign = [r"configured for \d+Mhz but running at \d+Mhz", r"Module libcamera unavailable"]
    patterns = {
        env["LS_KLIPPY_LOG"]: r"Traceback|Internal error|Transition to shutdown|MCU '.*' shutdown|^!! |"
                              r"Error (on|in|loading)|Timer too close|Lost communication",
        env["LS_MOONRAKER_LOG"]: r"Traceback|\bError\b|\berror\b|Exception|Failed|failed",
    }
    bad = []
    for path, pattern in patterns.items():
        for line in open(path, errors="replace"):
            if re.search(pattern, line) and not any(re.search(b, line) for b in benign):
                bad.append("%s: %s" % (os.path.basename(path), line.rstrip()))
    return bad


class Run:
    def __init__(self, args):
        self.args = args
        self.dir = tempfile.mkdtemp(prefix="lsk-agent.")
        self.processes = {}
        self.failures = []

    def fail(self, message):
        log("FAIL: " + message)
        self.failures.append(message)

    def start_stack(self):
        park = os.path.join(self.dir, "parking_pause.cfg")
        with open(park, "w") as f:
            f.write(PARKING_PAUSE)
        command = ["bash", os.path.join(SOURCE, "integrations", "klipper", "setup_stack.sh"),
                   "--run-dir", os.path.join(self.dir, "stack"),
                   "--include", os.path.join(SOURCE, "integrations", "klipper", "layerscan.cfg"), "--include", park]
        result = subprocess.run(command, capture_output=True, text=True)
        if result.returncode == 77:
            print(result.stdout + result.stderr)
            sys.exit(77)
        if result.returncode != 0:
            print(result.stdout + result.stderr)
            raise RuntimeError("setup_stack.sh failed (%d)" % result.returncode)
        self.env = {}
        for line in open(os.path.join(self.dir, "stack", "stack.env")):
            key, _, value = line.strip().partition("=")
            self.env[key] = value
        self.moonraker = Moonraker(self.env["LS_MOONRAKER_URL"])
        self.socket = "unix:" + self.env["LS_MOONRAKER_SOCK"]

    def profile(self):
        """The shipped profile, stepped scans at 2 mm (a 1 mm step costs ~4 s of the simulated MCU's time)."""
        profile = json.load(open(os.path.join(SOURCE, "configs", "ender3-virtual.json")))
        profile["scan_plan"]["method"] = "stepped"
        profile["scan_plan"]["step_mm"] = 2.0
        path = os.path.join(self.dir, "profile.json")
        with open(path, "w") as f:
            json.dump(profile, f, indent=1)
        return path

    def spawn(self, name, command):
        out = open(os.path.join(self.dir, name + ".log"), "w")
        self.processes[name] = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=out, text=True)
        return self.processes[name]

    def start_layerscan(self, profile):
        camera = self.spawn("camera", [self.args.layerscan, "virtual-camera", "--moonraker", self.socket,
                                       "--config", profile, "--capture-log", os.path.join(self.dir, "frames.jsonl")])
        self.camera_url = camera.stdout.readline().strip()
        # As Mainsail's webcam settings store it: serve finds it in Moonraker's webcam database (no --camera).
        self.moonraker.post("/server/webcams/item?" + urllib.parse.urlencode(
            {"name": "layerscan-virtual", "snapshot_url": self.camera_url,
             "stream_url": self.camera_url.replace("action=snapshot", "action=stream")}))
        # The injected run takes the path of a Moonraker before v0.9 (no agent remote methods): RESPOND lines.
        calls = ["--moonraker-calls", "respond"] if self.args.injected else []
        serve = self.spawn("serve", [self.args.layerscan, "serve", "--moonraker", self.socket, "--config", profile,
                                     "--http-port", "0", "--data", os.path.join(self.dir, "data"), "--scan", "every"]
                           + calls)
        for _ in range(300):
            if "layerscan.cfg armed" in open(os.path.join(self.dir, "serve.log")).read():
                return serve
            if serve.poll() is not None:
                break
            time.sleep(0.1)
        raise RuntimeError("serve --moonraker did not arm layerscan.cfg:\n" +
                           open(os.path.join(self.dir, "serve.log")).read())

    def frames(self):
        path = os.path.join(self.dir, "frames.jsonl")
        return [json.loads(line) for line in open(path)] if os.path.exists(path) else []

    def wait_print(self, timeout_s, kill_after_frames=None):
        started = time.time()
        self.states_seen = set()
        self.killed_at = None
        self.resumed_after_kill_s = None
        while time.time() - started < timeout_s:
            state = self.moonraker.query("print_stats")["print_stats"]["state"]
            self.states_seen.add(state)
            if kill_after_frames is not None and len(self.frames()) >= kill_after_frames and "serve" in self.processes:
                log("killing the daemon (SIGKILL) after %d frames, mid-block" % len(self.frames()))
                self.processes.pop("serve").send_signal(signal.SIGKILL)
                self.killed_at = time.time()
                kill_after_frames = None
            if self.killed_at is not None and self.resumed_after_kill_s is None and state == "printing":
                self.resumed_after_kill_s = time.time() - self.killed_at
            if state in ("complete", "cancelled", "error"):
                log("print %s after %.0f s" % (state, time.time() - started))
                return state
            time.sleep(0.5)
        return "timeout"

    def stop(self):
        for name, process in self.processes.items():
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(60)
            except subprocess.TimeoutExpired:
                process.kill()
        if hasattr(self, "env"):
            subprocess.run(["bash", os.path.join(self.dir, "stack", "stop.sh")], capture_output=True)


def check_resumes(run, store):
    reports = hold_reports(store)
    held = [text for kind, text in reports if kind == "held"]
    resumed = [text for kind, text in reports if kind == "resumed"]
    log("holds: %d held, %d resumed" % (len(held), len(resumed)))
    if not held or len(held) != len(resumed):
        run.fail("%d holds, %d resumes" % (len(held), len(resumed)))
    for before, after in zip(held, resumed):
        log("  held and resumed at %s" % before)
        if before != after:
            run.fail("resumed at '%s', held at '%s'" % (after, before))
    return held


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--layerscan", required=True)
    parser.add_argument("--layers", type=int, default=2, help="layers of the demo part to print")
    parser.add_argument("--kill", action="store_true", help="kill the daemon mid-block (acceptance 3)")
    parser.add_argument("--injected", action="store_true", help="inject the blocks (acceptance 2)")
    parser.add_argument("--watchdog-s", type=float, default=45.0)
    parser.add_argument("--timeout-s", type=float, default=3600.0)
    parser.add_argument("--keep", action="store_true", help="keep the run folder")
    args = parser.parse_args()

    run = Run(args)
    try:
        run.start_stack()
        profile = run.profile()
        name = "layerscan_agent_demo.gcode"
        gcode = test_gcode(args.layers)
        gcode_path = os.path.join(run.dir, name)
        with open(gcode_path, "w") as f:
            f.write(gcode)
        plan = planned_snapshots(args.layerscan, profile, gcode_path)
        log("plan: %d snapshots in %d blocks" % (len(plan), len({p[0] for p in plan})))
        if args.injected:
            subprocess.run([args.layerscan, "inject", gcode_path, "--klipper", "--config", profile, "--scan", "every"],
                           check=True, capture_output=True)
            gcode = open(gcode_path).read()
        run.start_layerscan(profile)
        if 'camera: Moonraker\'s webcam "layerscan-virtual"' not in open(os.path.join(run.dir, "serve.log")).read():
            run.fail("serve did not take the camera from Moonraker's webcam database")
        run.moonraker.script("SET_GCODE_VARIABLE MACRO=_LAYERSCAN VARIABLE=watchdog_s VALUE=%g" % args.watchdog_s)
        answer = run.moonraker.upload_and_print(name, gcode)
        if not answer.get("print_started"):
            run.fail("octoprint_compat did not start the print: %s" % answer)
        kill_after = len([p for p in plan if p[0] == "reference"]) + 5 if args.kill else None
        state = run.wait_print(args.timeout_s, kill_after)
        if state != "complete":
            run.fail("the print ended %s" % state)
        store = run.moonraker.gcode_store()
        if args.injected:
            log("print_stats states seen: %s" % sorted(run.states_seen))
            if "paused" in run.states_seen:
                run.fail("the injected print was reported paused")
            if hold_reports(store):
                run.fail("the injected print was held")
        else:
            check_resumes(run, store)
        errors = [e["message"] for e in store if e["message"].startswith("!!")]
        if errors:
            run.fail("errors in the G-code store: %s" % errors[:5])
        parked = [e["message"] for e in store if "parked" in e["message"]]
        if parked:
            run.fail("the user's PAUSE ran during a hold (it parked): %s" % parked)
        frames = run.frames()
        moving = [f for f in frames if f["moving"]]
        if moving:
            run.fail("%d frames taken while the head moved: %s" % (len(moving), moving[:3]))
        positions = [(round(f["x"], 3), round(f["y"], 3), round(f["z"], 3)) for f in frames]
        expected = [(p[1], p[2], p[3]) for p in plan]
        if args.kill:
            watchdog = [e["message"] for e in store if "the daemon did not release the scan hold" in e["message"]]
            if not watchdog:
                run.fail("the watchdog did not resume the print")
            else:
                log("watchdog: %s" % watchdog[0])
            waited = run.resumed_after_kill_s
            log("printing again %s s after the kill (watchdog %g s)" % (
                "%.0f" % waited if waited is not None else "never", args.watchdog_s))
            if waited is None or waited > args.watchdog_s + 60:
                run.fail("the print did not resume within the watchdog's time-out")
            if positions != expected[:len(positions)]:
                run.fail("frames before the kill are not the plan's positions")
        else:
            if positions != expected:
                first = next((i for i, (a, b) in enumerate(zip(positions, expected)) if a != b), None)
                run.fail("frames at %d positions, plan has %d; first difference at %s: %s vs %s" % (
                    len(positions), len(expected), first, positions[first] if first is not None else "-",
                    expected[first] if first is not None else "-"))
            else:
                log("every one of the %d frames was taken at its planned position, as Klipper reported it" %
                    len(positions))
            serve_log = open(os.path.join(run.dir, "serve.log")).read()
            refused = re.findall(r"layer \S+ step -?\d+: .*", serve_log)
            if refused:
                run.fail("refused frames: %s" % refused[:3])
            scanned = re.findall(r"layer (\S+) scanned.*", serve_log)
            log("blocks: %s" % scanned)
            finished = re.search(r"in Klipper: job (\S+) (\S+), (\d+) defects", serve_log)
            if not finished or finished.group(2) != "finished":
                run.fail("the job did not finish: %s" % (finished.group(0) if finished else "no finish line"))
            elif finished.group(3) != "0":
                run.fail("the job reported %s defects on a clean print" % finished.group(3))
            else:
                log("job %s finished, 0 defects" % finished.group(1))
        bad = scan_logs(run.env)
        if bad:
            run.fail("errors in the logs: %s" % bad[:5])
    except Exception as error:  # noqa: BLE001 - reported as a failure with the logs kept
        run.fail("%s: %s" % (type(error).__name__, error))
    finally:
        run.stop()
    print("check: %d passed, %d failed" % (0 if run.failures else 1, 1 if run.failures else 0))
    if run.failures or args.keep:
        log("run folder kept: %s" % run.dir)
    else:
        subprocess.run(["rm", "-rf", run.dir])
    return 1 if run.failures else 0


if __name__ == "__main__":
    sys.exit(main())
