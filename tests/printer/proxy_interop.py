#!/usr/bin/python3
"""Proxy mode with a real host (issue 6, acceptance 3): Printrun's printcore prints a G-code file through
`layerscan proxy --virtual`; layerscan scans at the layer changes it finds in the host's comment-stripped stream.

    /usr/bin/python3 tests/printer/proxy_interop.py --layerscan build/daemon/layerscan --config configs/ender3-virtual.json
        [--gcode FILE] [--faults SPEC] [--scan N]

Asserts: printcore saw no error; the virtual printer executed exactly what the proxy forwarded (each command once,
in order); the host's commands among them are the file's, in order; the rest are the scan blocks of
injected.gcode, each inserted whole at a layer change (plus the proxy's M400/M114 syncs); and every scanned
layer has its snapshots on disk. Exit status: 0 pass, 1 failure, 77 skipped (no printrun module).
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

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from executed_log import read_jsonl, wait_until_quiet  # noqa: E402

SKIP = 77
COMMENT = re.compile(r"\(.*\)|;.*")  # printcore's comment stripping (printrun.gcoder)


def commands_of(lines):
    return [c for c in (COMMENT.sub("", line).strip() for line in lines) if c]



def injected_blocks(path):
    """The blocks of injected.gcode: (layer, [commands sent to the printer], snapshot count)."""
    blocks = []
    with open(path) as text:
        for line in text.read().splitlines():
            if line.startswith("@layerscan begin"):
                layer = int(re.search(r"layer=(-?\d+)", line).group(1))
                blocks.append([layer, [], 0])
            elif line.startswith("@layerscan snapshot"):
                blocks[-1][2] += 1
            elif not line.startswith("@"):
                command = COMMENT.sub("", line).strip()
                if command:
                    blocks[-1][1].append(command)
    return blocks


def run(args, folder, faults):
    from printrun import gcoder
    from printrun.printcore import printcore

    with open(args.gcode) as source:
        lines = source.read().splitlines()
    link = os.path.join(folder, "pty")
    out = os.path.join(folder, "scans")
    executed_log = os.path.join(folder, "executed.jsonl")
    capture_log = os.path.join(folder, "captures.jsonl")
    command = [args.layerscan, "proxy", "--virtual", "--listen", link, "--config", args.config, "--out", out,
               "--speedup", args.speedup, "--executed-log", executed_log, "--capture-log", capture_log,
               "--scan", args.scan]
    if faults:
        command += ["--faults", faults]
    started = time.monotonic()
    proxy = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    host = None
    errors = []
    try:
        announced = proxy.stdout.readline().strip()
        if announced != link or not os.path.exists(link):
            return f"proxy announced {announced!r}, expected the pty symlink {link}"
        host = printcore()
        host.errorcb = lambda message: errors.append(message)
        host.connect(link, 115200)
        deadline = time.monotonic() + 15
        while not host.online and time.monotonic() < deadline:
            time.sleep(0.05)
        if not host.online:
            return "printcore never saw the proxy come online"
        host.startprint(gcoder.LightGCode(lines))
        deadline = time.monotonic() + args.timeout
        while host.printing and time.monotonic() < deadline:
            time.sleep(0.1)
        if host.printing:
            return f"the print did not finish within {args.timeout} s"
        wait_until_quiet(executed_log, deadline)
    finally:
        if host is not None:
            host.disconnect()
        proxy.send_signal(signal.SIGTERM)
        try:
            summary = proxy.communicate(timeout=20)[0].strip()
        except subprocess.TimeoutExpired:
            proxy.kill()
            summary = ""
    elapsed = time.monotonic() - started
    if proxy.returncode != 0:
        return f"proxy exited with status {proxy.returncode}"
    if errors:
        return f"printcore reported errors: {errors[:3]}"

    forwarded = read_jsonl(os.path.join(out, "forwarded.jsonl"))
    executed = [e["command"] for e in read_jsonl(executed_log) if e["line"] is not None and not e["command"].startswith("M110")]
    sent = [f["command"] for f in forwarded if f["acknowledged"] and not f["command"].startswith("M110")]
    if executed != sent:
        for index, (got, want) in enumerate(zip(executed + [None] * len(sent), sent + [None] * len(executed))):
            if got != want:
                return f"executed log differs from what the proxy forwarded at {index}: {got!r} vs {want!r}"
    # The host's lines: the file's commands (printcore's connect-time M105 aside), in order, each once.
    expected = commands_of(lines)
    host_lines = [f["command"] for f in forwarded if f["source"] == "host"]
    while host_lines and host_lines[0] == "M105" and (not expected or expected[0] != "M105"):
        host_lines.pop(0)
    if host_lines != expected:
        for index, (got, want) in enumerate(zip(host_lines + [None] * len(expected), expected + [None] * len(host_lines))):
            if got != want:
                return f"host lines differ from the file at {index}: forwarded {got!r}, file {want!r}"
    # The rest: the injected blocks, whole and in order, each between two host lines.
    blocks = injected_blocks(os.path.join(out, "injected.gcode"))
    if not blocks:
        return "no scan block was injected"
    runs, current = [], None
    for f in forwarded:
        if f["source"] == "scan":
            if current is None:
                current = []
                runs.append(current)
            current.append(f["command"])
        elif f["source"] == "host":
            current = None
    if [b[1] for b in blocks] != runs:
        return f"scan commands sent ({len(runs)} runs) are not the {len(blocks)} injected blocks, whole and in order"
    # The finished part is scanned when the host's end code turns the hotend off.
    if args.last_layer is not None and blocks[-1][0] != args.last_layer:
        return f"the last block is for layer {blocks[-1][0]}, not the finished part (layer {args.last_layer})"
    # Snapshots on disk for every scanned layer.
    manifest = json.load(open(os.path.join(out, "scans.json")))["snapshots"]
    snapshots = 0
    for layer, _, steps in blocks:
        taken = [s for s in manifest if s["layer"] == layer and "image" in s]
        if len(taken) != steps:
            return f"layer {layer}: {len(taken)} snapshots saved, {steps} planned"
        for s in taken:
            if not os.path.getsize(os.path.join(out, s["image"])) > 0:
                return f"layer {layer}: empty image {s['image']}"
        snapshots += steps
    # On the printer's side: every frame taken with the head at rest at its step's planned position.
    frames = read_jsonl(capture_log)
    taken = [s for s in manifest if "image" in s]
    if len(frames) != len(taken):
        return f"{len(frames)} frames taken by the camera, {len(taken)} snapshots saved"
    for snapshot, frame in zip(taken, frames):
        off = max(abs(frame[axis] - planned) for axis, planned in zip("xyz", snapshot["planned_mm"]))
        if frame["moving"] or off > 0.01:
            return (f"layer {snapshot['layer']} step {snapshot['step']}: frame with the head at "
                    f"({frame['x']:.3f}, {frame['y']:.3f}, {frame['z']:.3f}){' moving' if frame['moving'] else ''}, "
                    f"planned {snapshot['planned_mm']}")
    print(f"ok{' with faults ' + faults if faults else ''}: {len(host_lines)} host lines, {len(blocks)} layers scanned "
          f"({[b[0] for b in blocks][:6]}...), {snapshots} snapshots, {len(executed)} commands executed, "
          f"{elapsed:.1f} s\n    proxy: {summary.splitlines()[-1] if summary else ''}")
    return None


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layerscan", required=True)
    parser.add_argument("--config", required=True)
    parser.add_argument("--gcode", required=True)
    parser.add_argument("--speedup", default="2000")
    parser.add_argument("--scan", default="4", help="scan every N-th layer")
    parser.add_argument("--faults", action="append", default=[],
                        help="also run with these link faults between proxy and printer (repeatable)")
    parser.add_argument("--timeout", type=float, default=120.0)
    parser.add_argument("--last-layer", type=int, help="the file's last layer: its scan must come last")
    args = parser.parse_args()
    try:
        import printrun.printcore  # noqa: F401
    except ImportError as error:
        print(f"skipped: printrun is not importable ({error}); install Debian's printrun package")
        return SKIP
    if not os.path.exists(args.gcode):
        print(f"skipped: {args.gcode} is absent")
        return SKIP
    for faults in [""] + args.faults:
        with tempfile.TemporaryDirectory(prefix="layerscan-proxy-") as folder:
            problem = run(args, folder, faults)
            if problem:
                print(f"FAIL{' with faults ' + faults if faults else ''}: {problem}")
                return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
