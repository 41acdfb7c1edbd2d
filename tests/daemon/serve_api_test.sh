#!/usr/bin/env bash
# `layerscan serve` through the OctoPrint-compatible endpoints, called with curl the way PrusaSlicer's and Cura's
# "send to OctoPrint" call them (issue 6, acceptance 1): version check with X-Api-Key, multipart upload with
# print=true; the upload prints on the virtual printer with scans. Plus: missing key 401, wrong key 403,
# oversize upload 413, "../" and hidden names 400, busy 409, a generated key file with mode 0600, SIGTERM.
#
#   bash tests/daemon/serve_api_test.sh LAYERSCAN_BINARY SOURCE_DIR
#
# Exit status: 0 pass, 1 failure, 77 skipped (curl or python3 absent).
set -euo pipefail

layerscan=${1:?usage: serve_api_test.sh LAYERSCAN_BINARY SOURCE_DIR}
source_dir=${2:?usage: serve_api_test.sh LAYERSCAN_BINARY SOURCE_DIR}
for tool in curl python3; do
  command -v "$tool" >/dev/null || { echo "skipped: $tool is not installed"; exit 77; }
done
demo="$source_dir/daemon/demo"
work=$(mktemp -d /tmp/layerscan-serve-api.XXXXXX)
server_pid=""
cleanup() {
  if [ -n "$server_pid" ] && kill -0 "$server_pid" 2>/dev/null; then
    kill -TERM "$server_pid"
    for _ in $(seq 100); do kill -0 "$server_pid" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$server_pid" 2>/dev/null || true
    wait "$server_pid" 2>/dev/null || true
  fi
  rm -rf "$work"
}
trap cleanup EXIT
# KEEP_GOING=1 reports every failure instead of stopping at the first (to see what an older build gets wrong).
failures=0
fail() {
  echo "FAIL: $*"
  if [ "${KEEP_GOING:-0}" = 1 ]; then failures=$((failures + 1)); return 0; fi
  echo "--- serve log:"; tail -40 "$work/serve.log" || true; exit 1
}

# Starts `layerscan serve` on a free port; sets server_pid and base.
start_server() {
  "$layerscan" serve --virtual --http-port 0 "$@" 2>"$work/serve.log" &
  server_pid=$!
  for _ in $(seq 100); do
    port=$(sed -n 's|.*layerscan serve: http://127.0.0.1:\([0-9]*\)/.*|\1|p' "$work/serve.log")
    [ -n "$port" ] && break
    kill -0 "$server_pid" 2>/dev/null || fail "layerscan serve exited at start"
    sleep 0.1
  done
  [ -n "$port" ] || fail "layerscan serve did not report its port"
  base="http://127.0.0.1:$port"
}
stop_server() {
  kill -TERM "$server_pid"
  local status=0
  wait "$server_pid" || status=$?
  server_pid=""
  [ "$status" -eq 0 ] || fail "layerscan serve exited with $status on SIGTERM"
}

# status METHOD URL [curl options...]: prints the HTTP status, the body goes to $work/body.
status() {
  local method=$1 url=$2
  shift 2
  curl -s -o "$work/body" -w '%{http_code}' -X "$method" "$@" "$url"
}
expect() {  # expect STATUS WHAT METHOD URL [curl options...]
  local want=$1 what=$2
  shift 2
  local got
  got=$(status "$@")
  [ "$got" = "$want" ] || fail "$what: HTTP $got, expected $want: $(head -c 300 "$work/body" | tr -cd '[:print:]')"
  echo "ok: $what -> $got $(head -c 160 "$work/body" | tr -cd '[:print:]')"
}
json() {  # json EXPRESSION: evaluates a Python expression over the last body (as `d`)
  python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print($1)" "$work/body"
}

key=serve-api-test-key
start_server --data "$work/data" --api-key "$key" --speedup 5000 --scan 5 --max-upload-mb 1
auth=(-H "X-Api-Key: $key")

