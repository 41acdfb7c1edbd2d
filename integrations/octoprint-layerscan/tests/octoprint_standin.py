"""A stand-in for the OctoPrint pieces the plugin uses, derived from OctoPrint 1.10.3's source (read it in a fetched
tree: ``src/octoprint/util/comm.py``, ``src/octoprint/printer/standard.py``, ``src/octoprint/filemanager/__init__.py``).
CI cannot run OctoPrint; ``real_octoprint.sh`` runs the plugin in the real one where a source tree is at hand.

What it models, each after the OctoPrint function named:

- ``octoprint.plugin`` with ``SettingsPlugin``, ``EventHandlerPlugin``, ``StartupPlugin`` (injected in sys.modules),
  the plugin's ``_settings`` (``get``, ``get_boolean``, ``get_float``, ``get_int``), ``_printer``,
  ``_file_manager.path_on_disk``, ``_logger``; loading through ``__plugin_load__`` / ``__plugin_hooks__``; the
  ``octoprint.filemanager.extension_tree`` hook merged as ``full_extension_tree()`` does, to decide uploads.
- ``Printer``: ``set_job_on_hold`` (counted, ``MachineCom.set_job_on_hold``), ``commands(list, tags=set)``
  (``Printer.commands``: each through ``MachineCom.sendCommand``), ``pause_print``, ``resume_print``,
  ``cancel_print``.
- Events dispatched on their own thread, in order, after the fact (``PrintStarted`` may reach the plugin after the
  first lines were queued, as in OctoPrint).
- ``FileReader`` (``PrintingGcodeFileInformation.start`` / ``getNext``): lines split on ``\\r``, ``\\n``,
  ``\\r\\n``; ``fileline:N`` counts **commands** (blank and comment-only lines are read and not counted);
  ``filepos:P`` is the byte position after the line.
- ``Comm`` (``MachineCom``): ``sendCommand`` (job queue, command queue while printing and not on hold, else the
  send queue at once), ``_continue_sending`` (command queue, then nothing more while on hold, then job queue, then
  the file), ``_send_from_job`` (a suppressed file command makes it read the next unless now on hold), the end of
  the file (``_get_next_from_job``: ``M400`` as part of the job, then ``PrintDone``), the queuing hooks
  (``_process_command_phase``: None unchanged, ``(None,)`` suppressed, strings/tuples/lists replace), and the
  commands OctoPrint adds on its own: ``M105`` temperature polls (``_poll_temperature``, not during long-running
  commands), ``M113 S2`` the first time the printer says ``busy:`` (``_monitor``'s busy-protocol handling).
- Two links under ``Comm``: ``PrintcoreLink`` sends through Printrun's ``printcore`` (numbered, checksummed, one
  line in flight, resends) to a real serial port; ``FakeFirmwareLink`` answers in-process (for cases that need no
  printer: ``ok`` to everything, M114 reports the tracked position, ``echo:busy:`` on M400 if asked).
"""
import collections
import logging
import os
import queue
import re
import sys
import threading
import time
import types

HERE = os.path.dirname(os.path.abspath(__file__))
PLUGIN_ROOT = os.path.dirname(HERE)
OCTOPRINT_VERSION = "1.10.2"


# ---------------------------------------------------------------------------------------------------------------
# The octoprint modules the plugin imports.


def install_fake_octoprint():
    if "octoprint.plugin" in sys.modules and getattr(sys.modules["octoprint"], "IS_STANDIN", False):
        return
    octoprint = types.ModuleType("octoprint")
    octoprint.__path__ = []
    octoprint.__version__ = OCTOPRINT_VERSION
    octoprint.IS_STANDIN = True
    plugin = types.ModuleType("octoprint.plugin")

    class Plugin(object):
        pass

    class SettingsPlugin(Plugin):
        def get_settings_defaults(self):
            return {}

    class EventHandlerPlugin(Plugin):
        def on_event(self, event, payload):
            pass

    class StartupPlugin(Plugin):
        def on_startup(self, host, port):
            pass

        def on_after_startup(self):
            pass

    plugin.Plugin = Plugin
    plugin.SettingsPlugin = SettingsPlugin
    plugin.EventHandlerPlugin = EventHandlerPlugin
    plugin.StartupPlugin = StartupPlugin
    octoprint.plugin = plugin
    sys.modules["octoprint"] = octoprint
    sys.modules["octoprint.plugin"] = plugin


