"""The bridge's logic, independent of OctoPrint: the layerscan daemon's HTTP client, the scan schedule, the M114
position parser and the runner that executes a scan block while the host holds the job.

The OctoPrint plugin (``__init__.py``) only forwards events and hook calls here. ``Bridge`` needs a ``printer``
with OctoPrint's ``set_job_on_hold(bool)``, ``commands(list, tags=set)``, ``pause_print()`` and ``cancel_print()``.
Standard library only (OctoPrint's venv may lack anything else; Python 3.7 compatible).
"""
import collections
import http.client
import json
import os
import re
import socket
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
import uuid

LOG_PREFIX = "layerscan: "
COMMAND_TAGS = frozenset({"plugin:layerscan"})

Position = collections.namedtuple("Position", "x_mm y_mm z_mm e_mm")

_POSITION_WORD = re.compile(r"([XYZE]):\s*(-?\d+(?:\.\d*)?|-?\.\d+)")


def parse_position(line):
    """The logical position of a Marlin M114 report, or None when the line is not one.

    Marlin: ``X:10.00 Y:20.00 Z:0.30 E:1.50 Count X:800 Y:1600 Z:120``; older firmwares omit the spaces
    (``X:10.00Y:20.00Z:0.30E:1.50 Count ...``) and some omit the counts. Everything after ``Count`` is stepper counts.
    """
    if line is None:
        return None
    text = line.strip()
    if text.startswith("ok "):  # some firmwares answer "ok X:.. Y:.. Z:.." on the same line
        text = text[3:].lstrip()
    if not text.startswith("X:"):
        return None  # also rules out temperature reports ("T:.. B:..", "ok T:..")
    count_at = text.find("Count")
    logical = text if count_at < 0 else text[:count_at]
    values = {}
    consumed = _POSITION_WORD.sub("", logical).strip()
    if consumed:
        return None  # something other than axis words: not a position report
    for axis, number in _POSITION_WORD.findall(logical):
        if axis in values:
            return None
        values[axis] = float(number)
    if not all(axis in values for axis in "XYZ"):
        return None
    return Position(values["X"], values["Y"], values["Z"], values.get("E"))


def tag_value(tags, name):
    """The value of a ``name:value`` tag (OctoPrint's ``fileline:123``), or None."""
    if not tags:
        return None
    prefix = name + ":"
    for tag in tags:
        if isinstance(tag, str) and tag.startswith(prefix):
            return tag[len(prefix):]
    return None


class FileCommands(object):
    """OctoPrint's numbering of a file's commands, and the daemon's physical line of each.

    OctoPrint (1.9 to 1.11, ``src/octoprint/util/comm.py``) does not number a file's lines but its commands:
    ``PrintingGcodeFileInformation.start()`` opens the file with ``encoding="utf-8-sig", errors="replace",
    newline=""`` (so ``\\r``, ``\\n`` and ``\\r\\n`` each end a line) and starts the byte position after a BOM;
    ``getNext()`` reads a line, adds ``len(line.encode("utf-8"))`` to the position, drops the line when
    ``process_gcode_line()`` (``strip_comment()``, then ``strip()``) leaves nothing, and counts it otherwise; and
    ``_send_from_job()`` tags the command ``fileline:<count>`` and ``filepos:<position after it>``. The daemon's
    ``before_line`` is a physical line: 1-based, lines ended by ``\\n`` (daemon/web/API.md). This reads the file
    the way OctoPrint does and keeps, for command n, its physical line and its ``filepos``.
    """

    def __init__(self, path, strip=None):
        strip = strip or strip_comment
        self.physical_lines = []  # [n - 1]: the physical line of OctoPrint's command n
        self.positions = []  # [n - 1]: OctoPrint's filepos tag of command n
        self._number_at_position = {}
        with open(path, "rb") as probe:
            position = 3 if probe.read(3) == b"\xef\xbb\xbf" else 0
        physical_line = 1
        with open(path, encoding="utf-8-sig", errors="replace", newline="") as source:
            for line in iter(source.readline, ""):
                position += len(line.encode("utf-8"))
                if strip(line).strip():
                    self.physical_lines.append(physical_line)
                    self.positions.append(position)
                    self._number_at_position[position] = len(self.positions)
                physical_line += line.count("\n")

    @property
    def count(self):
        return len(self.physical_lines)

    @property
    def last_physical_line(self):
        return self.physical_lines[-1] if self.physical_lines else None

    def physical_line(self, fileline, filepos=None):
        """The physical line of the command OctoPrint tagged ``fileline:N`` (and ``filepos:P``), or None when the
        tags match no command of this file. ``filepos`` decides when the two disagree: OctoPrint restarts its count
        at 0 when a print starts from a file position (``seek()``), its byte position does not."""
        if fileline is not None and 1 <= fileline <= self.count and (
                filepos is None or self.positions[fileline - 1] == filepos):
            return self.physical_lines[fileline - 1]
        number = self._number_at_position.get(filepos)
        return None if number is None else self.physical_lines[number - 1]