# PrusaSlicer's connection test: GET /api/version with the key; its "text" must start with "OctoPrint".
expect 200 "version check" GET "$base/api/version" "${auth[@]}"
[ "$(json 'd["text"].startswith("OctoPrint") and d["api"] == "0.1"')" = True ] || fail "version text: $(cat "$work/body")"
expect 403 "version check with a wrong key" GET "$base/api/version" -H "X-Api-Key: not-the-key"

# A slicer without (or with the wrong) key: refused before anything is stored.
expect 401 "upload without a key" POST "$base/api/files/local" -F "file=@$demo/demo_step.gcode" -F print=true
expect 403 "upload with a wrong key" POST "$base/api/files/local" -H "X-Api-Key: wrong" -F "file=@$demo/demo_step.gcode"
expect 401 "job command without a key" POST "$base/api/job" -H "Content-Type: application/json" -d '{"command":"start"}'
[ -z "$(ls -A "$work/data/uploads")" ] || fail "a refused upload left files: $(ls -A "$work/data/uploads")"

# Names that would escape the upload folder or hide in it.
expect 400 "../ in the file name" POST "$base/api/files/local" "${auth[@]}" -F "file=@$demo/demo_step.gcode;filename=../evil.gcode"
expect 400 "slash in the file name" POST "$base/api/files/local" "${auth[@]}" -F "file=@$demo/demo_step.gcode;filename=sub/evil.gcode"
expect 400 "hidden file name" POST "$base/api/files/local" "${auth[@]}" -F "file=@$demo/demo_step.gcode;filename=.evil.gcode"
expect 415 "not a G-code or STL file" POST "$base/api/files/local" "${auth[@]}" -F "file=@$demo/demo_step.gcode;filename=evil.sh"
[ ! -e "$work/data/evil.gcode" ] && [ ! -e "$work/evil.gcode" ] || fail "../evil.gcode was written outside uploads/"

# 2 MB against --max-upload-mb 1.
head -c 2097152 /dev/zero | tr '\0' 'G' >"$work/big.gcode"
expect 413 "2 MB upload with a 1 MB limit" POST "$base/api/files/local" "${auth[@]}" -F "file=@$work/big.gcode"
[ "$(json '"error" in d')" = True ] || fail "413 without a JSON error"
[ -z "$(ls -A "$work/data/uploads")" ] || fail "the oversize upload left files: $(ls -A "$work/data/uploads")"
# The same without "Expect: 100-continue" (Cura, most scripts): 413 too, not "truncated multipart body".
expect 413 "2 MB upload with a 1 MB limit, no Expect header" POST "$base/api/files/local" "${auth[@]}" -H "Expect:" -F "file=@$work/big.gcode"
[ -z "$(ls -A "$work/data/uploads")" ] || fail "the oversize upload left files: $(ls -A "$work/data/uploads")"

# Keys only in headers; the Host header must name this service (no DNS rebinding); security headers.
expect 401 "the key in the URL is not taken" POST "$base/api/connection?apikey=$key" -H "Content-Type: application/json" -d '{"command":"connect"}'
expect 403 "a foreign Host header (DNS rebinding)" GET "$base/api/layerscan/state" -H "Host: rebind.example:$port"
expect 403 "a foreign Host header, even with the key" GET "$base/api/version" "${auth[@]}" -H "Host: rebind.example"
expect 200 "Host localhost" GET "$base/api/version" "${auth[@]}" -H "Host: localhost:$port"
headers=$(curl -s -D - -o /dev/null "$base/")
for header in "X-Frame-Options: DENY" "Content-Security-Policy: default-src 'self'" "X-Content-Type-Options: nosniff"; do
  grep -qi "^$header" <<<"$headers" || fail "the page is served without '$header': $headers"
done
echo "ok: security headers on the page"
# 250 clients that connect and never finish a request (httplib's old fixed pool had 216 threads): the service
# still answers everyone else (bench/bench_service_connections.py measures how fast).
python3 - "$port" "$key" <<'PY' || fail "the service did not answer while 250 slow clients held connections"
import http.client, socket, sys
port, key = int(sys.argv[1]), sys.argv[2]
slow = []
for index in range(250):
    sock = socket.create_connection(("127.0.0.1", port), timeout=5)
    sock.sendall(b"GET /api/version HTTP/1.1\r\nHost: 127.0.0.1\r\n")
    slow.append(sock)
