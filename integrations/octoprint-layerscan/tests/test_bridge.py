#!/usr/bin/python3
"""OctoPrint-Layerscan's tests: the plugin in a stand-in of OctoPrint (tests/octoprint_standin.py).

    /usr/bin/python3 integrations/octoprint-layerscan/tests/test_bridge.py --layerscan build/daemon/layerscan
        [--source CHECKOUT] [--scan 5] [--verbose] [unittest options, e.g. -k Unreachable]

- The real print: the stand-in's send loop streams daemon/demo/demo_step.gcode through the plugin's hooks and
  Printrun's printcore to `layerscan virtual-printer` (pty); `layerscan serve --camera <its snapshot URL>` is the
  daemon (host mode). Asserts the print completes without a printcore error, the bridge job's report has the
  reference and every scheduled layer scanned (coverage > 0.5) and no defect, the virtual printer executed exactly
  the file's commands with the daemon's scan blocks inserted before their lines, and the job's hold was always
  released.
- Stand-in only (in-process firmware, a small fake daemon or none): daemon unreachable, hanging, or gone mid-scan;
  a capture answered 409; scan_done answering pause or stop; a printer that never reports its position.

Exit status: 0 pass, 1 failure, 77 when the real print was skipped (no printrun, no --layerscan) and the rest passed.
"""
import argparse
import email.parser
import email.policy
import http.server
import json
import os
import queue
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import unittest
import urllib.request

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

sys.path.insert(0, os.path.join(HERE, "..", "..", "..", "tests", "printer"))

import octoprint_standin as standin  # noqa: E402
import scan_placement  # noqa: E402

standin.install_fake_octoprint()
sys.path.insert(0, standin.PLUGIN_ROOT)
from octoprint_layerscan import bridge  # noqa: E402

SKIP = 77
ARGS = argparse.Namespace(layerscan=None, source=os.path.normpath(os.path.join(HERE, "..", "..", "..")),
                          scan="5", verbose=False, timeout=50.0)
API_KEY = "0123456789abcdef0123456789abcdef"


def demo_path(name):
    return os.path.join(ARGS.source, "daemon", "demo", name)


file_commands = scan_placement.file_commands
block_commands = scan_placement.block_commands
first_difference = scan_placement.first_difference
without_host_commands = scan_placement.without_host_commands


def expected_stream(path, scans, blocks, partial=None):
    """The file's commands with each planned scan's block before its before_line (scan_placement's rule)."""
    return scan_placement.expected_stream(path, {scan["layer"]: blocks[scan["layer"]] for scan in scans}, partial)


def host_own(tags):
    """A command OctoPrint sent of its own accord: temperature polls, the busy interval (trigger:comm.*), the M400
    after the file's last line (source:job)."""
    return "source:job" in tags or any(tag.startswith("trigger:comm.") for tag in tags)


def printed_by(octo):
    """What the printer executed, less OctoPrint's own commands: the file's commands and the plugin's."""
    return [command for tags, command in octo.comm.sent if not host_own(tags)]


def read_bytes(path):
    with open(path, "rb") as source:
        return source.read()


def layer_change_lines(path):
    with open(path) as source:
        return [number for number, line in enumerate(source, start=1) if line.startswith(";LAYER_CHANGE")]


def free_port():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def wait_for(predicate, timeout_s, poll_s=0.02):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return predicate()


# ---------------------------------------------------------------------------------------------------------------
# A small fake daemon for the stand-in-only cases (the real one is used by RealPrintTest).