def strip_comment(line):
    """A G-code line without its ``;`` comment and surrounding whitespace (OctoPrint's ``strip_comment`` and
    ``process_gcode_line``: ``\\;`` is an escaped semicolon, not a comment)."""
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


# ---------------------------------------------------------------------------------------------------------------
# The daemon's HTTP API (bridge contract: /api/files/local, /api/layerscan/bridge/...).


class DaemonError(Exception):
    """A request to the daemon failed. ``status`` is the HTTP status, or None when the daemon was not reached
    (refused, timed out, not HTTP)."""

    def __init__(self, message, status=None, body=None):
        Exception.__init__(self, message)
        self.status = status
        self.body = body if body is not None else {}

    @property
    def unreachable(self):
        return self.status is None


class _MultipartBody(object):
    """A ``multipart/form-data`` body with one file field, read in blocks (the G-code is never held in memory
    whole) and of known length (sent with Content-Length: no chunked encoding)."""

    def __init__(self, field, path, filename, content_type):
        self.boundary = "layerscan-" + uuid.uuid4().hex
        safe_name = filename.replace("\\", "_").replace('"', "_").replace("\r", "_").replace("\n", "_")
        head = ("--{b}\r\nContent-Disposition: form-data; name=\"{f}\"; filename=\"{n}\"\r\n"
                "Content-Type: {t}\r\n\r\n").format(b=self.boundary, f=field, n=safe_name, t=content_type)
        self._parts = [head.encode("utf-8"), None, ("\r\n--" + self.boundary + "--\r\n").encode("ascii")]
        self._path = path
        self.length = len(self._parts[0]) + os.path.getsize(path) + len(self._parts[2])
        self._index = 0
        self._file = None

    def read(self, size=65536):
        while self._index < 3:
            if self._index == 1:
                if self._file is None:
                    self._file = open(self._path, "rb")
                block = self._file.read(size)
                if block:
                    return block
                self._file.close()
                self._index = 2
                continue
            block = self._parts[self._index]
            self._index += 1
            if block:
                return block
        return b""

    def close(self):
        if self._file is not None:
            self._file.close()


