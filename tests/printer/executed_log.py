"""The virtual printer's executed log (`layerscan virtual-printer --executed-log`), for the interop scripts that
drive it through a real host (printcore)."""
import json
import os
import time


def read_jsonl(path):
    """The records of a JSON-lines log so far (the executed log, the proxy's forwarded.jsonl); a line still being
    written is left out."""
    if not os.path.exists(path):
        return []
    with open(path) as log:
        return [json.loads(line) for line in log if line.endswith("\n")]


def wait_until_quiet(path, deadline, quiet_s=1.0):
    """printcore stops "printing" once the last line is sent: wait until the firmware has run it, i.e. until the
    log has not grown for `quiet_s` (or `deadline`, a time.monotonic() value, has passed)."""
    last_count, quiet_since = -1, time.monotonic()
    while time.monotonic() - quiet_since < quiet_s and time.monotonic() < deadline:
        count = len(read_jsonl(path))
        if count != last_count:
            last_count, quiet_since = count, time.monotonic()
        time.sleep(0.1)