class FakeDaemon(object):
    """The bridge contract's endpoints with scripted answers; records every request."""

    def __init__(self, scans, blocks, capture_answers=None, scan_done_answers=None, die_after_capture=None):
        self.scans = scans
        self.blocks = blocks
        self.capture_answers = capture_answers or {}  # (layer, step) -> (status, body)
        self.scan_done_answers = scan_done_answers or {}  # layer -> body
        self.die_after_capture = die_after_capture  # (layer, step): stop listening once it is captured
        self.requests = []
        self.uploads = {}
        owner = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):
                pass

            def do_GET(self):
                owner._handle(self, "GET")

            def do_POST(self):
                owner._handle(self, "POST")

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = "http://127.0.0.1:{}".format(self.server.server_address[1])
        self._thread = threading.Thread(target=self.server.serve_forever, name="fake-daemon", daemon=True)
        self._thread.start()
        self._alive = True

    def stop(self):
        if self._alive:
            self._alive = False
            self.server.shutdown()
            self.server.server_close()

    def requested(self, method, suffix):
        return [r for r in self.requests if r["method"] == method and r["path"].endswith(suffix)]

    def _handle(self, handler, method):
        length = int(handler.headers.get("Content-Length") or 0)
        body = handler.rfile.read(length) if length else b""
        record = {"method": method, "path": handler.path, "key": handler.headers.get("X-Api-Key"), "json": None}
        self.requests.append(record)
        if record["key"] != API_KEY:
            return self._answer(handler, 403, {"error": "wrong API key"})
        content_type = handler.headers.get("Content-Type", "")
        if content_type.startswith("application/json"):
            record["json"] = json.loads(body.decode("utf-8"))
        path = handler.path
        if method == "POST" and path == "/api/files/local":
            message = email.parser.BytesParser(policy=email.policy.HTTP).parsebytes(
                b"Content-Type: " + content_type.encode("ascii") + b"\r\n\r\n" + body)
            for part in message.iter_parts():
                if part.get_param("name", header="content-disposition") == "file":
                    self.uploads[part.get_filename()] = part.get_payload(decode=True)
            return self._answer(handler, 201, {"done": True})
        if method == "POST" and path == "/api/layerscan/bridge/jobs":
            return self._answer(handler, 201, {"id": "job1", "file": record["json"]["file"], "state": "printing",
                                               "scans": self.scans})
        match = re.match(r"^/api/layerscan/bridge/jobs/job1/scans/(-?\d+)$", path)
        if method == "GET" and match:
            return self._answer(handler, 200, self.blocks[int(match.group(1))])
        if method == "POST" and path == "/api/layerscan/bridge/jobs/job1/capture":
            key = (record["json"]["layer"], record["json"]["step"])
            status, answer = self.capture_answers.get(key, (200, {"captured": True}))
            if key == self.die_after_capture:
                self.stop()  # the daemon goes away; this answer still reaches the plugin
            return self._answer(handler, status, answer)
        if method == "POST" and path == "/api/layerscan/bridge/jobs/job1/scan_done":
            return self._answer(handler, 200, self.scan_done_answers.get(
                record["json"]["layer"], {"action": "continue", "message": ""}))
        if method == "POST" and path == "/api/layerscan/bridge/jobs/job1/finish":
            return self._answer(handler, 200, {"id": "job1", "state": record["json"]["state"]})
        return self._answer(handler, 404, {"error": "no such endpoint " + path})

    @staticmethod
    def _answer(handler, status, document):
        payload = json.dumps(document).encode("utf-8")
        handler.send_response(status)
        handler.send_header("Content-Type", "application/json")
        handler.send_header("Content-Length", str(len(payload)))
        handler.end_headers()
        handler.wfile.write(payload)


def fake_plan(gcode_path):
    """A reference scan before the first layer and a scan of layer 3 before the fifth layer change, three steps
    each (the shape of the daemon's blocks, shorter)."""
    changes = layer_change_lines(gcode_path)
    scans = [{"layer": -1, "before_line": changes[0], "z_mm": 5.0, "steps": 3},
             {"layer": 3, "before_line": changes[4], "z_mm": 6.2, "steps": 3}]
    blocks = {}
    for scan in scans:
        layer, z = scan["layer"], scan["z_mm"]
        steps = []
        for step in range(3):
            x = 60.0 + step
            commands = ["G1 X{:g} Y110 F3000".format(x)]
            if step == 0:
                commands = ["G90", "M83", "G1 E-5 F2700", "G1 Z{:g} F600".format(z), "G1 X{:g} Y110 F9000".format(x)]
            steps.append({"commands": commands, "snapshot": {"step": step, "x": x, "y": 110.0, "z": z}})
        blocks[layer] = {"layer": layer, "before_line": scan["before_line"], "tolerance_mm": 0.05, "steps": steps,
                         "finish": ["G1 Z{:g} F600".format(z), "G1 X110 Y110 F9000", "G1 E5 F2700", "M82", "G90"]}
    return scans, blocks


# ---------------------------------------------------------------------------------------------------------------