class DaemonClient(object):
    """The daemon's bridge API over urllib. Every call either returns the answer's JSON or raises DaemonError;
    none takes longer than ``timeout_s`` per request (``upload_timeout_s`` for uploads)."""

    def __init__(self, base_url, api_key, timeout_s=10.0, upload_timeout_s=60.0, finish_timeout_s=180.0):
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key or ""
        self.timeout_s = float(timeout_s)
        self.upload_timeout_s = float(upload_timeout_s)
        self.finish_timeout_s = float(finish_timeout_s)

    def _request(self, method, path, body=None, headers=None, timeout_s=None, length=None):
        url = self.base_url + path
        request = urllib.request.Request(url, data=body, method=method)
        request.add_header("X-Api-Key", self.api_key)
        request.add_header("Accept", "application/json")
        for name, value in (headers or {}).items():
            request.add_header(name, value)
        if length is not None:
            request.add_header("Content-Length", str(length))
        timeout = self.timeout_s if timeout_s is None else timeout_s
        what = "{} {}".format(method, path)
        try:
            with urllib.request.urlopen(request, timeout=timeout) as answer:
                return self._json(answer.read(), what, answer.status)
        except urllib.error.HTTPError as error:
            try:
                payload = error.read()
            except Exception:  # the daemon closed the connection after the status line
                payload = b""
            body_json = self._json(payload, what, error.code, strict=False)
            message = body_json.get("error") if isinstance(body_json, dict) else None
            raise DaemonError("{} answered {}: {}".format(what, error.code, message or error.reason),
                              status=error.code, body=body_json if isinstance(body_json, dict) else {})
        except urllib.error.URLError as error:
            raise DaemonError("{} at {}: daemon unreachable ({})".format(what, self.base_url, error.reason))
        except (socket.timeout, TimeoutError):
            raise DaemonError("{} at {}: no answer within {:g} s".format(what, self.base_url, timeout))
        except (ConnectionError, OSError, http.client.HTTPException) as error:
            raise DaemonError("{} at {}: connection failed ({})".format(what, self.base_url, error))
        except ValueError as error:  # a malformed URL in the settings
            raise DaemonError("{}: bad daemon URL {!r} ({})".format(what, self.base_url, error))

    @staticmethod
    def _json(payload, what, status, strict=True):
        if not payload:
            return {}
        try:
            return json.loads(payload.decode("utf-8"))
        except (ValueError, UnicodeDecodeError):
            if strict:
                raise DaemonError("{} answered {} with a body that is not JSON".format(what, status), status=status)
            return {}

    def _post_json(self, path, document, timeout_s=None):
        return self._request("POST", path, json.dumps(document).encode("utf-8"),
                             headers={"Content-Type": "application/json"}, timeout_s=timeout_s)

    def version(self):
        return self._request("GET", "/api/version")

    def upload(self, path, filename):
        """Uploads a file (G-code or STL) under ``filename`` (POST /api/files/local, multipart, no print)."""
        content_type = "model/stl" if filename.lower().endswith(".stl") else "text/x.gcode"
        body = _MultipartBody("file", path, filename, content_type)
        try:
            return self._request("POST", "/api/files/local", body,
                                 headers={"Content-Type": "multipart/form-data; boundary=" + body.boundary},
                                 timeout_s=self.upload_timeout_s, length=body.length)
        finally:
            body.close()

    def create_job(self, gcode_name, model_name=None, scan=None, on_defect=None, host=None):
        document = {"file": gcode_name}
        if model_name:
            document["model"] = model_name
        if scan:
            document["scan"] = scan
        if on_defect:
            document["on_defect"] = on_defect
        if host:
            document["host"] = host
        return self._post_json("/api/layerscan/bridge/jobs", document)

    def scan_block(self, job_id, layer):
        return self._request("GET", "/api/layerscan/bridge/jobs/{}/scans/{}".format(_quote(job_id), int(layer)))

    def capture(self, job_id, layer, step, position):
        return self._post_json("/api/layerscan/bridge/jobs/{}/capture".format(_quote(job_id)),
                               {"layer": int(layer), "step": int(step), "x": position.x_mm, "y": position.y_mm,
                                "z": position.z_mm})

    def scan_done(self, job_id, layer):
        return self._post_json("/api/layerscan/bridge/jobs/{}/scan_done".format(_quote(job_id)),
                               {"layer": int(layer)})

    def finish(self, job_id, state, message=None):
        document = {"state": state}
        if message:
            document["message"] = message
        # The daemon answers once the last layers are inspected and the report is written.
        return self._post_json("/api/layerscan/bridge/jobs/{}/finish".format(_quote(job_id)), document,
                               timeout_s=self.finish_timeout_s)


def _quote(job_id):
    return urllib.parse.quote(str(job_id), safe="")


