#!/usr/bin/python3
"""The live page in a real browser (issue 6, acceptance 2): headless Chromium, driven over WebDriver
(chromedriver), watches a virtual print of the demo part with a defect injected, started with the page's own
Start button; scanned layers, the latest deviation picture and the defect must appear while the print runs.
A screenshot of that moment is saved; then pause and resume go through the page's button, and the finished job
shows up in the history with its report.

    /usr/bin/python3 tests/web/browser_test.py --layerscan build/daemon/layerscan --source . --screenshot-dir build

Exit status: 0 pass, 1 failure, 77 skipped (chromium or chromedriver absent). Standard library only.
"""
import argparse
import base64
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

SKIP = 77
API_KEY = "browser-test-key"
# The demo's defect (`layerscan demo`): a 4 x 4 mm patch of the top left out for the layers at 2.35-3.05 mm.
DEFECT = "skip:z=2.35-3.05,box=100/106/104/110"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-dev-shm-usage", "--window-size=1400,1100"]


class Failure(Exception):
    pass


def free_port():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def http(method, url, body=None, headers=None, timeout=30):
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(url, data=data, method=method, headers=dict(headers or {}))
    if data is not None:
        request.add_header("Content-Type", "application/json")
    try:
        with urllib.request.urlopen(request, timeout=timeout) as response:
            text = response.read()
    except urllib.error.HTTPError as error:
        raise Failure(f"{method} {url}: HTTP {error.code}: {error.read()[:400]!r}") from None
    return json.loads(text) if text else None


class WebDriver:
    """The few W3C WebDriver commands the test needs."""

    def __init__(self, url, chromium, user_data_dir):
        self.url = url
        capabilities = {"browserName": "chrome", "goog:chromeOptions": {
            "binary": chromium, "args": CHROMIUM_FLAGS + [f"--user-data-dir={user_data_dir}"]}}
        answer = http("POST", f"{url}/session", {"capabilities": {"alwaysMatch": capabilities}}, timeout=60)
        self.session = f"{url}/session/{answer['value']['sessionId']}"

    def command(self, method, path, body=None):
        return http(method, self.session + path, body if body is not None or method != "POST" else {})["value"]

    def open(self, url):
        self.command("POST", "/url", {"url": url})

    def script(self, source, *args):
        return self.command("POST", "/execute/sync", {"script": source, "args": list(args)})

    def click(self, selector):
        element = self.command("POST", "/element", {"using": "css selector", "value": selector})
        self.command("POST", f"/element/{next(iter(element.values()))}/click", {})

    def screenshot(self, path):
        with open(path, "wb") as out:
            out.write(base64.b64decode(self.command("GET", "/screenshot")))

    def quit(self):
        try:
            http("DELETE", self.session, timeout=10)
        except (Failure, OSError):
            pass