def load_plugin():
    """Imports octoprint_layerscan as OctoPrint's plugin manager does; returns (module, implementation, hooks)."""
    install_fake_octoprint()
    if PLUGIN_ROOT not in sys.path:
        sys.path.insert(0, PLUGIN_ROOT)
    import importlib
    module = importlib.import_module("octoprint_layerscan")
    if hasattr(module, "__plugin_load__"):
        module.__plugin_load__()
    return module, module.__plugin_implementation__, dict(getattr(module, "__plugin_hooks__", {}))


# ---------------------------------------------------------------------------------------------------------------
# Settings, files, events.


class Settings(object):
    """The plugin's ``_settings`` (``octoprint.plugin.PluginSettings``): defaults overlaid by the user's values."""

    def __init__(self, defaults, overrides=None):
        self._values = dict(defaults)
        self._values.update(overrides or {})

    def get(self, path, merged=False):
        return self._values.get(path[0])

    def get_boolean(self, path):
        value = self.get(path)
        if isinstance(value, str):
            return value.lower() in ("true", "yes", "y", "1", "on")
        return bool(value)

    def get_float(self, path):
        value = self.get(path)
        return None if value is None else float(value)

    def get_int(self, path):
        value = self.get(path)
        return None if value is None else int(value)

    def set(self, path, value):
        self._values[path[0]] = value


class FileManager(object):
    """``octoprint.filemanager``: ``path_on_disk`` and the upload check of ``full_extension_tree()`` (machinecode
    gcode/gco/g, merged with every ``octoprint.filemanager.extension_tree`` hook's tree)."""

    def __init__(self, uploads_dir, extension_tree_hooks=()):
        self.uploads_dir = uploads_dir
        self._extension_tree_hooks = list(extension_tree_hooks)

    def full_extension_tree(self):
        tree = {"machinecode": {"gcode": ["gcode", "gco", "g"]}}
        for hook in self._extension_tree_hooks:
            result = hook()
            if isinstance(result, dict):
                _merge_tree(tree, result)
        return tree

    def accepts(self, filename):
        """What ``/api/files/local`` checks (``octoprint.filemanager.valid_file_type``): otherwise 415."""
        extension = filename.rsplit(".", 1)[-1].lower() if "." in filename else ""

        def leaves(tree):
            for value in tree.values():
                if isinstance(value, dict):
                    yield from leaves(value)
                else:
                    yield value

        return any(extension in [e.lower() for e in leaf] for leaf in leaves(self.full_extension_tree()))

    def path_on_disk(self, origin, path):
        if origin != "local":
            raise RuntimeError("path_on_disk: only local files have a path on disk, not " + origin)
        return os.path.join(self.uploads_dir, path)


def _merge_tree(into, other):
    """``octoprint.util.dict_merge`` with ``full_extension_tree``'s leaf merger (lists of extensions append)."""
    for key, value in other.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge_tree(into[key], value)
        elif isinstance(value, list) and isinstance(into.get(key), list):
            into[key] = into[key] + value
        else:
            into[key] = value


class EventBus(object):
    """OctoPrint's event manager: fire() returns at once, subscribers are called on one thread, in order."""

    def __init__(self, subscriber):
        self._subscriber = subscriber
        self._queue = queue.Queue()
        self.fired = []
        self._thread = threading.Thread(target=self._run, name="standin-events", daemon=True)
        self._thread.start()

    def fire(self, event, payload=None):
        self.fired.append((time.monotonic(), event, payload))
        self._queue.put((event, payload))

    def _run(self):
        while True:
            event, payload = self._queue.get()
            try:
                self._subscriber(event, payload)
            except Exception:
                logging.getLogger("standin").exception("on_event(%s) raised", event)
            finally:
                self._queue.task_done()

    def drain(self, timeout_s=10.0):
        deadline = time.monotonic() + timeout_s
        while self._queue.unfinished_tasks and time.monotonic() < deadline:
            time.sleep(0.01)
        return not self._queue.unfinished_tasks

    def names(self):
        return [event for _, event, _ in self.fired]