connection = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
connection.request("GET", "/api/version", headers={"X-Api-Key": key})
status = connection.getresponse().status
for sock in slow:
    sock.close()
sys.exit(0 if status == 200 else 1)
PY
echo "ok: /api/version answered with 250 slow clients connected"
# A second service on the same data folder is refused (two daemons would corrupt each other's jobs).
if timeout 10 "$layerscan" serve --virtual --http-port 0 --data "$work/data" --api-key "$key" 2>"$work/second.log"; then
  fail "a second serve on the same data folder started"
fi
grep -q "in use by another layerscan serve (pid $server_pid)" "$work/second.log" || fail "second serve: $(cat "$work/second.log")"
echo "ok: a second serve on the same data folder: $(tail -1 "$work/second.log")"

# A plain upload (no print): kept, nothing starts.
expect 201 "G-code upload without print" POST "$base/api/files/local" "${auth[@]}" -F "file=@$demo/demo_step.gcode"
[ "$(json 'd["files"]["local"]["name"] == "demo_step.gcode" and not d["effectivePrint"]')" = True ] || fail "upload body: $(cat "$work/body")"

# Cura's OctoPrint plugin: multipart with select/print fields (here the model, not printed).
expect 201 "STL upload (Cura style fields)" POST "$base/api/files/local" "${auth[@]}" -F "select=false" -F "print=false" -F "file=@$demo/demo_step.stl"
# PrusaSlicer: fields print and path, then the file part; print=true starts the job.
expect 201 "G-code upload with print=true (PrusaSlicer style)" POST "$base/api/files/local" "${auth[@]}" -F "print=true" -F "path=" -F "file=@$demo/demo_step.gcode"
[ "$(json 'd["done"] and d["effectivePrint"] and d["files"]["local"]["origin"] == "local"')" = True ] || fail "upload answer: $(cat "$work/body")"

expect 200 "state" GET "$base/api/layerscan/state"
[ "$(json 'd["job"]["model"] == "demo_step.stl" and d["job"]["printed_by"] == "layerscan"')" = True ] || fail "the job's model: $(cat "$work/body")"
expect 409 "start while printing" POST "$base/api/job" "${auth[@]}" -H "Content-Type: application/json" -d '{"command":"start"}'
# The running job's files stay as they are until it ends.
expect 409 "deleting the running job's model" DELETE "$base/api/files/local/demo_step.stl" "${auth[@]}"
expect 409 "replacing the running job's model" POST "$base/api/files/local" "${auth[@]}" -F "file=@$demo/demo_step.stl"
expect 409 "replacing the running job's G-code" POST "$base/api/files/local" "${auth[@]}" -F "file=@$demo/demo_step.gcode"
expect 200 "printer state" GET "$base/api/printer"
[ "$(json 'd["state"]["flags"]["operational"] and "tool0" in d["temperature"]')" = True ] || fail "printer: $(cat "$work/body")"
expect 200 "connection" GET "$base/api/connection"

# The job runs on the virtual printer; poll /api/job as the slicers' monitors do.
deadline=$((SECONDS + 120))
heated=False
while :; do
  # The firmware's temperatures reach /api/printer (M109 S200 at the start of the file).
  if [ "$heated" != True ]; then
    expect 200 "printer" GET "$base/api/printer" >/dev/null
    heated=$(json 'd["temperature"]["tool0"]["target"] == 200 and d["temperature"]["tool0"]["actual"] > 150')
  fi
  expect 200 "job" GET "$base/api/job" >/dev/null
  state=$(json 'd["state"] + " " + d.get("layerscan", {}).get("state", "")')
  [ "$state" = "Operational finished" ] && break
  case "$state" in *failed*|*stopped*) fail "the job ended: $(cat "$work/body")" ;; esac
  [ $SECONDS -lt $deadline ] || fail "the job did not finish in 120 s: $(cat "$work/body")"
  # At 5000x the hotend is at its target for a few seconds of wall time: poll often enough to see it on a
  # loaded machine.
  sleep 0.1