def wait_for(what, condition, timeout, interval=0.25):
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise Failure(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(interval)


# The page as the test sees it: what a user would read.
PAGE_STATE = """
const image = document.getElementById('latest-deviation');
return {
  printer: document.getElementById('printer-state').textContent,
  job_state: document.getElementById('job-state').textContent,
  latest_layer: document.getElementById('latest-layer-number').textContent,
  layer_rows: Array.from(document.querySelectorAll('#layers tr[data-scanned="1"]')).map(r => r.dataset.layer),
  deviation_loaded: image.complete && image.naturalWidth > 0 && image.getAttribute('src') !== null,
  deviation_src: image.getAttribute('src'),
  defects: Array.from(document.querySelectorAll('#defects li')).map(li => li.textContent),
  defect_thumbnails_loaded: Array.from(document.querySelectorAll('#defects img')).every(i => i.complete && i.naturalWidth > 0),
  history: Array.from(document.querySelectorAll('#history tr')).map(r => r.dataset.job),
  live: document.getElementById('live').textContent,
  error: document.getElementById('error').textContent,
};
"""


def run(args, work):
    demo = os.path.join(args.source, "daemon", "demo")
    data = os.path.join(work, "data")
    os.makedirs(os.path.join(data, "uploads"))
    for name in ("demo_step.gcode", "demo_step.stl"):  # as if uploaded before
        shutil.copy(os.path.join(demo, name), os.path.join(data, "uploads", name))
    log_path = os.path.join(work, "serve.log")
    processes = []
    try:
        with open(log_path, "w") as log:
            server = subprocess.Popen(
                [args.layerscan, "serve", "--virtual", "--http-port", "0", "--data", data, "--api-key", API_KEY,
                 "--speedup", str(args.speedup), "--virtual-defects", DEFECT, "--scan", "2"],
                stdout=log, stderr=log)
        processes.append(server)

        def server_port():
            if server.poll() is not None:
                raise Failure("layerscan serve exited at start")
            match = re.search(r"layerscan serve: http://127\.0\.0\.1:(\d+)/", open(log_path).read())
            return match and match.group(1)

        base = f"http://127.0.0.1:{wait_for('layerscan serve to listen', server_port, 20)}"
        driver_port = free_port()
        driver_process = subprocess.Popen([args.chromedriver, f"--port={driver_port}"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        processes.append(driver_process)
        driver_url = f"http://127.0.0.1:{driver_port}"

        def driver_ready():
            try:
                return http("GET", f"{driver_url}/status", timeout=2)["value"]["ready"]
            except (Failure, OSError):
                return False

        wait_for("chromedriver", driver_ready, 20)
        browser = WebDriver(driver_url, args.chromium, os.path.join(work, "chromium-profile"))
        try:
            return drive(browser, base, work, args)
        finally:
            browser.quit()
    finally:
        for process in reversed(processes):
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
                try:
                    process.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    process.kill()
        if os.path.exists(log_path):
            print("--- serve log (last lines):")
            print("".join(open(log_path).readlines()[-12:]), end="")


def drive(browser, base, work, args):
    # The key, as the page would have stored it after asking once; then the page's own Start button.
    browser.open(base + "/")
    browser.script("localStorage.setItem('layerscan.apiKey', arguments[0]);", API_KEY)
    browser.open(base + "/")
    wait_for("the page to go live", lambda: "live" in browser.script(PAGE_STATE)["live"], 20)
    wait_for("the uploaded G-code in the file list",
             lambda: browser.script("return document.getElementById('start-file').value;") == "demo_step.gcode", 20)
    browser.click("#start")

    def layers_and_defect():
        page = browser.script(PAGE_STATE)
        if page["error"]:
            raise Failure(f"the page shows an error: {page['error']}")
        ready = page["layer_rows"] and page["deviation_loaded"] and page["defects"] and page["defect_thumbnails_loaded"]
        if not ready and page["job_state"] in ("finished", "stopped", "failed"):
            job = http("GET", base + "/api/layerscan/state")["job"]
            if job["defect_count"] == 0:
                raise Failure(f"the job {job['state']} without finding the injected defect ({DEFECT}): the "
                              f"inspection missed it, the page had nothing to show")
            raise Failure(f"the job found {job['defect_count']} defect(s) but the page shows {page}")
        return page if ready else None

    page = wait_for("a scanned layer, its deviation picture and a defect on the page", layers_and_defect, 120)
    state = http("GET", base + "/api/layerscan/state")
    screenshots = [os.path.join(work, "serve-page.png")]
    if args.screenshot_dir:
        screenshots.append(os.path.join(args.screenshot_dir, "serve-page.png"))
    for path in screenshots:
        browser.screenshot(path)
    with open(screenshots[0], "rb") as image:
        if image.read(8) != b"\x89PNG\r\n\x1a\n":
            raise Failure("the screenshot is not a PNG")
    print(f"screenshot: {' and '.join(screenshots)}")
    print(f"page: printer {page['printer']}, job {page['job_state']} (service: {state['job']['state']}), "
          f"latest layer {page['latest_layer']}, scanned layers shown {sorted(int(n) for n in page['layer_rows'])}")
    print(f"defects shown: {page['defects'][:3]}")

    # The DOM shows layer numbers: the latest layer, the table rows, and the layer of every defect.
    if not page["latest_layer"].isdigit():
        raise Failure(f"latest layer number is {page['latest_layer']!r}")
    if not all(n.isdigit() for n in page["layer_rows"]):
        raise Failure(f"layer rows {page['layer_rows']}")
    # What each scanned layer's scan took against the plan's estimate, and the job's total.
    scan_cells = browser.script("return [...document.querySelectorAll('#layers tr[data-scanned=\"1\"] td.scan-time')]"
                                ".map((cell) => cell.textContent);")
    total = browser.script("return document.getElementById('job-scan-time').textContent;")
    if not scan_cells or not all(re.fullmatch(r"\d+\.\d \(\d+\.\d\)", cell) for cell in scan_cells) or \
            not re.fullmatch(r"\d+\.\d s \(planned \d+\.\d s\)", total):
        raise Failure(f"scan times: layers {scan_cells}, job {total!r}")
    if not re.search(r"/layers/\d{4}/deviation\.png", page["deviation_src"] or ""):
        raise Failure(f"deviation picture {page['deviation_src']}")
    if not all(re.match(r"layer \d+ \(z [\d.]+ mm\): missing material at \(", text) for text in page["defects"]):
        raise Failure(f"defect list {page['defects']}")
    # Each physical defect once (issue 18): no two entries of one type within 3 mm of each other.
    places = [(text.split(": ")[1].split(" at ")[0], [float(v) for v in re.search(r"at \(([-\d.]+), ([-\d.]+)\)",
                                                                                     text).groups()])
              for text in page["defects"]]
    for i, (kind, (x, y)) in enumerate(places):
        for other_kind, (u, v) in places[i + 1:]:
            if kind == other_kind and ((x - u) ** 2 + (y - v) ** 2) ** 0.5 <= 3.0:
                raise Failure(f"one defect listed twice: {page['defects']}")
    if not state["job"]["running"]:
        print("note: the print had already finished when the page showed the defect")

    # Pause and resume through the page's button (takes effect at the next scan step).
    if http("GET", base + "/api/layerscan/state")["job"]["running"]:
        browser.click("#pause")
        finished = wait_for("the page to show the job paused (or finished)",
                            lambda: browser.script(PAGE_STATE)["job_state"] in ("paused", "finished"), 60)
        if finished and browser.script(PAGE_STATE)["job_state"] == "paused":
            print("paused through the page")
            browser.click("#pause")  # now labelled Resume
    wait_for("the job to finish", lambda: browser.script(PAGE_STATE)["job_state"] == "finished", 120)
    job_id = http("GET", base + "/api/layerscan/state")["job"]["id"]
    wait_for("the finished job in the history", lambda: job_id in browser.script(PAGE_STATE)["history"], 20)
    report = browser.script(f"return document.querySelector('#history tr[data-job=\"{job_id}\"] a').href;")
    if not report.endswith(f"/api/layerscan/jobs/{job_id}/report.html") and "report.html" not in report:
        raise Failure(f"history report link {report}")
    print(f"history: {job_id} with report link {report}")

    # The z-step calibration from the page: its button (the confirm dialog answered yes), progress and result.
    browser.script("window.confirm = () => true;")
    browser.click("#calibrate")
    state_of = "return document.getElementById('calibration-state').textContent;"
    wait_for("the page to show the z-step calibration done",
             lambda: browser.script(state_of) == "done" or (browser.script(state_of) == "failed" and
                                                            _fail(browser.script("return document.getElementById("
                                                                                 "'calibration-summary').textContent;"))),
             120)
    summary = browser.script("return document.getElementById('calibration-summary').textContent;")
    in_force = browser.script("return document.getElementById('calibration-file').textContent;")
    if "mm above the nozzle" not in summary or not re.search(r"calibration/z-steps-\d{8}-\d{6}\.json$", in_force):
        raise Failure(f"calibration panel: in force {in_force!r}, summary {summary!r}")
    print(f"calibration from the page: {in_force}: {summary}")
    return 0


def _fail(message):
    raise Failure(f"the z-step calibration failed: {message}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layerscan", required=True)
    parser.add_argument("--source", required=True, help="the checkout (daemon/demo, daemon/web)")
    parser.add_argument("--screenshot-dir", help="also save the screenshot here (e.g. the build folder)")
    parser.add_argument("--speedup", type=float, default=1500, help="virtual printer speed-up")
    parser.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    parser.add_argument("--chromedriver", default=shutil.which("chromedriver") or "/usr/bin/chromedriver")
    args = parser.parse_args()
    for tool in (args.chromium, args.chromedriver):
        if not os.path.exists(tool):
            print(f"skipped: {tool} is absent (Debian packages chromium and chromium-driver)")
            return SKIP
    with tempfile.TemporaryDirectory(prefix="layerscan-browser-") as work:
        try:
            return run(args, work)
        except Failure as failure:
            print(f"FAIL: {failure}")
            return 1


if __name__ == "__main__":
    sys.exit(main())