# ---------------------------------------------------------------------------------------------------------------
# Printer and its send loop.


class Printer(object):
    """The plugin's ``_printer`` (``octoprint.printer.PrinterInterface``), the calls the plugin makes."""

    def __init__(self):
        self.comm = None
        self.calls = []  # (time, name, hold count at the call)
        self.hold_history = []  # (time, value, count after)
        self._hold_count = 0
        self.max_hold_count = 0
        self.unbalanced_releases = 0

    @property
    def hold_count(self):
        return self._hold_count

    def set_job_on_hold(self, value, blocking=True):
        """``MachineCom.set_job_on_hold``: a counted hold (``CountedEvent``); the last release continues sending."""
        with self.comm.lock:
            if value:
                self._hold_count += 1
            elif self._hold_count > 0:
                self._hold_count -= 1
            else:
                self.unbalanced_releases += 1
            self.max_hold_count = max(self.max_hold_count, self._hold_count)
            self.hold_history.append((time.monotonic(), bool(value), self._hold_count))
            self.comm.wake()
        return True

    def commands(self, commands, tags=None, force=False, *args, **kwargs):
        """``Printer.commands`` (octoprint/printer/standard.py): adds trigger:printer.commands to the caller's
        tags and hands each command to ``MachineCom.sendCommand``."""
        if not isinstance(commands, (list, tuple)):
            commands = [commands]
        if tags is None:
            tags = set()
        tags |= {"trigger:printer.commands"}
        self.calls.append((time.monotonic(), "commands", self._hold_count))
        for command in commands:
            self.comm.sendCommand(command, tags=tags, force=force)

    def pause_print(self, *args, **kwargs):
        self.calls.append((time.monotonic(), "pause_print", self._hold_count))
        self.comm.pause()

    def resume_print(self, *args, **kwargs):
        self.calls.append((time.monotonic(), "resume_print", self._hold_count))
        self.comm.resume()

    def cancel_print(self, *args, **kwargs):
        self.calls.append((time.monotonic(), "cancel_print", self._hold_count))
        self.comm.cancel()

    def called(self, name):
        return [call for call in self.calls if call[1] == name]

    def hold_seconds(self):
        """The longest time the job stayed on hold."""
        longest, since = 0.0, None
        for moment, _, count in self.hold_history:
            if count > 0 and since is None:
                since = moment
            elif count == 0 and since is not None:
                longest, since = max(longest, moment - since), None
        return longest


def strip_comment(line):
    """``strip_comment`` in octoprint/util/comm.py: everything before the first unescaped ``;`` (not stripped)."""
    if ";" not in line:
        return line
    escaped = False
    result = []
    for char in line:
        if char == ";" and not escaped:
            break
        result.append(char)
        escaped = (char == "\\") and not escaped
    return "".join(result)


def process_gcode_line(line):
    """``process_gcode_line`` in octoprint/util/comm.py (no temperature offsets): None for nothing left."""
    line = strip_comment(line).strip()
    return line or None


_GCODE = re.compile(r"^\s*([GMT])(\d+)(?:\.(\d+))?", re.IGNORECASE)

# settings.py's default serial.longRunningCommands: no temperature poll while one of them runs.
LONG_RUNNING_COMMANDS = ("G4", "G28", "G29", "G30", "G32", "M400", "M226", "M600")


def gcode_of(command):
    match = _GCODE.match(command)
    return (match.group(1).upper() + match.group(2)) if match else None