# ---------------------------------------------------------------------------------------------------------------
# Position reports seen in the host's received lines.


class PositionWaiter(object):
    """Hands the next M114 position report after ``arm()`` to ``wait()``. ``feed`` runs on the host's serial
    reader thread for every received line, so it is cheap when nothing waits."""

    def __init__(self):
        self._condition = threading.Condition()
        self._armed = False
        self._position = None

    def arm(self):
        with self._condition:
            self._armed = True
            self._position = None

    def disarm(self):
        with self._condition:
            self._armed = False
            self._condition.notify_all()

    def feed(self, line):
        if not self._armed:
            return
        position = parse_position(line)
        if position is None:
            return
        with self._condition:
            if self._armed and self._position is None:
                self._position = position
                self._condition.notify_all()

    def wait(self, timeout_s, abort=None):
        """The report, or None after ``timeout_s`` or once ``abort`` (an Event) is set."""
        deadline = time.monotonic() + timeout_s
        with self._condition:
            while self._position is None:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or (abort is not None and abort.is_set()) or not self._armed:
                    break
                self._condition.wait(min(remaining, 0.1))
            position, self._position, self._armed = self._position, None, False
            return position


# ---------------------------------------------------------------------------------------------------------------
# One print.


class ScanSchedule(object):
    """The job's scans (``[{"layer", "before_line", ...}]``) in file order; each is taken once. Lines here are
    the daemon's physical lines (``FileCommands`` turns OctoPrint's tags into them)."""

    def __init__(self, scans, last_command_line):
        self._pending = sorted((dict(scan) for scan in scans), key=lambda scan: (int(scan["before_line"]),
                                                                                  int(scan["layer"])))
        self.last_command_line = last_command_line
        self.count = len(self._pending)

    def take_before(self, line):
        """The scans to run before the command on physical ``line``: every pending scan whose ``before_line`` is at
        or before it (a ``before_line`` on a comment or blank line runs before the next command)."""
        due = []
        while self._pending and int(self._pending[0]["before_line"]) <= line:
            due.append(self._pending.pop(0))
        return due

    def take_after(self, line):
        """The scans to run after the command on physical ``line`` when it is the file's last command
        (``before_line`` past it, e.g. line_count + 1)."""
        if self.last_command_line is None or line < self.last_command_line:
            return []
        due, self._pending = self._pending, []
        return due

    def has_due(self, line):
        if not self._pending:
            return False
        return int(self._pending[0]["before_line"]) <= line or (
            self.last_command_line is not None and line >= self.last_command_line)

    @property
    def remaining(self):
        return len(self._pending)


class PrintSession(object):
    """What the bridge knows about the print in progress."""

    def __init__(self, path=None):
        self.path = path  # the G-code's OctoPrint path, once PrintStarted told it
        self.started = threading.Event()  # set when PrintStarted (or its equivalent) reached the bridge
        self.ready = threading.Event()  # set when setup is over (job created, or scans given up)
        self.abort = threading.Event()  # set when the print ends while a scan block runs
        self.job_id = None
        self.commands = None  # FileCommands of the file being printed
        self.schedule = None
        self.scans_off_reason = None
        self.scans_run = 0

    @property
    def scanning(self):
        return self.ready.is_set() and self.job_id is not None and self.scans_off_reason is None


