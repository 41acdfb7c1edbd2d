"""OctoPrint-Layerscan: scans the print layer by layer with a layerscan daemon while OctoPrint stays the host.

Octolapse's method: the queuing hook spots the file line before which a scan is planned, takes it, puts the job on
hold, and a worker sends the daemon's scan block through OctoPrint's own command queue, asks the daemon to
capture at each step (after M400 + M114 reported the head's position) and releases the hold. The logic lives in
``bridge.py`` (no OctoPrint import), this module only wires OctoPrint's events, hooks and settings to it.
"""
import os
import threading

import octoprint.plugin

from .bridge import LOG_PREFIX, Bridge, Options

try:  # OctoPrint's own comment stripper, so that we count the file's commands exactly as it does
    from octoprint.util.comm import strip_comment as _octoprint_strip_comment
except ImportError:  # an OctoPrint without it: the bridge's copy of its rule
    _octoprint_strip_comment = None

__version__ = "0.1.0"


class LayerscanPlugin(octoprint.plugin.SettingsPlugin, octoprint.plugin.EventHandlerPlugin,
                      octoprint.plugin.StartupPlugin):

    def __init__(self):
        self._bridge = None

    # -- SettingsPlugin -----------------------------------------------------------------------------------------

    def get_settings_defaults(self):
        return dict(Options.DEFAULTS)

    def get_settings_restricted_paths(self):
        return {"admin": [["api_key"]]}

    def _read_options(self):
        read = self._settings
        return Options(
            enabled=read.get_boolean(["enabled"]),
            daemon_url=read.get(["daemon_url"]),
            api_key=read.get(["api_key"]),
            scan=read.get(["scan"]),
            on_defect=read.get(["on_defect"]),
            model_lookup=read.get_boolean(["model_lookup"]),
            http_timeout_s=read.get_float(["http_timeout_s"]),
            upload_timeout_s=read.get_float(["upload_timeout_s"]),
            position_timeout_s=read.get_float(["position_timeout_s"]),
            setup_timeout_s=read.get_float(["setup_timeout_s"]),
            finish_timeout_s=read.get_float(["finish_timeout_s"]),
        )

    # -- StartupPlugin ------------------------------------------------------------------------------------------

    def on_after_startup(self):
        bridge = self._get_bridge()
        problem = bridge.options.check()
        if problem:
            self._logger.warning(LOG_PREFIX + "bad setting: %s; prints will run without scans", problem)
            return

        def report():
            self._logger.info(LOG_PREFIX + "%s", bridge.check_daemon())

        threading.Thread(target=report, name="layerscan-startup-check", daemon=True).start()

    # -- EventHandlerPlugin -------------------------------------------------------------------------------------

    def on_event(self, event, payload):
        payload = payload or {}
        if event == "PrintStarted":
            self._on_print_started(payload)
        elif event == "PrintDone":
            self._get_bridge().end_print("finished")
        elif event == "PrintCancelled":
            self._get_bridge().end_print("cancelled", payload.get("reason"))
        elif event == "PrintFailed":
            self._get_bridge().end_print("failed", payload.get("reason") or payload.get("error"))

    def _on_print_started(self, payload):
        bridge = self._get_bridge()
        bridge.configure(self._read_options())
        path, origin = payload.get("path"), payload.get("origin")
        if origin != "local" or not path:
            bridge.print_without_scans(path, "{} is not a local file (origin {}): OctoPrint does not stream it".format(
                payload.get("name") or path, origin))
            return
        try:
            gcode_path = self._file_manager.path_on_disk("local", path)
        except Exception as error:  # OctoPrint's storage raises its own types
            bridge.print_without_scans(path, "cannot locate {} on disk: {}".format(path, error))
            return
        bridge.start_print(path, gcode_path, self._find_model(gcode_path) if bridge.options.model_lookup else None)

    def _find_model(self, gcode_path):
        """``<stem>.stl`` next to the G-code in OctoPrint's uploads, or None."""
        stem = os.path.splitext(gcode_path)[0]
        for extension in (".stl", ".STL"):
            if os.path.isfile(stem + extension):
                return stem + extension
        self._logger.info(LOG_PREFIX + "no %s.stl next to the G-code: layers are judged against its toolpaths",
                          os.path.basename(stem))
        return None

    # -- hooks --------------------------------------------------------------------------------------------------

    def on_gcode_queuing(self, comm_instance, phase, cmd, cmd_type, gcode, subcode=None, tags=None, *args,
                         **kwargs):
        return self._get_bridge().on_queuing(cmd, tags)

    def on_gcode_received(self, comm_instance, line, *args, **kwargs):
        self._get_bridge().on_received(line)
        return line

    def _get_bridge(self):
        if self._bridge is None:
            host = "OctoPrint " + str(getattr(octoprint, "__version__", "")).strip()
            self._bridge = Bridge(self._printer, self._read_options(), self._logger, host_name=host.strip(),
                                  strip_comment=_octoprint_strip_comment)
        return self._bridge


def extension_tree(*args, **kwargs):
    """``octoprint.filemanager.extension_tree``: lets OctoPrint take the part's STL next to its G-code (stock
    OctoPrint answers 415 to an .stl upload; ``full_extension_tree()`` in ``octoprint/filemanager/__init__.py``
    merges this in)."""
    return {"model": {"stl": ["stl"]}}


__plugin_name__ = "Layerscan"
__plugin_version__ = __version__
__plugin_description__ = "Scans the print between layers with a layerscan daemon (line laser + camera)"
__plugin_pythoncompat__ = ">=3.7,<4"


def __plugin_load__():
    global __plugin_implementation__
    global __plugin_hooks__
    __plugin_implementation__ = LayerscanPlugin()
    __plugin_hooks__ = {
        "octoprint.comm.protocol.gcode.queuing": __plugin_implementation__.on_gcode_queuing,
        "octoprint.comm.protocol.gcode.received": __plugin_implementation__.on_gcode_received,
        "octoprint.filemanager.extension_tree": extension_tree,
    }