class FileReader(object):
    """``PrintingGcodeFileInformation`` (octoprint/util/comm.py): ``start()`` opens the file with
    encoding utf-8-sig, errors replace, newline "" (``\r``, ``\n`` and ``\r\n`` end a line) and starts the position
    after a BOM; ``getNext()`` reads lines until one has a command after ``process_gcode_line``, adds every line's
    ``len(line.encode("utf-8"))`` to the position and counts only the commands (``_read_lines``)."""

    def __init__(self, path):
        with open(path, "rb") as probe:
            self.pos = 3 if probe.read(3) == b"\xef\xbb\xbf" else 0
        self._handle = open(path, encoding="utf-8-sig", errors="replace", newline="")
        self.read_lines = 0

    def get_next(self):
        """(command, pos, lineno), or (None, None, None) at the end of the file."""
        while True:
            if self._handle is None:
                return None, None, None
            line = self._handle.readline()
            self.pos += len(line.encode("utf-8"))
            if not line:
                self.close()
            processed = process_gcode_line(line)
            if processed is not None:
                self.read_lines += 1
                return processed, self.pos, self.read_lines

    def close(self):
        if self._handle is not None:
            self._handle.close()
            self._handle = None


class Comm(object):
    """``MachineCom``'s send side while printing a local file (octoprint/util/comm.py, 1.10.3); each method names
    the one it follows. The link calls ``next_command()`` when the printer is clear to send (after its ``ok``)."""

    def __init__(self, printer, events, queuing_hooks, received_hooks, temperature_interval_s=None,
                 busy_protocol=True):
        self.lock = threading.RLock()
        self._condition = threading.Condition(self.lock)
        self._printer = printer
        self._events = events
        self._queuing_hooks = list(queuing_hooks)
        self._received_hooks = list(received_hooks)
        self._send_queue = collections.deque()  # _send_queue: through the queuing hooks, sent in order
        self._command_queue = collections.deque()  # _command_queue: sendCommand while printing, not on hold
        self._job_queue = collections.deque()  # _job_queue: part_of_job commands (the M400 at the end)
        self._file = None
        self._payload = None
        self._finalize_pending = False
        self._busy_protocol = busy_protocol
        self._busy_protocol_detected = False
        self._long_running_command = False
        self.state = "Operational"
        self.sent = []  # (tags, command) in the order handed to the link
        self.received = []
        self.hook_errors = []
        self._poller = None
        if temperature_interval_s:
            self._poller = threading.Thread(target=self._poll_temperature_loop, args=(temperature_interval_s,),
                                            name="standin-temperature-poll", daemon=True)
            self._poller.start()

    # sending

    def sendCommand(self, cmd, cmd_type=None, part_of_job=False, tags=None, force=False):
        """``MachineCom.sendCommand``: part_of_job into the job queue; while printing and not on hold into the
        command queue (one entry per cmd_type, ``TypeAlreadyInQueue``); else straight through ``_sendCommand``."""
        with self._condition:
            if cmd is not _FINALIZE:
                cmd = process_gcode_line(cmd)
                if not cmd:
                    return False
            tags = set(tags or ())
            if part_of_job:
                self._job_queue.append((cmd, cmd_type, tags | {"source:job"}))
                result = True
            elif self.state == "Printing" and self._printer.hold_count == 0 and not force:
                if cmd_type is not None and any(entry[1] == cmd_type for entry in self._command_queue):
                    return False
                self._command_queue.append((cmd, cmd_type, tags))
                result = True
            else:
                result = self._send_command(cmd, cmd_type, tags)
            self._condition.notify_all()
            return result

    def _send_command(self, cmd, cmd_type, tags):
        """``MachineCom._sendCommand``: the queuing phase's hooks, then into the send queue."""
        if cmd is _FINALIZE:
            self._send_queue.append((tags, cmd))
            return True
        produced = self._through_queuing_hooks(cmd, cmd_type, tags)
        for command, item_tags in produced:
            self._send_queue.append((item_tags, command))
        return bool(produced)

    def next_command(self, poll_s=0.02):
        """``_send_loop`` + ``_continue_sending``: the next command for the printer; None when the print is over."""
        with self._condition:
            while True:
                if self._send_queue:
                    tags, command = self._send_queue.popleft()
                    if command is _FINALIZE:  # SendQueueMarker(finalize) of _get_next_from_job
                        self.state = "Operational"
                        self._finalize_pending = False
                        continue
                    self.sent.append((tags, command))
                    self._long_running_command = gcode_of(command) in LONG_RUNNING_COMMANDS
                    return command
                if self.state in ("Cancelled", "Operational") and not self._finalize_pending:
                    return None
                if self._command_queue:
                    self._send_command(*self._command_queue.popleft())
                    continue
                if self._printer.hold_count > 0 or self.state == "Paused":
                    self._condition.wait(poll_s)  # job_on_hold: neither the job queue nor the file
                    continue
                if self._job_queue:
                    self._send_command(*self._job_queue.popleft())
                    continue
                if self._file is not None and self.state == "Printing":
                    self._send_from_job()
                    continue
                self._condition.wait(poll_s)

    def _send_from_job(self):
        """``_send_from_job``: the next file command, tagged source:file, filepos, fileline; a command the hooks
        suppressed makes it read the next one unless the job went on hold meanwhile; at the end of the file
        ``_get_next_from_job`` queues M400 as part of the job, PrintDone fires, and a finalize marker follows."""
        while self.state == "Printing" and self._printer.hold_count == 0:
            line, pos, lineno = self._file.get_next()
            if line is None:
                self._file = None
                self.state = "Finishing"
                self._finalize_pending = True
                self.sendCommand("M400", part_of_job=True)
                self._events.fire("PrintDone", dict(self._payload, time=0.0))
                self.sendCommand(_FINALIZE, part_of_job=True)
                return
            tags = {"source:file", "filepos:{}".format(pos), "fileline:{}".format(lineno)}
            if self._send_command(line, None, tags):
                return

    def start_print(self, path_on_disk, payload):
        with self.lock:
            self._file = FileReader(path_on_disk)
            self._payload = payload
            self.state = "Printing"
        self._events.fire("PrintStarted", payload)

    def wake(self):
        with self._condition:
            self._condition.notify_all()

    def pause(self):
        with self._condition:
            if self.state == "Printing":
                self.state = "Paused"
                self._events.fire("PrintPaused", self._payload)

    def resume(self):
        with self._condition:
            if self.state == "Paused":
                self.state = "Printing"
                self._events.fire("PrintResumed", self._payload)
                self._condition.notify_all()

    def cancel(self):
        with self._condition:
            if self.state in ("Printing", "Paused"):
                self.state = "Cancelled"
                if self._file is not None:
                    self._file.close()
                    self._file = None
                self._events.fire("PrintCancelled", dict(self._payload, time=0.0))
                self._condition.notify_all()

    def close(self):
        with self._condition:
            self._poller = None
            self._condition.notify_all()

    def _poll_temperature_loop(self, interval_s):
        """``_poll_temperature`` on its RepeatedTimer: M105 (cmd_type temperature_poll), not while a long-running
        command is outstanding."""
        while self._poller is not None:
            time.sleep(interval_s)
            with self._condition:
                if self.state in ("Printing", "Paused", "Finishing") and not self._long_running_command:
                    self.sendCommand("M105", cmd_type="temperature_poll", tags={"trigger:comm.poll_temperature"})

    def _through_queuing_hooks(self, command, cmd_type, tags):
        """``_process_command_phase("queuing", ...)``; returns [(command, tags)]."""
        items = [(command, cmd_type, tags)]
        for hook in self._queuing_hooks:
            produced = []
            for cmd, item_type, item_tags in items:
                match = _GCODE.match(cmd)
                gcode = (match.group(1).upper() + match.group(2)) if match else None
                subcode = match.group(3) if match else None
                try:
                    result = hook(self, "queuing", cmd, item_type, gcode, subcode=subcode, tags=item_tags)
                except Exception as error:  # OctoPrint logs a failing hook and sends the command unchanged
                    self.hook_errors.append(repr(error))
                    logging.getLogger("standin").exception("queuing hook raised")
                    result = None
                produced.extend(_normalise_hook_result(result, cmd, item_type, item_tags))
            items = produced
        return [(cmd, item_tags) for cmd, _, item_tags in items]

    # received lines

    def receive(self, line):
        """``_readline`` hands every line to the received hooks; ``_monitor``'s busy-protocol handling sends
        ``M113 S<communicationBusy - 1>`` (S2) the first time the printer says ``busy:``."""
        line = line.rstrip("\r\n")
        self.received.append(line)
        for hook in self._received_hooks:
            try:
                result = hook(self, line)
            except Exception as error:
                self.hook_errors.append(repr(error))
                logging.getLogger("standin").exception("received hook raised")
                continue
            if result is not None:
                line = result
        if (line.startswith("echo:busy:") or line.startswith("busy:")) and self._busy_protocol and \
                not self._busy_protocol_detected:
            self._busy_protocol_detected = True
            self.sendCommand("M113 S2", tags={"trigger:comm.set_busy_protocol_interval"})
        if line.startswith("ok"):
            self._long_running_command = False