class PureLogicTest(unittest.TestCase):
    def test_position_reports(self):
        parse = bridge.parse_position
        self.assertEqual(parse("X:10.00 Y:20.50 Z:0.30 E:1.25 Count X:800 Y:1640 Z:120"),
                         bridge.Position(10.0, 20.5, 0.3, 1.25))
        self.assertEqual(parse("X:-1.00Y:2.00Z:3.00E:0.00 Count X: -80.00Y:160.00Z:1200.00"),
                         bridge.Position(-1.0, 2.0, 3.0, 0.0))
        self.assertEqual(parse("X:1 Y:2 Z:3"), bridge.Position(1.0, 2.0, 3.0, None))
        self.assertEqual(parse("ok X:1.00 Y:2.00 Z:3.00 E:0.00"), bridge.Position(1.0, 2.0, 3.0, 0.0))
        for line in ("ok", "T:200.00 /200.00 B:60.00 /60.00 @:0 B@:0", "ok T:20.0 /0.0", "echo:busy: processing",
                     "X:1.00 Y:2.00", "X:1.00 Y:2.00 Z:abc", "Error:Line Number is not Last Line Number+1",
                     "X:1 Y:2 Z:3 X:4", "", None):
            self.assertIsNone(parse(line), line)

    def test_strip_comment_and_command_lines(self):
        self.assertEqual(bridge.strip_comment("G1 X1 ; move\n"), "G1 X1")
        self.assertEqual(bridge.strip_comment(";LAYER_CHANGE"), "")
        self.assertEqual(bridge.strip_comment("M117 a\\;b ; c"), "M117 a\\;b")
        numbers = bridge.FileCommands(demo_path("demo_step.gcode")).physical_lines
        self.assertEqual(numbers, [number for number, _ in file_commands(demo_path("demo_step.gcode"))])

    def test_schedule(self):
        schedule = bridge.ScanSchedule([{"layer": 4, "before_line": 50}, {"layer": -1, "before_line": 18},
                                        {"layer": 9, "before_line": 101}], last_command_line=100)
        self.assertFalse(schedule.has_due(17))
        self.assertEqual([s["layer"] for s in schedule.take_before(20)], [-1])  # line 18 is a comment
        self.assertEqual(schedule.take_before(20), [])
        self.assertTrue(schedule.has_due(100))
        self.assertEqual([s["layer"] for s in schedule.take_before(100)], [4])
        self.assertEqual([s["layer"] for s in schedule.take_after(100)], [9])  # line_count + 1: after the last
        self.assertEqual(schedule.remaining, 0)

    def test_file_commands_number_as_octoprint_does(self):
        folder = tempfile.mkdtemp(prefix="layerscan-numbering-")
        self.addCleanup(shutil.rmtree, folder, True)
        path = os.path.join(folder, "odd.gcode")
        # A BOM, CRLF, blank and comment-only lines, an escaped semicolon, a lone CR inside line 6.
        with open(path, "wb") as out:
            out.write(b"\xef\xbb\xbfG28 ; home\r\n\r\n;LAYER_CHANGE\r\n   ; indented\r\nM117 a\\;b ; c\r\n"
                      b"G1 X1\rG1 X2\r\n\r\nG1 X3")
        commands = bridge.FileCommands(path)
        self.assertEqual(commands.physical_lines, [1, 5, 6, 6, 8])
        self.assertEqual(commands.last_physical_line, 8)
        # OctoPrint's filepos: the byte after each command's line, the BOM included.
        self.assertEqual(commands.positions, [15, 62, 68, 75, 82])
        reader = standin.FileReader(path)  # the stand-in's getNext() agrees, command for command
        tags = []
        while True:
            command, pos, lineno = reader.get_next()
            if command is None:
                break
            tags.append((lineno, pos))
        self.assertEqual(tags, list(zip(range(1, 6), commands.positions)))
        self.assertEqual(commands.physical_line(2, 62), 5)
        self.assertEqual(commands.physical_line(2), 5)
        self.assertEqual(commands.physical_line(1, 68), 6)  # a print started at a position: fileline restarts
        self.assertIsNone(commands.physical_line(6))
        self.assertIsNone(commands.physical_line(2, 63))

    def test_options_check(self):
        self.assertIsNone(bridge.Options().check())
        self.assertIn("daemon_url", bridge.Options(daemon_url="127.0.0.1:8080").check())
        self.assertIn("scan", bridge.Options(scan="sometimes").check())
        self.assertIn("on_defect", bridge.Options(on_defect="explode").check())
        self.assertIsNone(bridge.Options(scan="0,5,9").check())
        self.assertIsNone(bridge.Options(scan="2.5mm").check())