class Options(object):
    """The plugin's settings, as the bridge uses them."""

    DEFAULTS = {
        "enabled": True,
        "daemon_url": "http://127.0.0.1:8080",
        "api_key": "",
        "scan": "profile",
        "on_defect": "continue",
        "model_lookup": True,
        "http_timeout_s": 10.0,
        "upload_timeout_s": 60.0,
        "position_timeout_s": 60.0,
        "setup_timeout_s": 120.0,
        "finish_timeout_s": 180.0,
    }
    SCAN_FORMS = re.compile(r"^(every|profile|\d+|\d+(\.\d+)?mm|\d+(,\d+)*)$")

    def __init__(self, **values):
        unknown = set(values) - set(self.DEFAULTS)
        if unknown:
            raise ValueError("unknown layerscan settings: " + ", ".join(sorted(unknown)))
        merged = dict(self.DEFAULTS)
        merged.update({k: v for k, v in values.items() if v is not None})
        self.enabled = bool(merged["enabled"])
        self.daemon_url = str(merged["daemon_url"]).strip()
        self.api_key = str(merged["api_key"] or "").strip()
        self.scan = str(merged["scan"] or "").strip()
        self.on_defect = str(merged["on_defect"] or "").strip()
        self.model_lookup = bool(merged["model_lookup"])
        self.http_timeout_s = float(merged["http_timeout_s"])
        self.upload_timeout_s = float(merged["upload_timeout_s"])
        self.position_timeout_s = float(merged["position_timeout_s"])
        self.setup_timeout_s = float(merged["setup_timeout_s"])
        self.finish_timeout_s = float(merged["finish_timeout_s"])

    def check(self):
        """An error message naming the setting, or None."""
        parsed = urllib.parse.urlparse(self.daemon_url)
        if parsed.scheme not in ("http", "https") or not parsed.netloc:
            return "daemon_url {!r} is not an http:// URL".format(self.daemon_url)
        if self.scan and not self.SCAN_FORMS.match(self.scan):
            return "scan {!r} is not every, profile, N, Hmm or a list like 0,5,9".format(self.scan)
        if self.on_defect not in ("", "continue", "pause", "stop"):
            return "on_defect {!r} is not continue, pause or stop".format(self.on_defect)
        for name in ("http_timeout_s", "upload_timeout_s", "position_timeout_s", "setup_timeout_s", "finish_timeout_s"):
            if not getattr(self, name) > 0:
                return "{} must be positive".format(name)
        return None


_ACTION_RANK = {"continue": 0, "pause": 1, "stop": 2}


def client_for(options):
    return DaemonClient(options.daemon_url, options.api_key, options.http_timeout_s, options.upload_timeout_s,
                        options.finish_timeout_s)