_FINALIZE = object()  # SendQueueMarker(finalize): back to Operational once everything before it is sent


def _normalise_hook_result(result, cmd, cmd_type, tags):
    """OctoPrint's handling of a queuing hook's return value (octoprint.util.comm._process_command_phase)."""
    if result is None:
        return [(cmd, cmd_type, tags)]
    if isinstance(result, str):
        return [(result, cmd_type, tags)]
    if isinstance(result, tuple):
        result = [result]
    items = []
    for entry in result:
        if isinstance(entry, str):
            items.append((entry, cmd_type, tags))
        elif isinstance(entry, tuple):
            if not entry or entry[0] is None:
                continue  # suppressed
            items.append((entry[0], entry[1] if len(entry) > 1 else cmd_type,
                          set(entry[2]) if len(entry) > 2 and entry[2] else tags))
    return items


# ---------------------------------------------------------------------------------------------------------------
# Links to a printer.


class FakeFirmware(object):
    """In-process answers for cases without a printer: ``ok`` to everything; M114 reports the position the
    commands so far lead to (G90/G91, M82/M83, G92, G28, G0/G1); with ``busy``, M400 first answers
    ``echo:busy: processing`` (Marlin's host keepalive while it waits)."""

    def __init__(self, report_position=True, busy=False):
        self.report_position = report_position
        self.busy = busy
        self.position = {"X": 0.0, "Y": 0.0, "Z": 0.0, "E": 0.0}
        self.relative = False
        self.relative_e = False
        self.executed = []

    def execute(self, command):
        self.executed.append(command)
        words = command.split()
        code = words[0].upper() if words else ""
        values = {}
        for word in words[1:]:
            try:
                values[word[0].upper()] = float(word[1:])
            except (ValueError, IndexError):
                pass
        if code == "G90":
            self.relative = False
        elif code == "G91":
            self.relative = True
        elif code == "M82":
            self.relative_e = False
        elif code == "M83":
            self.relative_e = True
        elif code == "G28":
            for axis in "XYZ":
                self.position[axis] = 0.0
        elif code == "G92":
            for axis, value in values.items():
                if axis in self.position:
                    self.position[axis] = value
        elif code in ("G0", "G1"):
            for axis, value in values.items():
                if axis not in self.position:
                    continue
                relative = self.relative_e if axis == "E" else self.relative
                self.position[axis] = self.position[axis] + value if relative else value
        elif code == "M400" and self.busy:
            return ["echo:busy: processing", "ok"]
        elif code == "M114" and self.report_position:
            p = self.position
            return ["X:{:.2f} Y:{:.2f} Z:{:.2f} E:{:.2f} Count X:0 Y:0 Z:0".format(p["X"], p["Y"], p["Z"], p["E"]),
                    "ok"]
        return ["ok"]