class StandInTest(unittest.TestCase):
    """The plugin in the stand-in, on the in-process firmware; a fake daemon (or none)."""

    def setUp(self):
        self.folder = tempfile.mkdtemp(prefix="layerscan-plugin-")
        self.uploads = os.path.join(self.folder, "uploads")
        os.makedirs(self.uploads)
        for name in ("demo_step.gcode", "demo_step.stl"):
            shutil.copy(demo_path(name), self.uploads)
        self.gcode = os.path.join(self.uploads, "demo_step.gcode")
        self.daemon = None

    def tearDown(self):
        if self.daemon is not None:
            self.daemon.stop()
        shutil.rmtree(self.folder, ignore_errors=True)

    def run_print(self, daemon_url, firmware=None, timeout_s=10.0, name="demo_step.gcode", temperature_interval_s=0.05,
                  **settings):
        options = {"daemon_url": daemon_url, "api_key": API_KEY, "scan": "every", "http_timeout_s": 2.0,
                   "position_timeout_s": 2.0}
        options.update(settings)
        octo = standin.OctoPrintStandIn(self.uploads, options, echo_log=ARGS.verbose,
                                        temperature_interval_s=temperature_interval_s)
        self.firmware = firmware or standin.FakeFirmware()
        link = standin.FakeFirmwareLink(octo.comm, self.firmware)
        started = time.monotonic()
        octo.start_print(name, link)
        self.assertTrue(link.wait(timeout_s), "the print did not end within {} s (comm state {}, hold {})".format(
            timeout_s, octo.comm.state, octo.printer.hold_count))
        self.elapsed_s = time.monotonic() - started
        self.assertTrue(octo.settle(10.0), "the plugin's threads did not end")
        return octo

    def assert_hold_always_released(self, octo):
        self.assertEqual(octo.printer.hold_count, 0, "the job was left on hold")
        self.assertEqual(octo.printer.unbalanced_releases, 0, "the plugin released a hold it did not take")
        self.assertEqual(octo.comm.hook_errors, [])

    def assert_log(self, octo, pattern):
        messages = octo.log.messages()
        self.assertTrue(any(re.search(pattern, message) for message in messages),
                        "no log line matches {!r}; the log:\n  {}".format(pattern, "\n  ".join(messages)))

    def test_scans_at_their_planned_commands_in_an_odd_file(self):
        """Blank and comment-only lines (OctoPrint does not count them), CRLF and a BOM: every block runs before
        the command the daemon planned it for, one planned on a blank line before the next command."""
        with open(self.gcode, "rb") as source:
            lines = source.read().split(b"\n")
        odd = [b"\xef\xbb\xbf" + lines[0]]
        for number, line in enumerate(lines[1:], start=2):
            odd.append(line)
            if number % 7 == 0:
                odd += [b"", b"   ; a comment OctoPrint reads and does not count", b"\t"]
        odd_path = os.path.join(self.uploads, "odd.gcode")
        with open(odd_path, "wb") as out:
            out.write(b"\r\n".join(odd))
        shutil.copy(demo_path("demo_step.stl"), os.path.join(self.uploads, "odd.stl"))
        scans, blocks = fake_plan(odd_path)
        blank = next(number for number, line in enumerate(odd, start=1) if number > scans[1]["before_line"] + 40
                     and line == b"")
        scans.append({"layer": 7, "before_line": blank, "z_mm": 7.0, "steps": 3})
        blocks[7] = dict(blocks[3], layer=7, before_line=blank)
        self.daemon = FakeDaemon(scans, blocks)
        octo = self.run_print(self.daemon.url, name="odd.gcode")
        self.assertIsNone(first_difference(printed_by(octo), expected_stream(odd_path, scans, blocks)))
        self.assertEqual([r["json"]["layer"] for r in self.daemon.requested("POST", "/scan_done")], [-1, 3, 7])
        self.assert_hold_always_released(octo)
        self.assertEqual([r.getMessage() for r in octo.log.records if r.levelname in ("WARNING", "ERROR")], [])

    def test_octoprints_own_commands_inside_blocks(self):
        """OctoPrint sends M105 polls and, once the printer says busy, M113 S2 while a block runs: the plugin waits
        for its own M114's report, the stream is the file and the blocks, and each capture is at its step."""
        scans, blocks = fake_plan(self.gcode)
        self.daemon = FakeDaemon(scans, blocks)
        octo = self.run_print(self.daemon.url, firmware=standin.FakeFirmware(busy=True), temperature_interval_s=0.002)
        sent = [command for _, command in octo.comm.sent]
        self.assertEqual(sent.count("M113 S2"), 1)
        self.assertGreater(sent.count("M105"), 0, "no temperature poll during the print")
        at = sent.index("M113 S2")
        plugin = [index for index, (tags, _) in enumerate(octo.comm.sent) if "plugin:layerscan" in tags]
        self.assertTrue(any(index < at for index in plugin) and any(index > at for index in plugin[:30]),
                        "M113 S2 was not sent inside the reference block")
        self.assertIsNone(first_difference(printed_by(octo), expected_stream(self.gcode, scans, blocks)))
        captures = self.daemon.requested("POST", "/capture")
        self.assertEqual(len(captures), 6)
        for request in captures:
            snapshot = blocks[request["json"]["layer"]]["steps"][request["json"]["step"]]["snapshot"]
            self.assertEqual([request["json"][k] for k in "xyz"], [snapshot[k] for k in "xyz"])
        self.assert_hold_always_released(octo)

    def test_stl_uploads_are_accepted_with_the_plugin(self):
        octo = standin.OctoPrintStandIn(self.uploads, {"enabled": False})
        self.assertTrue(octo.file_manager.accepts("part.stl"))
        self.assertTrue(octo.file_manager.accepts("part.gcode"))
        self.assertFalse(octo.file_manager.accepts("part.obj"))
        stock = standin.FileManager(self.uploads)  # OctoPrint without the plugin's hook: 415 for an STL
        self.assertFalse(stock.accepts("part.stl"))

    def test_daemon_unreachable_print_goes_on(self):
        url = "http://127.0.0.1:{}".format(free_port())  # nothing listens there
        octo = self.run_print(url)
        self.assertEqual(octo.comm.state, "Operational")
        self.assertIn("PrintDone", octo.events.names())
        self.assertEqual(printed_by(octo), [command for _, command in file_commands(self.gcode)])
        self.assert_hold_always_released(octo)
        self.assertLessEqual(octo.printer.max_hold_count, 1, "nested holds")
        self.assert_log(octo, r"POST /api/files/local at http://127\.0\.0\.1:\d+: daemon unreachable .*"
                              r"printing without scans")

    def test_daemon_that_never_answers_times_out(self):
        silent = socket.socket()
        silent.bind(("127.0.0.1", 0))
        silent.listen(8)  # accepts connections (the kernel's backlog) but never answers
        try:
            octo = self.run_print("http://127.0.0.1:{}".format(silent.getsockname()[1]), upload_timeout_s=0.5)
        finally:
            silent.close()
        self.assertEqual(printed_by(octo), [command for _, command in file_commands(self.gcode)])
        self.assert_hold_always_released(octo)
        self.assertLess(octo.printer.hold_seconds(), 3.0)
        self.assert_log(octo, r"POST /api/files/local at .*: (no answer within 0\.5 s|daemon unreachable \(timed out\))"
                              r"; printing without scans")

    def test_daemon_gone_mid_scan(self):
        scans, blocks = fake_plan(self.gcode)
        self.daemon = FakeDaemon(scans, blocks, die_after_capture=(3, 0))
        octo = self.run_print(self.daemon.url)
        # The reference whole; layer 3 up to the step whose capture found the daemon gone, then its finish.
        want = expected_stream(self.gcode, scans, blocks, partial={3: 2})
        self.assertIsNone(first_difference(printed_by(octo), want))
        self.assertIn("PrintDone", octo.events.names())
        self.assert_hold_always_released(octo)
        self.assert_log(octo, r"layer 3 step 1: POST /api/layerscan/bridge/jobs/job1/capture at .*: daemon unreachable"
                              r".*printing without scans")

    def test_scan_after_the_last_line(self):
        scans, blocks = fake_plan(self.gcode)
        line_count = len(read_bytes(self.gcode).splitlines())
        scans[1]["before_line"] = blocks[3]["before_line"] = line_count + 1  # the contract's "after the last line"
        self.daemon = FakeDaemon(scans, blocks)
        octo = self.run_print(self.daemon.url)
        want = expected_stream(self.gcode, scans, blocks)
        self.assertEqual(want[-len(block_commands(blocks[3])):], block_commands(blocks[3]))
        self.assertIsNone(first_difference(printed_by(octo), want))
        self.assertEqual([r["json"]["layer"] for r in self.daemon.requested("POST", "/scan_done")], [-1, 3])
        self.assertEqual([r["json"] for r in self.daemon.requested("POST", "/finish")], [{"state": "finished"}])
        self.assert_hold_always_released(octo)

    def test_capture_refused_next_step_goes_on(self):
        scans, blocks = fake_plan(self.gcode)
        refusal = {"captured": False, "error": "the head was not at the planned snapshot position (x 61.3, y 110)"}
        self.daemon = FakeDaemon(scans, blocks, capture_answers={(3, 1): (409, refusal)})
        octo = self.run_print(self.daemon.url)
        self.assertIsNone(first_difference(printed_by(octo), expected_stream(self.gcode, scans, blocks)))
        captures = [(r["json"]["layer"], r["json"]["step"]) for r in self.daemon.requested("POST", "/capture")]
        self.assertEqual(captures, [(-1, 0), (-1, 1), (-1, 2), (3, 0), (3, 1), (3, 2)])
        # Each capture carries what M114 reported: the step's planned position.
        for request in self.daemon.requested("POST", "/capture"):
            snapshot = blocks[request["json"]["layer"]]["steps"][request["json"]["step"]]["snapshot"]
            self.assertEqual([request["json"][k] for k in "xyz"], [snapshot[k] for k in "xyz"])
        self.assertEqual([r["json"]["layer"] for r in self.daemon.requested("POST", "/scan_done")], [-1, 3])
        self.assertEqual([r["json"] for r in self.daemon.requested("POST", "/finish")], [{"state": "finished"}])
        # Both files went up, byte for byte, the G-code under its name and the model as <stem>.stl.
        self.assertEqual(self.daemon.uploads["demo_step.gcode"], read_bytes(self.gcode))
        self.assertEqual(self.daemon.uploads["demo_step.stl"], read_bytes(demo_path("demo_step.stl")))
        create = self.daemon.requested("POST", "/bridge/jobs")[0]["json"]
        self.assertEqual(create["file"], "demo_step.gcode")
        self.assertEqual(create["model"], "demo_step.stl")
        self.assertEqual(create["host"], "OctoPrint " + standin.OCTOPRINT_VERSION)
        self.assert_hold_always_released(octo)
        self.assert_log(octo, r"layer 3 step 1: capture refused \(the head was not at the planned snapshot position")
        self.assert_log(octo, r"layer 3: 2 of 3 steps captured, 1 refused")

    def test_scan_done_pause_after_hold_released(self):
        scans, blocks = fake_plan(self.gcode)
        self.daemon = FakeDaemon(scans, blocks, scan_done_answers={3: {"action": "pause", "message": "defect"}})
        options = {"daemon_url": self.daemon.url, "api_key": API_KEY, "http_timeout_s": 2.0}
        octo = standin.OctoPrintStandIn(self.uploads, options, echo_log=ARGS.verbose)
        firmware = standin.FakeFirmware()
        link = standin.FakeFirmwareLink(octo.comm, firmware)
        octo.start_print("demo_step.gcode", link)
        self.assertTrue(wait_for(lambda: octo.comm.state == "Paused", 10.0), "the print was not paused")
        self.assertTrue(octo.settle(5.0))
        pauses = octo.printer.called("pause_print")
        self.assertEqual(len(pauses), 1)
        self.assertEqual(pauses[0][2], 0, "pause_print was called while the job was still on hold")
        self.assertGreaterEqual(pauses[0][0], octo.printer.hold_history[-1][0])
        # The block's finish and the taken line went out before the pause; the file did not run to its end.
        want = expected_stream(self.gcode, scans, blocks)
        sent_so_far = list(printed_by(octo))
        self.assertEqual(sent_so_far, want[:len(sent_so_far)])
        before = len([n for n, _ in file_commands(self.gcode) if n < scans[1]["before_line"]])
        after_block = before + len(block_commands(blocks[-1])) + len(block_commands(blocks[3])) + 1
        self.assertGreaterEqual(len(sent_so_far), after_block, "the taken line was not sent before the pause")
        self.assertLess(len(sent_so_far), len(want) - 100, "the pause came too late")
        octo.printer.resume_print()
        self.assertTrue(link.wait(10.0))
        self.assertTrue(octo.settle(5.0))
        self.assertEqual(printed_by(octo), want)
        self.assertEqual(octo.events.names(), ["PrintStarted", "PrintPaused", "PrintResumed", "PrintDone"])
        self.assert_hold_always_released(octo)
        self.assert_log(octo, r"the daemon asks to pause the print: defect")

    def test_scan_done_stop_cancels_after_hold_released(self):
        scans, blocks = fake_plan(self.gcode)
        self.daemon = FakeDaemon(scans, blocks, scan_done_answers={3: {"action": "stop", "message": "detached"}})
        octo = self.run_print(self.daemon.url)
        cancels = octo.printer.called("cancel_print")
        self.assertEqual(len(cancels), 1)
        self.assertEqual(cancels[0][2], 0, "cancel_print was called while the job was still on hold")
        self.assertIn("PrintCancelled", octo.events.names())
        self.assertEqual([r["json"] for r in self.daemon.requested("POST", "/finish")], [{"state": "cancelled"}])
        self.assert_hold_always_released(octo)

    def test_no_position_report(self):
        scans, blocks = fake_plan(self.gcode)
        self.daemon = FakeDaemon(scans, blocks)
        octo = self.run_print(self.daemon.url, firmware=standin.FakeFirmware(report_position=False),
                              position_timeout_s=0.3)
        # The reference's first step, its finish, the file; no capture, and no later scan.
        want = expected_stream(self.gcode, scans[:1], blocks, partial={-1: 1})
        self.assertIsNone(first_difference(printed_by(octo), want))
        self.assertEqual(self.daemon.requested("POST", "/capture"), [])
        self.assertEqual(self.daemon.requested("GET", "/scans/3"), [])
        self.assertEqual([r["json"] for r in self.daemon.requested("POST", "/finish")], [{"state": "finished"}])
        self.assert_hold_always_released(octo)
        self.assert_log(octo, r"reference step 0: no M114 position report within 0\.3 s; printing without scans")


