"""A small stand-in for the few OctoPrint pieces the plugin uses (OctoPrint itself cannot be installed here).

What it models, after OctoPrint 1.10's ``octoprint.util.comm.MachineCom`` and ``octoprint.printer.standard``:

- ``octoprint.plugin`` with ``SettingsPlugin``, ``EventHandlerPlugin``, ``StartupPlugin`` (injected in sys.modules),
  the plugin's ``_settings`` (``get``, ``get_boolean``, ``get_float``, ``get_int``), ``_printer``,
  ``_file_manager.path_on_disk``, ``_logger``; loading through ``__plugin_load__`` / ``__plugin_hooks__``.
- ``Printer``: ``set_job_on_hold`` (a counted hold, as OctoPrint's), ``commands(list, tags=set)``,
  ``pause_print``, ``resume_print``, ``cancel_print``.
- Events dispatched on their own thread, in order, after the fact (``PrintStarted`` may reach the plugin after the
  first lines were queued, as in OctoPrint).
- ``Comm``, the send loop: the file is read line by line, comments stripped (``strip_comment``: ``;`` unless
  escaped), empty lines skipped, each command tagged ``source:file``, ``fileline:N`` (1-based, counting every line),
  ``filepos:P`` and passed through the queuing hooks (None: unchanged; ``(None,)``: suppressed; a string or a tuple:
  replaced; a list: several). Commands from ``Printer.commands`` go through the hooks too and are sent before the
  next file line, also while the job is on hold; the file is not read while the job is on hold or paused. Every line
  from the printer goes through the received hooks.
- Two links under ``Comm``: ``PrintcoreLink`` sends through Printrun's ``printcore`` (numbered, checksummed, one
  line in flight, resends) to a real serial port; ``FakeFirmwareLink`` answers in-process (for cases that need no
  printer: ``ok`` to everything, M114 reports the tracked position).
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
    def __init__(self, uploads_dir):
        self.uploads_dir = uploads_dir

    def path_on_disk(self, origin, path):
        if origin != "local":
            raise RuntimeError("path_on_disk: only local files have a path on disk, not " + origin)
        return os.path.join(self.uploads_dir, path)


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
        if isinstance(commands, str):
            commands = [commands]
        self.calls.append((time.monotonic(), "commands", self._hold_count))
        self.comm.send_commands(commands, set(tags or ()) | {"trigger:printer.commands"})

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
    """octoprint.util.comm.strip_comment: everything from an unescaped ``;`` on, then whitespace."""
    if ";" not in line:
        return line.strip()
    escaped = False
    for index, char in enumerate(line):
        if escaped:
            escaped = False
        elif char == "\\":
            escaped = True
        elif char == ";":
            return line[:index].strip()
    return line.strip()


_GCODE = re.compile(r"^\s*([GMT])(\d+)(?:\.(\d+))?", re.IGNORECASE)


class Comm(object):
    """MachineCom's send side while printing a local file (see the module's docstring)."""

    def __init__(self, printer, events, queuing_hooks, received_hooks):
        self.lock = threading.RLock()
        self._condition = threading.Condition(self.lock)
        self._printer = printer
        self._events = events
        self._queuing_hooks = list(queuing_hooks)
        self._received_hooks = list(received_hooks)
        self._outgoing = collections.deque()  # the send queue: already through the hooks, sent first
        self._command_queue = collections.deque()  # commands from Printer.commands, sent before file lines
        self._file = None
        self._fileline = 0
        self._payload = None
        self.state = "Operational"
        self.sent = []  # (source, command) in the order handed to the link
        self.received = []
        self.hook_errors = []

    # file streaming

    def start_print(self, path_on_disk, payload):
        with self.lock:
            self._file = open(path_on_disk, "rb")
            self._fileline = 0
            self._payload = payload
            self.state = "Printing"
        self._events.fire("PrintStarted", payload)

    def next_command(self, poll_s=0.02):
        """The next command for the printer; None when the print is over (done or cancelled)."""
        with self._condition:
            while True:
                if self._outgoing:
                    source, command = self._outgoing.popleft()
                    self.sent.append((source, command))
                    return command
                if self.state == "Cancelled" or self._file is None:
                    return None
                if self._command_queue:
                    self._outgoing.append(self._command_queue.popleft())
                    continue
                if self._printer.hold_count > 0 or self.state == "Paused":
                    self._condition.wait(poll_s)
                    continue
                position = self._file.tell()
                raw = self._file.readline()
                if not raw:
                    self._file.close()
                    self._file = None
                    self.state = "Operational"
                    self._events.fire("PrintDone", dict(self._payload, time=0.0))
                    return None
                self._fileline += 1
                command = strip_comment(raw.decode("utf-8", "replace"))
                if not command:
                    continue
                tags = {"source:file", "fileline:{}".format(self._fileline), "filepos:{}".format(position)}
                for produced in self._through_queuing_hooks(command, tags):
                    self._outgoing.append(("file", produced))

    def send_commands(self, commands, tags):
        with self._condition:
            for command in commands:
                for produced in self._through_queuing_hooks(command.strip(), set(tags)):
                    self._command_queue.append(("commands", produced))
            self._condition.notify_all()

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

    def _through_queuing_hooks(self, command, tags):
        items = [(command, None, tags)]
        for hook in self._queuing_hooks:
            produced = []
            for cmd, cmd_type, item_tags in items:
                match = _GCODE.match(cmd)
                gcode = (match.group(1).upper() + match.group(2)) if match else None
                subcode = match.group(3) if match else None
                try:
                    result = hook(self, "queuing", cmd, cmd_type, gcode, subcode=subcode, tags=item_tags)
                except Exception as error:  # OctoPrint logs a failing hook and sends the command unchanged
                    self.hook_errors.append(repr(error))
                    logging.getLogger("standin").exception("queuing hook raised")
                    result = None
                produced.extend(_normalise_hook_result(result, cmd, cmd_type, item_tags))
            items = produced
        return [cmd for cmd, _, _ in items]

    # received lines

    def receive(self, line):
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
    commands so far lead to (G90/G91, M82/M83, G92, G28, G0/G1)."""

    def __init__(self, report_position=True):
        self.report_position = report_position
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

    def __init__(self, uploads_dir, settings=None, echo_log=False):
        self.module, self.plugin, self.hooks = load_plugin()
        self.printer = Printer()
        self.events = EventBus(self._dispatch)
        queuing = [self.hooks["octoprint.comm.protocol.gcode.queuing"]]
        received = [self.hooks["octoprint.comm.protocol.gcode.received"]]
        self.comm = Comm(self.printer, self.events, queuing, received)
        self.printer.comm = self.comm
        self.file_manager = FileManager(uploads_dir)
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