class FakeFirmwareLink(object):
    def __init__(self, comm, firmware):
        self.comm = comm
        self.firmware = firmware
        self.errors = []
        self._thread = None

    def start(self):
        self._thread = threading.Thread(target=self._run, name="standin-fake-link", daemon=True)
        self._thread.start()

    def _run(self):
        while True:
            command = self.comm.next_command()
            if command is None:
                return
            for line in self.firmware.execute(command):
                self.comm.receive(line)

    def wait(self, timeout_s):
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def close(self):
        pass


class _LiveQueue(object):
    """What printcore's print thread reads (its ``mainqueue``: has_index / idxs / all_layers), fed by Comm as
    printcore asks for the next line; has_index blocks while the job is on hold."""

    class Line(object):
        def __init__(self, raw):
            self.raw = raw

    def __init__(self, comm):
        self._comm = comm
        self._lines = []
        self.all_layers = [self._lines]
        self.lines = [None]  # printcore only checks that a print has lines

    def has_index(self, index):
        while index >= len(self._lines):
            command = self._comm.next_command()
            if command is None:
                return False
            self._lines.append(self.Line(command))
        return True

    def idxs(self, index):
        return 0, index


class PrintcoreLink(object):
    """Sends Comm's commands with Printrun's printcore to a serial port (our virtual printer's pty)."""

    def __init__(self, comm, port, baud=115200):
        from printrun.printcore import printcore
        self.comm = comm
        self.errors = []
        self.host = printcore()
        self.host.errorcb = self.errors.append
        self.host.recvcb = comm.receive
        self.host.connect(port, baud)

    def wait_online(self, timeout_s=15.0):
        deadline = time.monotonic() + timeout_s
        while not self.host.online and time.monotonic() < deadline:
            time.sleep(0.05)
        return self.host.online

    def start(self):
        if not self.host.startprint(_LiveQueue(self.comm)):
            raise RuntimeError("printcore refused to start the print")

    def wait(self, timeout_s):
        deadline = time.monotonic() + timeout_s
        while self.host.printing and time.monotonic() < deadline:
            time.sleep(0.05)
        return not self.host.printing

    def close(self):
        self.comm.cancel()
        self.host.disconnect()