# ---------------------------------------------------------------------------------------------------------------


class RealPrintTest(unittest.TestCase):
    """printcore + `layerscan virtual-printer` + `layerscan serve`; only OctoPrint is a stand-in."""

    def setUp(self):
        if not ARGS.layerscan:
            raise unittest.SkipTest("no --layerscan executable given")
        try:
            import printrun.printcore  # noqa: F401
        except ImportError as error:
            raise unittest.SkipTest("printrun is not importable ({}); install Debian's printrun".format(error))
        self.folder = tempfile.mkdtemp(prefix="layerscan-plugin-real-")
        self.processes = []

    def tearDown(self):
        for process, _ in reversed(self.processes):
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
                try:
                    process.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()
        if hasattr(self, "folder"):
            shutil.rmtree(self.folder, ignore_errors=True)

    def spawn(self, name, command, **kwargs):
        log_path = os.path.join(self.folder, name + ".log")
        with open(log_path, "w") as log:
            process = subprocess.Popen(command, stderr=log, **kwargs)
        self.processes.append((process, log_path))
        return process, log_path

    def log_tail(self):
        text = []
        for _, log_path in self.processes:
            with open(log_path) as log:
                lines = log.read().splitlines()
            text.append("--- {} (last lines)\n{}".format(os.path.basename(log_path), "\n".join(lines[-15:])))
        return "\n".join(text)

    def read_lines(self, process, count, timeout_s):
        """The first ``count`` lines of the process's stdout (read on a thread: a buffered pipe and select do not
        mix)."""
        lines = queue.Queue()

        def reader():
            for line in process.stdout:
                lines.put(line.strip())

        threading.Thread(target=reader, daemon=True).start()
        got, deadline = [], time.monotonic() + timeout_s
        while len(got) < count:
            try:
                got.append(lines.get(timeout=max(0.01, deadline - time.monotonic())))
            except queue.Empty:
                break
        return got

    def get_json(self, url):
        with urllib.request.urlopen(url, timeout=10) as answer:
            return json.loads(answer.read().decode("utf-8"))

    def test_print_with_scans(self):
        config = os.path.join(ARGS.source, "configs", "ender3-virtual.json")
        uploads = os.path.join(self.folder, "uploads")
        os.makedirs(uploads)
        for name in ("demo_step.gcode", "demo_step.stl"):
            shutil.copy(demo_path(name), uploads)
        gcode = os.path.join(uploads, "demo_step.gcode")
        pty = os.path.join(self.folder, "printer")
        executed_log = os.path.join(self.folder, "executed.jsonl")
        capture_log = os.path.join(self.folder, "captures.jsonl")
        started = time.monotonic()

        printer, _ = self.spawn("virtual-printer", [
            ARGS.layerscan, "virtual-printer", "--pty", pty, "--config", config, "--snapshot-port", "0",
            "--executed-log", executed_log, "--capture-log", capture_log, "--speedup", "400"],
            stdout=subprocess.PIPE, text=True)
        announced = self.read_lines(printer, 2, 15.0)
        self.assertEqual(len(announced), 2, "virtual-printer printed {!r}\n{}".format(announced, self.log_tail()))
        self.assertEqual(announced[0], pty)
        camera = announced[1]
        self.assertTrue(camera.startswith("http://127.0.0.1:"), camera)

        daemon, daemon_log = self.spawn("serve", [
            ARGS.layerscan, "serve", "--camera", camera, "--config", config, "--http-port", "0", "--api-key", API_KEY,
            "--data", os.path.join(self.folder, "data")], stdout=subprocess.DEVNULL)
        port = []

        def daemon_port():
            match = re.search(r"layerscan serve: http://127\.0\.0\.1:(\d+)/", open(daemon_log).read())
            if match:
                port.append(int(match.group(1)))
            return bool(match) or daemon.poll() is not None

        wait_for(daemon_port, 20.0, 0.05)
        self.assertTrue(port, "layerscan serve did not log its port\n" + self.log_tail())
        url = "http://127.0.0.1:{}".format(port[0])

        # The daemon's blocks as the plugin received them (compared with a fresh GET after the print too).
        blocks, captures = {}, []
        original_block, original_capture = bridge.DaemonClient.scan_block, bridge.DaemonClient.capture

        def recording_block(client, job_id, layer):
            block = original_block(client, job_id, layer)
            blocks[int(layer)] = block
            return block

        def recording_capture(client, job_id, layer, step, position):
            try:
                answer = original_capture(client, job_id, layer, step, position)
            except bridge.DaemonError as error:
                captures.append((layer, step, error.status, str(error)))
                raise
            captures.append((layer, step, 200, answer))
            return answer

        bridge.DaemonClient.scan_block, bridge.DaemonClient.capture = recording_block, recording_capture
        link = None
        try:
            octo = standin.OctoPrintStandIn(uploads, {
                "daemon_url": url, "api_key": API_KEY, "scan": ARGS.scan, "on_defect": "continue",
                "http_timeout_s": 10.0, "position_timeout_s": 20.0}, echo_log=ARGS.verbose)
            link = standin.PrintcoreLink(octo.comm, pty)
            self.assertTrue(link.wait_online(15.0), "printcore never saw the virtual printer come online")
            octo.start_print("demo_step.gcode", link)
            finished = link.wait(ARGS.timeout)
            self.assertTrue(finished, "the print did not finish within {} s (comm {}, hold {})\n{}".format(
                ARGS.timeout, octo.comm.state, octo.printer.hold_count, self.log_tail()))
            self.assertTrue(octo.settle(20.0), "the plugin's threads did not end")
            # printcore stops "printing" once the last line is sent; wait for the firmware to run it.
            count = [-1, time.monotonic()]

            def quiet():
                now = len(read_jsonl(executed_log))
                if now != count[0]:
                    count[0], count[1] = now, time.monotonic()
                return time.monotonic() - count[1] > 0.5

            wait_for(quiet, 10.0, 0.1)
        finally:
            bridge.DaemonClient.scan_block, bridge.DaemonClient.capture = original_block, original_capture
            if link is not None:
                link.close()
        elapsed = time.monotonic() - started

        self.assertEqual(link.errors, [], "printcore reported errors")
        self.assertEqual(octo.comm.state, "Operational")
        self.assertEqual(octo.events.names(), ["PrintStarted", "PrintDone"])
        self.assertEqual(octo.printer.hold_count, 0, "the job was left on hold")
        self.assertEqual(octo.printer.unbalanced_releases, 0)
        self.assertEqual(octo.comm.hook_errors, [])
        warnings = [r.getMessage() for r in octo.log.records if r.levelname in ("WARNING", "ERROR")]
        self.assertEqual(warnings, [], "the plugin warned")

        created = octo.bridge().created_job
        self.assertIsNotNone(created, "no bridge job was created\n" + self.log_tail())
        job_id = created["id"]
        planned = created["scans"]
        layers_planned = [scan["layer"] for scan in planned]
        self.assertIn(-1, layers_planned, "no reference scan planned")
        self.assertGreater(len(layers_planned), 2)
        self.assertEqual(sorted(blocks), sorted(layers_planned), "the plugin did not fetch every planned block")
        refused = [c for c in captures if c[2] != 200 or not c[3].get("captured")]
        self.assertEqual(refused, [], "captures refused on a clean print")
        for scan in planned:
            self.assertEqual(len([c for c in captures if c[0] == scan["layer"]]), len(blocks[scan["layer"]]["steps"]))
            if scan.get("steps") is not None:
                self.assertEqual(scan["steps"], len(blocks[scan["layer"]]["steps"]))

        # The executed log: exactly the file's commands plus the daemon's blocks, in order.
        # On the printer's side: the file with every block before its planned line (and the M400 OctoPrint's
        # _get_next_from_job adds after the file), each frame at its step's position, at rest.
        executed_entries = read_jsonl(executed_log)
        self.assertIsNone(scan_placement.check_stream(executed_entries, gcode, blocks, trailing=["M400"]))
        self.assertEqual(scan_placement.check_captures(executed_entries, read_jsonl(capture_log), blocks), [])
        executed = without_host_commands([e["command"] for e in executed_entries if e["line"] is not None])

        # The report: every planned layer scanned with coverage, the reference taken, no defect.
        report = self.get_json("{}/api/layerscan/jobs/{}".format(url, urllib.request.quote(str(job_id), safe="")))
        self.assertEqual(report.get("state"), "finished", report.get("message"))
        by_index = {layer["index"]: layer for layer in report["layers"]}
        for layer in layers_planned:
            if layer < 0:
                continue
            self.assertIn(layer, by_index, "layer {} missing from the report".format(layer))
            self.assertTrue(by_index[layer]["scanned"], "layer {}: {}".format(layer, by_index[layer].get(
                "unscanned_reason")))
            self.assertGreater(by_index[layer]["coverage"], 0.5, "layer {}".format(layer))
        scanned = sorted(index for index, layer in by_index.items() if layer.get("scanned"))
        self.assertEqual(scanned, sorted(layer for layer in layers_planned if layer >= 0))
        self.assertEqual(report.get("defect_count"), 0, report.get("defects_by_type"))
        with urllib.request.urlopen("{}/api/layerscan/jobs/{}/reference.json".format(
                url, urllib.request.quote(str(job_id), safe="")), timeout=10) as answer:
            self.assertEqual(answer.status, 200)
            self.assertGreater(len(answer.read()), 0)
        # The job folder keeps the plan the host ran (what real_octoprint.py checks against).
        kept = self.get_json("{}/api/layerscan/jobs/{}/scan_blocks.json".format(
            url, urllib.request.quote(str(job_id), safe="")))
        self.assertEqual({block["layer"]: block for block in kept["blocks"]}, blocks)
        steps = sum(len(block["steps"]) for block in blocks.values())
        print("\n    real print: {} commands executed, {} scans (layer@before_line: {}; last command on line {}), "
              "{} steps captured, longest hold {:.1f} s, {:.1f} s".format(
                  len(executed), len(blocks), ", ".join("{}@{}".format("ref" if scan["layer"] < 0 else scan["layer"],
                                                                       scan["before_line"]) for scan in planned),
                  file_commands(gcode)[-1][0], steps, octo.printer.hold_seconds(), elapsed), file=sys.stderr)


