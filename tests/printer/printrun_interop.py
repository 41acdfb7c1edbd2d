#!/usr/bin/python3
"""Interop with a real host (issue 4, acceptance 2): Printrun's printcore prints a shared G-code file to
completion on `layerscan virtual-printer`, and the firmware's executed-command log matches the file.

    /usr/bin/python3 tests/printer/printrun_interop.py --layerscan build/daemon/layerscan [--gcode FILE]

Exit status: 0 pass, 1 mismatch or failure, 77 skipped (no printrun module or no shared G-code).
Printrun comes from Debian's `printrun` package, installed for the system Python (/usr/bin/python3).
"""
import argparse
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
HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_GCODE = os.path.join(HERE, "..", "..", "..", "shared", "data", "gcode", "hexnut_prusa_absE.gcode")
# printcore strips comments with this expression (printrun.gcoder.gcode_strip_comment_exp).
COMMENT = re.compile(r"\(.*\)|;.*")


def intended_commands(lines):
    commands = []
    for line in lines:
        command = COMMENT.sub("", line).strip()
        if command:
            commands.append(command)
    return commands



def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layerscan", required=True, help="path of the layerscan executable")
    parser.add_argument("--gcode", default=DEFAULT_GCODE, help="G-code file to print")
    parser.add_argument("--speedup", default="200", help="simulated seconds per real second")
    parser.add_argument("--timeout", type=float, default=240.0, help="seconds allowed for the whole print")
    args = parser.parse_args()

    try:
        from printrun import gcoder
        from printrun.printcore import printcore
    except ImportError as error:
        print(f"skipped: printrun is not importable ({error}); install Debian's printrun package")
        return SKIP
    if not os.path.exists(args.gcode):
        print(f"skipped: {args.gcode} is absent (no ../shared/data next to this checkout)")
        return SKIP
    with open(args.gcode) as source:
        lines = source.read().splitlines()
    expected = intended_commands(lines)

    with tempfile.TemporaryDirectory(prefix="layerscan-printrun-") as folder:
        link = os.path.join(folder, "printer")
        executed_log = os.path.join(folder, "executed.jsonl")
        printer = subprocess.Popen(
            [args.layerscan, "virtual-printer", "--pty", link, "--speedup", args.speedup, "--executed-log",
             executed_log], stdout=subprocess.PIPE, text=True)
        host = None
        try:
            announced = printer.stdout.readline().strip()
            if announced != link or not os.path.exists(link):
                print(f"FAIL: virtual-printer announced {announced!r}, expected the symlink {link}")
                return 1
            host = printcore()
            host.connect(link, 115200)
            deadline = time.monotonic() + 15
            while not host.online and time.monotonic() < deadline:
                time.sleep(0.05)
            if not host.online:
                print("FAIL: printcore never saw the virtual printer come online")
                return 1
            host.startprint(gcoder.LightGCode(lines))
            deadline = time.monotonic() + args.timeout
            while host.printing and time.monotonic() < deadline:
                time.sleep(0.1)
            if host.printing:
                print(f"FAIL: the print did not finish within {args.timeout} s")
                return 1
            wait_until_quiet(executed_log, deadline)
        finally:
            if host is not None:
                host.disconnect()
            printer.send_signal(signal.SIGTERM)
            try:
                printer.wait(timeout=10)
            except subprocess.TimeoutExpired:
                printer.kill()
        if printer.returncode not in (0, None):
            print(f"FAIL: virtual-printer exited with status {printer.returncode}")
            return 1

        # printcore's own housekeeping: unnumbered M105 while connecting, numbered M110 to reset line numbers.
        executed = [entry["command"] for entry in read_jsonl(executed_log)
                    if entry["line"] is not None and not entry["command"].startswith("M110")]
        if executed != expected:
            for index, (got, want) in enumerate(zip(executed + [None] * len(expected), expected + [None] * len(executed))):
                if got != want:
                    print(f"FAIL: executed log differs from {args.gcode} at command {index}: executed {got!r}, file {want!r}")
                    break
            print(f"      ({len(executed)} executed, {len(expected)} in the file)")
            return 1
        print(f"ok: printcore printed {os.path.basename(args.gcode)}: {len(executed)} commands executed, "
              f"exactly the file's command stream")
        return 0


if __name__ == "__main__":
    sys.exit(main())
