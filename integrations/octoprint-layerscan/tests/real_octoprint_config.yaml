# OctoPrint's config.yaml for real_octoprint.py: a localhost-only instance with no network access and no wizard,
# the virtual printer's pty as an extra serial port, and the layerscan plugin pointed at the test's daemon.
# The @NAME@ fields are filled in per run. (Keys: src/octoprint/settings.py of OctoPrint 1.10.)
api:
  key: "@API_KEY@"
  allowCrossOrigin: false
accessControl:
  autologinLocal: false
server:
  firstRun: false
  seenWizards:
    corewizard: 4
    classicwebcam: 1
    softwareupdate: 1
  onlineCheck:
    enabled: false
  pluginBlacklist:
    enabled: false
serial:
  autoconnect: false
  additionalPorts:
  - "@PRINTER_PORT@"
plugins:
  _disabled:
  - softwareupdate
  - announcements
  - tracking
  - errortracking
  - discovery
  - pluginmanager
  layerscan:
    daemon_url: "@DAEMON_URL@"
    api_key: "@DAEMON_KEY@"
    scan: "@SCAN@"
    on_defect: continue