def read_jsonl(path):
    if not os.path.exists(path):
        return []
    with open(path) as log:
        return [json.loads(line) for line in log if line.endswith("\n")]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], add_help=False)
    parser.add_argument("--layerscan", help="the layerscan executable (without it the real print is skipped)")
    parser.add_argument("--source", default=ARGS.source, help="the layerscan checkout (daemon/demo, configs)")
    parser.add_argument("--scan", default=ARGS.scan, help="the job's scan schedule (default: every 5th layer)")
    parser.add_argument("--timeout", type=float, default=ARGS.timeout, help="seconds allowed for the real print")
    parser.add_argument("--verbose", action="store_true", help="echo the plugin's log")
    known, rest = parser.parse_known_args()
    ARGS.__dict__.update(vars(known))
    if ARGS.layerscan:
        ARGS.layerscan = os.path.abspath(ARGS.layerscan)
    program = unittest.main(argv=[sys.argv[0]] + rest, exit=False, verbosity=2)
    result = program.result
    if not result.wasSuccessful():
        return 1
    if any(isinstance(test, RealPrintTest) for test, _ in result.skipped):
        print("skipped: the real print ({})".format("; ".join(r for t, r in result.skipped
                                                               if isinstance(t, RealPrintTest))))
        return SKIP
    return 0


if __name__ == "__main__":
    sys.exit(main())