class Bridge(object):
    """Scans between layers of a print that the host streams, through the host's own command queue.

    Thread model: ``on_queuing`` runs on the host's send thread and never blocks (it only takes the hold and
    starts a worker); ``on_received`` runs on the serial reader; ``start_print`` / ``end_print`` on the event
    thread (their HTTP calls run in their own threads). One worker at a time: the hold stops the file.
    """

    EVENT_TIMEOUT_S = 15.0  # PrintStarted reaches plugins within milliseconds of the first streamed line

    def __init__(self, printer, options, logger, host_name=None, client=None, strip_comment=None):
        self._printer = printer
        self._strip_comment = strip_comment  # the host's own comment stripper (OctoPrint's), else ours
        self.options = options
        self._log = logger
        self._host_name = host_name
        self._client = client or client_for(options)
        self._lock = threading.RLock()
        self._session = None
        self._positions = PositionWaiter()
        self._threads = []
        self.created_job = None  # the daemon's answer to the latest job creation (with "scans")
        self.finished_job = None  # the daemon's answer to the latest finish

    def configure(self, options, client=None):
        """New settings, for the next print (the one in progress keeps its job)."""
        with self._lock:
            self.options = options
            self._client = client or client_for(options)

    def check_daemon(self):
        """A line saying whether the daemon answers (logged at startup)."""
        problem = self.options.check()
        if problem:
            return "bad setting: " + problem
        try:
            version = self._client.version()
        except DaemonError as error:
            return str(error)
        return "daemon at {} answers: {}".format(self.options.daemon_url, version.get("text", version))

    # -- events -------------------------------------------------------------------------------------------------

    def start_print(self, octoprint_path, gcode_path, model_path=None):
        """PrintStarted for a local file: upload it (and its model) and create the bridge job, in a thread."""
        with self._lock:
            session = self._session
            if session is None or session.ready.is_set() or session.path not in (None, octoprint_path):
                session = self._session = PrintSession(octoprint_path)
            session.path = octoprint_path
        session.started.set()
        if not self.options.enabled:
            self._scans_off(session, "the plugin is disabled in its settings")
            return
        problem = self.options.check()
        if problem:
            self._scans_off(session, "bad setting: " + problem)
            return
        self._spawn("layerscan-setup", self._setup, session, gcode_path, model_path)

    def print_without_scans(self, octoprint_path, reason):
        """PrintStarted for a print the bridge cannot scan (e.g. from the printer's SD card)."""
        with self._lock:
            session = self._session
            if session is None or session.ready.is_set():
                session = self._session = PrintSession(octoprint_path)
        session.started.set()
        self._scans_off(session, reason)

    def end_print(self, state, message=None):
        """PrintDone (``finished``), PrintCancelled (``cancelled``), PrintFailed (``failed``)."""
        with self._lock:
            session, self._session = self._session, None
        if session is None:
            return
        session.abort.set()
        self._positions.disarm()
        if not session.ready.is_set():
            session.scans_off_reason = session.scans_off_reason or "the print ended during setup"
            session.ready.set()
        if session.job_id is None:
            return
        self._spawn("layerscan-finish", self._finish, session, state, message)

    # -- hooks ----------------------------------------------------------------------------------------------------

    def on_queuing(self, command, tags):
        """The queuing hook for one command: None to send it unchanged, ``(None,)`` when it was taken (the job is
        then on hold, and a worker sends it after the scan block)."""
        if not tags or "source:file" not in tags:
            return None
        try:
            fileline = int(tag_value(tags, "fileline"))
        except (TypeError, ValueError):
            return None
        try:
            filepos = int(tag_value(tags, "filepos"))
        except (TypeError, ValueError):
            filepos = None
        with self._lock:
            session = self._session
            if session is None:
                if not self.options.enabled:
                    return None
                # The file started streaming before PrintStarted reached us: hold until setup says what to scan.
                session = self._session = PrintSession()
            if session.abort.is_set() or (session.ready.is_set() and not session.scanning):
                return None
            if session.ready.is_set():
                line = self._physical_line(session, fileline, filepos)
                if line is None or not session.schedule.has_due(line):
                    return None
                before = session.schedule.take_before(line)
                after = session.schedule.take_after(line)
            else:
                before = after = None  # decided by the worker once setup is over
            take_command = before is None or bool(before)
        # Still on the host's send thread: the hold takes effect before it reads the next file line.
        self._printer.set_job_on_hold(True)
        self._spawn("layerscan-scan", self._hold_worker, session, command if take_command else None,
                    (fileline, filepos), before, after)
        return (None,) if take_command else None

    def _physical_line(self, session, fileline, filepos):
        """The daemon's line of OctoPrint's command, or None (scans are then off: the file is not what we read)."""
        line = session.commands.physical_line(fileline, filepos)
        if line is None:
            self._scans_off(session, "OctoPrint's fileline:{} filepos:{} is no command of the file we read "
                                     "({} commands); the file changed on disk?".format(fileline, filepos,
                                                                                      session.commands.count))
        return line

    def on_received(self, line):
        self._positions.feed(line)

    # -- workers --------------------------------------------------------------------------------------------------

    def _setup(self, session, gcode_path, model_path):
        name = os.path.basename(gcode_path)
        try:
            commands = FileCommands(gcode_path, self._strip_comment)
            self._client.upload(gcode_path, name)
            model_name = None
            if model_path:
                try:
                    self._client.upload(model_path, os.path.basename(model_path))
                    model_name = os.path.basename(model_path)
                except DaemonError as error:
                    if error.unreachable:
                        raise
                    self._log.warning(LOG_PREFIX + "the model was not taken (%s); layers are judged against the "
                                      "G-code's toolpaths", error)
            job = self._client.create_job(name, model_name, self.options.scan, self.options.on_defect,
                                          self._host_name)
            scans = job.get("scans")
            if not isinstance(scans, list) or "id" not in job:
                raise DaemonError("POST /api/layerscan/bridge/jobs answered without id or scans", status=201)
            schedule = ScanSchedule(scans, commands.last_physical_line)
        except DaemonError as error:
            self._scans_off(session, str(error))
            return
        except (OSError, KeyError, TypeError, ValueError) as error:
            self._scans_off(session, "cannot prepare {}: {}".format(name, error))
            return
        with self._lock:
            session.job_id = job["id"]
            session.commands = commands
            session.schedule = schedule
            self.created_job = job
            ended = session.abort.is_set()
        self._log.info(LOG_PREFIX + "job %s for %s%s: %d scans planned (layers %s)", job["id"], name,
                       " with model " + model_name if model_name else " (no model: judged against the toolpaths)",
                       schedule.count, _layers_text(scans))
        session.ready.set()
        if ended:  # the print ended while we created the job: close it at once
            self._finish(session, "cancelled", "the print ended before the bridge job was ready")

    def _scans_off(self, session, reason):
        with self._lock:
            first = session.scans_off_reason is None
            if first:
                session.scans_off_reason = reason
        if first:
            self._log.warning(LOG_PREFIX + "%s; printing without scans", reason)
        session.ready.set()

    def _hold_worker(self, session, command, file_tags, before, after):
        """Runs while the job is on hold: the scans due, then the taken command; always releases the hold."""
        started = time.monotonic()
        action, message, layers = "continue", "", []
        command_sent = command is None
        try:
            if before is None:
                if not session.started.wait(min(self.EVENT_TIMEOUT_S, self.options.setup_timeout_s)):
                    self._scans_off(session, "the file streams but PrintStarted did not arrive within {:g} s".format(
                        min(self.EVENT_TIMEOUT_S, self.options.setup_timeout_s)))
                if not session.ready.wait(self.options.setup_timeout_s):
                    self._scans_off(session, "setup took longer than {:g} s".format(self.options.setup_timeout_s))
                with self._lock:
                    line = self._physical_line(session, *file_tags) if session.scanning else None
                    if line is not None and session.schedule.has_due(line):
                        before = session.schedule.take_before(line)
                        after = session.schedule.take_after(line)
                    else:
                        before, after = [], []
            for index, scan in enumerate(before + after):
                if session.abort.is_set():
                    break
                if not session.scanning:
                    self._log.info(LOG_PREFIX + "layer %s not scanned: %s", scan.get("layer"),
                                   session.scans_off_reason or "print ended")
                    continue
                then = [command] if command is not None and index == len(before) - 1 else []
                scan_action, scan_message = self._run_scan(session, scan, then)
                command_sent = command_sent or bool(then)
                layers.append(scan.get("layer"))
                if _ACTION_RANK.get(scan_action, 0) > _ACTION_RANK[action]:
                    action, message = scan_action, scan_message
        except Exception:  # a bug here must not spoil the print
            self._log.exception(LOG_PREFIX + "scan worker failed")
            self._scans_off(session, "internal error in the scan worker (see the traceback above)")
        finally:
            if not command_sent and not session.abort.is_set():
                self._send([command])
            self._printer.set_job_on_hold(False)
        if layers:
            self._log.info(LOG_PREFIX + "hold released after %.1f s (scanned %s)", time.monotonic() - started,
                           _layers_text([{"layer": layer} for layer in layers]))
        if action == "pause" and not session.abort.is_set():
            self._log.warning(LOG_PREFIX + "the daemon asks to pause the print: %s", message or "(no reason)")
            self._printer.pause_print()
        elif action == "stop" and not session.abort.is_set():
            self._log.warning(LOG_PREFIX + "the daemon asks to stop the print: %s", message or "(no reason)")
            self._printer.cancel_print()

    def _run_scan(self, session, scan, then):
        """One scan block: each step's commands + M400 + M114, the reported position to capture, then ``finish``
        and ``then``. Returns scan_done's (action, message). ``then`` is sent whatever happens."""
        layer = int(scan["layer"])
        name = "reference" if layer < 0 else "layer {}".format(layer)
        try:
            block = self._client.scan_block(session.job_id, layer)
            steps = block["steps"]
            finish = list(block.get("finish") or [])
        except DaemonError as error:
            if error.unreachable:
                self._scans_off(session, "{}: {}".format(name, error))
            else:
                self._log.warning(LOG_PREFIX + "%s not scanned: %s", name, error)
            self._send(then)
            return "continue", ""
        except (KeyError, TypeError) as error:
            self._log.warning(LOG_PREFIX + "%s not scanned: the scan block has no %s", name, error)
            self._send(then)
            return "continue", ""

        captured = refused = 0
        steps_sent = False
        try:
            for index, step in enumerate(steps):
                if session.abort.is_set():
                    return "continue", ""
                snapshot = step.get("snapshot") or {}
                step_number = snapshot.get("step", index)
                self._positions.arm()
                self._send(list(step.get("commands") or []) + ["M400", "M114"])
                steps_sent = True
                position = self._positions.wait(self.options.position_timeout_s, session.abort)
                if session.abort.is_set():
                    return "continue", ""
                if position is None:
                    self._scans_off(session, "{} step {}: no M114 position report within {:g} s".format(
                        name, step_number, self.options.position_timeout_s))
                    break
                try:
                    self._client.capture(session.job_id, layer, step_number, position)
                    captured += 1
                except DaemonError as error:
                    if error.unreachable:
                        self._scans_off(session, "{} step {}: {}".format(name, step_number, error))
                        break
                    refused += 1
                    self._log.warning(LOG_PREFIX + "%s step %s: capture refused (%s); going on with the next step",
                                      name, step_number, error.body.get("error") or error)
        finally:
            if not session.abort.is_set():
                self._send((finish if steps_sent else []) + list(then))
        session.scans_run += 1
        self._log.info(LOG_PREFIX + "%s: %d of %d steps captured%s", name, captured, len(steps),
                       ", {} refused".format(refused) if refused else "")
        if not session.scanning:
            return "continue", ""
        try:
            answer = self._client.scan_done(session.job_id, layer)
        except DaemonError as error:
            if error.unreachable:
                self._scans_off(session, "{} scan_done: {}".format(name, error))
            else:
                self._log.warning(LOG_PREFIX + "%s scan_done: %s", name, error)
            return "continue", ""
        action = answer.get("action", "continue")
        if action not in _ACTION_RANK:
            self._log.warning(LOG_PREFIX + "%s scan_done: unknown action %r, continuing", name, action)
            action = "continue"
        return action, str(answer.get("message") or "")

    def _finish(self, session, state, message):
        try:
            job = self._client.finish(session.job_id, state, message)
            self.finished_job = job
            self._log.info(LOG_PREFIX + "job %s %s: %s layers scanned, %s defects", session.job_id, state,
                           job.get("layers_scanned", "?"), job.get("defect_count", "?"))
        except DaemonError as error:
            self._log.warning(LOG_PREFIX + "could not close job %s as %s: %s", session.job_id, state, error)

    # -- plumbing -------------------------------------------------------------------------------------------------

    def _send(self, commands):
        if commands:
            self._printer.commands(list(commands), tags=set(COMMAND_TAGS))

    def _spawn(self, name, target, *args):
        thread = threading.Thread(target=target, args=args, name=name)
        thread.daemon = True
        with self._lock:
            self._threads = [t for t in self._threads if t.is_alive()]
            self._threads.append(thread)
        thread.start()

    def wait_idle(self, timeout_s):
        """Waits for the bridge's threads (setup, scan, finish); True when none is left running."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                alive = [t for t in self._threads if t.is_alive()]
            if not alive:
                return True
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            alive[0].join(min(remaining, 0.2))


def _layers_text(scans):
    names = ["reference" if int(scan["layer"]) < 0 else str(scan["layer"]) for scan in scans]
    return ", ".join(names) if names else "none"