done
echo "ok: job finished: $(head -c 300 "$work/body")"
[ "$heated" = True ] || fail "/api/printer never showed the hotend at its M109 S200 target during the job"

report=$(ls "$work"/data/jobs/*/report.json)
[ "$(python3 -c 'import json,sys; d=json.load(open(sys.argv[1])); print(d["state"] == "finished" and d["layers_scanned"] >= 5 and all(l["scanned"] for l in d["layers"]))' "$report")" = True ] \
  || fail "report.json: $(head -c 600 "$report")"
job_id=$(basename "$(dirname "$report")")
expect 200 "job history" GET "$base/api/layerscan/jobs"
[ "$(json "d['jobs'][0]['id'] == '$job_id' and d['jobs'][0]['layers_scanned'] >= 5")" = True ] || fail "history: $(cat "$work/body")"
expect 200 "state after the job" GET "$base/api/layerscan/state"
[ "$(json 'd["job"]["layers_unscanned"] == 0 and d["job"]["unscanned"] == [] and d["job"]["defect_count"] == 0')" = True ] \
  || fail "the finished job's unscanned layers and defects: $(head -c 600 "$work/body")"
expect 200 "job report.json" GET "$base/api/layerscan/jobs/$job_id"
[ "$(json 'len([l for l in d["layers"] if l["scanned"]])')" -ge 5 ] || fail "report through the API: $(head -c 300 "$work/body")"
expect 200 "deviation picture of layer 5" GET "$base/api/layerscan/jobs/$job_id/layers/5/deviation.png"
[ "$(head -c 4 "$work/body" | od -An -tx1 | tr -d ' ')" = "89504e47" ] || fail "layers/5/deviation.png is not a PNG"
expect 200 "report.html" GET "$base/api/layerscan/jobs/$job_id/report.html"
expect 404 "unknown job" GET "$base/api/layerscan/jobs/no-such-job"
expect 404 "job file outside the job folder" GET "$base/api/layerscan/jobs/$job_id/..%2F..%2Fapi_key"
expect 200 "calibration in force" GET "$base/api/layerscan/calibration"
[ "$(json 'd["geometry"]["baseline_mm"]')" = 37.3 ] || fail "calibration: $(cat "$work/body")"
expect 409 "cancel with no job" POST "$base/api/job" "${auth[@]}" -H "Content-Type: application/json" -d '{"command":"cancel"}'
expect 400 "unknown job command" POST "$base/api/job" "${auth[@]}" -H "Content-Type: application/json" -d '{"command":"explode"}'
stop_server

# Without --api-key: a key is generated on first start, kept 0600, and works.
start_server --data "$work/data-generated" --speedup 5000
key_file="$work/data-generated/api_key"
grep -q "API key file: $key_file" "$work/serve.log" || fail "the key file's path is not logged"
[ "$(stat -c %a "$key_file")" = 600 ] || fail "api_key has mode $(stat -c %a "$key_file")"
generated=$(cat "$key_file")
[[ "$generated" =~ ^[0-9a-f]{32}$ ]] || fail "generated key '$generated' is not 32 hex digits"
expect 204 "connect with the generated key" POST "$base/api/connection" -H "X-Api-Key: $generated" -H "Content-Type: application/json" -d '{"command":"connect"}'
expect 403 "the first server's key" POST "$base/api/connection" -H "X-Api-Key: $key" -H "Content-Type: application/json" -d '{"command":"connect"}'
stop_server
start_server --data "$work/data-generated" --speedup 5000
[ "$(cat "$key_file")" = "$generated" ] || fail "the key changed on the second start"
stop_server

# A symbolic link as the key file is refused, and its target left alone.
mkdir -p "$work/data-link"
echo "0123456789abcdef" >"$work/elsewhere"
chmod 644 "$work/elsewhere"
ln -s "$work/elsewhere" "$work/data-link/api_key"
if timeout 10 "$layerscan" serve --virtual --http-port 0 --data "$work/data-link" 2>"$work/link.log"; then fail "serve followed a linked api_key"; fi
grep -q "api_key: is a symbolic link; refusing to follow it" "$work/link.log" || fail "linked key: $(cat "$work/link.log")"
[ "$(stat -c %a "$work/elsewhere")" = 644 ] || fail "the link's target was chmodded"
echo "ok: a linked api_key is refused"

# A job whose service was killed is not "running" forever: the next start marks it interrupted.
python3 - "$report" <<'PY'
import json, sys
report = json.load(open(sys.argv[1]))
report["state"] = "running"  # as a SIGKILL mid-print leaves it
json.dump(report, open(sys.argv[1], "w"))
PY
start_server --data "$work/data" --api-key "$key" --speedup 5000
expect 200 "job history after a killed job" GET "$base/api/layerscan/jobs"
[ "$(json "[j['state'] for j in d['jobs'] if j['id'] == '$job_id']")" = "['interrupted']" ] || fail "stale job: $(cat "$work/body")"
stop_server

# From another machine: a client in a network namespace of our own (skipped where namespaces cannot be made).
netns=ls-api-$$
veth=lsv$$
if ip netns add "$netns" 2>/dev/null; then
  trap 'status=$?; cleanup; ip netns del "$netns" 2>/dev/null || true; ip link del "${veth}a" 2>/dev/null || true; exit $status' EXIT
  ip link add "${veth}a" type veth peer name "${veth}b"
  ip link set "${veth}b" netns "$netns"
  ip addr add 10.203.77.1/30 dev "${veth}a" && ip link set "${veth}a" up
  ip netns exec "$netns" ip addr add 10.203.77.2/30 dev "${veth}b"
  ip netns exec "$netns" ip link set "${veth}b" up
  "$layerscan" serve --virtual --bind 10.203.77.1 --http-port 0 --data "$work/data" --api-key "$key" 2>"$work/serve.log" &
  server_pid=$!
  for _ in $(seq 100); do
    port=$(sed -n 's|.*layerscan serve: http://10.203.77.1:\([0-9]*\)/.*|\1|p' "$work/serve.log")
    [ -n "$port" ] && break
    sleep 0.1
  done
  [ -n "$port" ] || fail "serve on 10.203.77.1 did not report its port"
  remote="http://10.203.77.1:$port"
  far() { ip netns exec "$netns" "$@"; }
  rexpect() {  # rexpect STATUS WHAT METHOD URL [curl options...], from the namespace
    local want=$1 what=$2 method=$3 url=$4
    shift 4
    local got
    got=$(far curl -s -o "$work/body" -w '%{http_code}' -X "$method" "$@" "$url")
    [ "$got" = "$want" ] || fail "remote $what: HTTP $got, expected $want: $(head -c 300 "$work/body" | tr -cd '[:print:]')"
    echo "ok: remote $what -> $got"
  }
  rexpect 200 "page without a key" GET "$remote/"
  rexpect 401 "download without a key" GET "$remote/downloads/files/local/demo_step.gcode"
  rexpect 401 "version without a key" GET "$remote/api/version"
  rexpect 401 "job report without a key" GET "$remote/api/layerscan/jobs/$job_id/report.html"
  rexpect 200 "download with the key" GET "$remote/downloads/files/local/demo_step.gcode" -H "X-Api-Key: $key"
  rexpect 200 "a session for the page" POST "$remote/api/layerscan/session" -H "X-Api-Key: $key" -d '' -c "$work/cookies"
  grep -q "layerscan_session" "$work/cookies" || fail "no session cookie: $(cat "$work/cookies")"
  rexpect 200 "job report with the session cookie" GET "$remote/api/layerscan/jobs/$job_id/report.html" -b "$work/cookies"
  rexpect 401 "a change with the session cookie only" POST "$remote/api/connection" -b "$work/cookies" -H "Content-Type: application/json" -d '{"command":"connect"}'
  rexpect 401 "a made-up session cookie" GET "$remote/api/layerscan/state" -b "layerscan_session=0123456789abcdef"
  stop_server
else
  echo "skipped: access from another address (cannot create a network namespace here)"
fi
[ "$failures" -eq 0 ] || { echo "$failures failures"; exit 1; }
echo "PASS"