# ---------------------------------------------------------------------------------------------------------------
# The whole stand-in.


class ListHandler(logging.Handler):
    def __init__(self):
        logging.Handler.__init__(self)
        self.records = []

    def emit(self, record):
        self.records.append(record)

    def messages(self):
        return [record.getMessage() for record in self.records]


class OctoPrintStandIn(object):
    """Loads the plugin, gives it OctoPrint's objects, runs prints through Comm and a link."""

    def __init__(self, uploads_dir, settings=None, echo_log=False, temperature_interval_s=0.05):
        self.module, self.plugin, self.hooks = load_plugin()
        self.printer = Printer()
        self.events = EventBus(self._dispatch)
        queuing = [self.hooks["octoprint.comm.protocol.gcode.queuing"]]
        received = [self.hooks["octoprint.comm.protocol.gcode.received"]]
        self.comm = Comm(self.printer, self.events, queuing, received, temperature_interval_s=temperature_interval_s)
        self.printer.comm = self.comm
        extension_hooks = [hook for name, hook in self.hooks.items() if name == "octoprint.filemanager.extension_tree"]
        self.file_manager = FileManager(uploads_dir, extension_hooks)
        self.log = ListHandler()
        logger = logging.getLogger("octoprint.plugins.layerscan.{}".format(id(self)))
        logger.setLevel(logging.DEBUG)
        logger.propagate = False
        logger.addHandler(self.log)
        if echo_log:
            echo = logging.StreamHandler(sys.stderr)
            echo.setFormatter(logging.Formatter("  [plugin %(levelname)s] %(message)s"))
            logger.addHandler(echo)
        self.plugin._identifier = "layerscan"
        self.plugin._logger = logger
        self.plugin._settings = Settings(self.plugin.get_settings_defaults(), settings)
        self.plugin._printer = self.printer
        self.plugin._file_manager = self.file_manager
        self.plugin.on_after_startup()

    def _dispatch(self, event, payload):
        self.plugin.on_event(event, payload)

    def start_print(self, path, link):
        """Starts printing ``path`` (relative to the uploads folder) through ``link`` (not yet started)."""
        on_disk = self.file_manager.path_on_disk("local", path)
        payload = {"name": os.path.basename(path), "path": path, "origin": "local", "size": os.path.getsize(on_disk),
                   "owner": "standin", "user": "standin"}
        self.comm.start_print(on_disk, payload)
        link.start()

    def bridge(self):
        return self.plugin._bridge

    def settle(self, timeout_s=30.0):
        """Waits for the events to be delivered and the plugin's threads to end."""
        deadline = time.monotonic() + timeout_s
        ok = self.events.drain(timeout_s)
        bridge = self.bridge()
        if bridge is not None:
            ok = bridge.wait_idle(max(0.0, deadline - time.monotonic())) and ok
        return self.events.drain(max(0.1, deadline - time.monotonic())) and ok
