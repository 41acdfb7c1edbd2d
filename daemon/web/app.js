// layerscan's live page: the state from /api/layerscan/state, then live from the event stream
// (/api/layerscan/events: state, progress, layer, defect). No framework, no build step.
'use strict';

const $ = (id) => document.getElementById(id);
const KEY_STORAGE = 'layerscan.apiKey';
let apiKey = localStorage.getItem(KEY_STORAGE) || '';
let currentJob = null;   // id of the job whose layers are shown
const shownLayers = new Set();
const shownDefects = new Set();  // the sightings shown (layer, place, type), each once
// Each physical defect once, as the report lists it: a sighting carries the id of its track (inspect's
// DefectTracker, "track"); one without (an older daemon) continues a group of its type within TRACK_RADIUS_MM of
// where that was last seen.
const TRACK_RADIUS_MM = 3.0;
let defectGroups = [];
// Scan time of the shown job's scanned layers: what they took and what the plan estimated (seconds).
const scanTime = { actual: 0, planned: 0 };

function pad4(n) { return String(n).padStart(4, '0'); }
function fixed(x, digits) { return typeof x === 'number' ? x.toFixed(digits) : '—'; }
function element(tag, text, attributes = {}) {
  const node = document.createElement(tag);
  if (text !== undefined && text !== null) node.textContent = text;
  for (const [name, value] of Object.entries(attributes)) node.setAttribute(name, value);
  return node;
}
function showError(message) { $('error').textContent = message || ''; }
// Images, report links and the event stream cannot send a header: with a key, the page opens a session once
// (the key in a header) and the browser then sends its cookie. The key never goes into a URL.
async function openSession() {
  if (!apiKey) return;
  const response = await fetch('/api/layerscan/session', { method: 'POST', headers: { 'X-Api-Key': apiKey } });
  if (!response.ok) showError('the stored API key was refused (' + response.status + ')');
}

function askKey() {
  const key = window.prompt('layerscan API key (printed in the log of `layerscan serve`, file DATA/api_key):', apiKey);
  if (key === null) return false;
  apiKey = key.trim();
  localStorage.setItem(KEY_STORAGE, apiKey);
  if (apiKey !== '') openSession();
  return apiKey !== '';
}

// Calls the API; asks for the key once when a request needs it (401) or the stored one is wrong (403).
async function api(method, path, body, asked = false) {
  const options = { method, headers: {} };
  if (apiKey) options.headers['X-Api-Key'] = apiKey;
  if (body instanceof FormData) {
    options.body = body;
  } else if (body !== undefined) {
    options.headers['Content-Type'] = 'application/json';
    options.body = JSON.stringify(body);
  }
  const response = await fetch(path, options);
  if ((response.status === 401 || response.status === 403) && !asked) {
    if (askKey()) return api(method, path, body, true);
  }
  const text = await response.text();
  const data = text ? JSON.parse(text) : null;
  if (!response.ok) throw new Error((data && data.error) || response.statusText);
  return data;
}

function layerUrl(job, index, image) { return `/api/layerscan/jobs/${job}/layers/${pad4(index)}/${image}`; }

function renderState(state) {
  const printer = state.printer;
  $('printer-state').textContent = printer.state;
  $('printer-state').className = 'badge ' + printer.state;
  $('printer-description').textContent = printer.description;
  const job = state.job;
  $('pause').textContent = job && (job.state === 'paused' || job.state === 'pausing') ? 'Resume' : 'Pause';
  $('pause').disabled = !(job && job.running);
  $('cancel').disabled = !(job && job.running);
  $('start').disabled = printer.busy;
  $('calibrate').disabled = printer.busy;
  if (!job) return;
  $('job-file').textContent = job.file + (job.model ? ' (model ' + job.model + ')' : '');
  $('job-state').textContent = job.state;
  $('job-layer').textContent = job.layer >= 0 ? job.layer : '—';
  $('job-layer-count').textContent = job.layer_count;
  $('job-scanned').textContent = job.layers_scanned;
  $('job-defects').textContent = job.defect_count;
  showUnscanned(job.layers_unscanned ?? 0, job.unscanned ?? []);
  $('job-alerts').replaceChildren(...(job.alerts ?? []).map((alert) => element('li', alert)));
  $('job-progress').value = job.completion;
  $('job-message').textContent = job.message;
  $('job-report').href = job.report;
  $('job-report').hidden = false;
  if (job.id !== currentJob) showJob(job);
  if (job.latest_layer) showLatest(job.latest_layer);
  for (const defect of job.defects) addDefect(defect);
  if (defectGroups.length) $('job-defects').textContent = defectGroups.length;  // physical defects, not sightings
  if (!job.running) loadHistory();
}

// The layers due a scan that did not get one: their count, and why (grouped by reason) in its tooltip.
function showUnscanned(count, groups) {
  $('job-unscanned').textContent = count;
  $('job-unscanned').title = groups.map((g) => `layers ${g.layers.join(', ')}: ${g.example}`).join('\n');
}

// A new job (or the page opened mid-job): start its lists from its report so far.
async function showJob(job) {
  currentJob = job.id;
  shownLayers.clear();
  shownDefects.clear();
  scanTime.actual = 0;
  scanTime.planned = 0;
  $('job-scan-time').textContent = '—';
  defectGroups = [];
  $('layers').replaceChildren();
  $('defects').replaceChildren();
  $('no-defects').hidden = false;
  try {
    const report = await api('GET', `/api/layerscan/jobs/${job.id}`);
    for (const layer of report.layers || []) {
      addLayer(Object.assign({ job: job.id }, layer));
      for (const defect of layer.defects) addDefect(Object.assign({ job: job.id, layer: layer.index, z_mm: layer.z_mm }, defect));
    }
  } catch (error) {
    // No report before the first layer: the events fill the lists.
  }
}

function showLatest(layer) {
  addLayer(layer);
  if (layer.job !== currentJob) return;
  $('latest-layer-number').textContent = layer.index;
  $('latest-layer-summary').textContent = layer.scanned
    ? `z ${fixed(layer.z_mm, 2)} mm, coverage ${fixed(100 * layer.coverage, 0)} %, median deviation ` +
      `${fixed(layer.median_deviation_mm, 3)} mm, ${layer.defects.length} defect(s)`
    : `not scanned: ${layer.unscanned_reason}`;
  if (layer.images && layer.images.deviation) {
    const measured = layerUrl(layer.job, layer.index, layer.images.measured);
    const deviation = layerUrl(layer.job, layer.index, layer.images.deviation);
    if ($('latest-deviation').getAttribute('src') !== deviation) {
      $('latest-measured').src = measured;
      $('latest-deviation').src = deviation;
      $('latest-deviation').dataset.layer = layer.index;
    }
  }
}

function addLayer(layer) {
  if (layer.job !== currentJob || shownLayers.has(layer.index)) return;
  shownLayers.add(layer.index);
  const row = element('tr', null, { 'data-layer': layer.index, 'data-scanned': layer.scanned ? 1 : 0 });
  if (layer.defects.length) row.className = 'has-defect';
  row.append(element('td', layer.index, { class: 'num' }), element('td', fixed(layer.z_mm, 2), { class: 'num' }),
             element('td', layer.scanned ? fixed(100 * layer.coverage, 0) + ' %' : 'not scanned', { class: 'num' }),
             element('td', layer.scanned ? fixed(layer.median_deviation_mm, 3) : '—', { class: 'num' }),
             element('td', layer.defects.length, { class: 'num' }),
             element('td', layer.scanned ? `${fixed(layer.scan_seconds, 1)} (${fixed(layer.estimated_scan_seconds, 1)})`
                                         : '—', { class: 'num scan-time' }));
  if (layer.scanned && typeof layer.scan_seconds === 'number') {
    scanTime.actual += layer.scan_seconds;
    scanTime.planned += typeof layer.estimated_scan_seconds === 'number' ? layer.estimated_scan_seconds : 0;
    $('job-scan-time').textContent = `${fixed(scanTime.actual, 1)} s (planned ${fixed(scanTime.planned, 1)} s)`;
  }
  // Newest first.
  $('layers').prepend(row);
}

function addDefect(defect) {
  if (defect.job !== currentJob) return;
  const key = `${defect.layer}:${fixed(defect.centroid_mm[0], 1)}:${fixed(defect.centroid_mm[1], 1)}:${defect.type}`;
  if (shownDefects.has(key)) return;
  shownDefects.add(key);
  $('no-defects').hidden = true;
  let group = defect.track !== undefined
    ? defectGroups.find((g) => g.job === defect.job && g.track === defect.track)
    : defectGroups.find((g) => g.track === undefined && g.type === defect.type &&
      Math.hypot(g.centroid_mm[0] - defect.centroid_mm[0], g.centroid_mm[1] - defect.centroid_mm[1]) <= TRACK_RADIUS_MM);
  if (!group) {
    group = { job: defect.job, track: defect.track, type: defect.type, first: defect.layer, first_z_mm: defect.z_mm, layers: new Set(), area_mm2: 0,
              worst_mm: 0, item: element('li'), thumbnail: element('img'), text: element('span') };
    const link = element('a', null, { target: '_blank' });
    link.append(group.thumbnail);
    group.item.append(link, group.text);
    defectGroups.push(group);
    $('defects').prepend(group.item);
  }
  group.layers.add(defect.layer);
  group.last = Math.max(group.last ?? defect.layer, defect.layer);
  group.centroid_mm = defect.centroid_mm;
  if (Math.abs(defect.max_deviation_mm) > Math.abs(group.worst_mm)) group.worst_mm = defect.max_deviation_mm;
  if (defect.area_mm2 >= group.area_mm2) {  // the picture of the layer where it is largest
    group.area_mm2 = defect.area_mm2;
    group.thumbnail.src = layerUrl(defect.job, defect.layer, 'deviation.png');
    group.thumbnail.alt = `layer ${defect.layer} deviation`;
    group.thumbnail.parentElement.href = group.thumbnail.src;
  }
  group.item.setAttribute('data-layer', group.first);
  const seen = group.layers.size > 1 ? `, seen on ${group.layers.size} scans up to layer ${group.last}` : '';
  group.text.textContent =
    `layer ${group.first} (z ${fixed(group.first_z_mm, 2)} mm): ${group.type.replace(/_/g, ' ')} at ` +
    `(${fixed(group.centroid_mm[0], 1)}, ${fixed(group.centroid_mm[1], 1)}) mm${seen}, up to ` +
    `${fixed(group.area_mm2, 1)} mm², ${group.worst_mm > 0 ? '+' : ''}${fixed(group.worst_mm, 2)} mm`;
  $('job-defects').textContent = defectGroups.length;
}

async function loadHistory() {
  try {
    const history = await api('GET', '/api/layerscan/jobs');
    const rows = history.jobs.map((job) => {
      const row = element('tr', null, { 'data-job': job.id });
      const link = element('a', 'report', { href: job.report, target: '_blank' });
      const report = element('td');
      report.append(link);
      row.append(element('td', job.started_at.replace('T', ' ').slice(0, 19)), element('td', job.file),
                 element('td', job.state), element('td', `${job.layers_scanned} / ${job.layer_count}`, { class: 'num' }),
                 element('td', job.defect_count, { class: 'num' }), report);
      return row;
    });
    $('history').replaceChildren(...rows);
  } catch (error) {
    showError('history: ' + error.message);
  }
}

async function loadFiles() {
  try {
    const files = await api('GET', '/api/files/local');
    const select = $('start-file');
    const chosen = select.value;
    select.replaceChildren(...files.files.filter((file) => file.type === 'machinecode')
      .map((file) => element('option', file.name, { value: file.name })));
    if (chosen) select.value = chosen;
  } catch (error) {
    showError('files: ' + error.message);
  }
}

// The calibration in force and the latest z-step run (GET /api/layerscan/calibration, "calibration" events).
function renderZSteps(run) {
  if (!run) return;
  $('calibration-state').textContent = run.state;
  const running = run.state === 'running';
  $('calibration-progress').hidden = !running;
  if (running && run.frames_total) $('calibration-progress').value = (100 * run.frames) / run.frames_total;
  if (!running) $('calibration-summary').textContent = run.summary || run.message || '';
}

async function loadCalibration() {
  try {
    const calibration = await api('GET', '/api/layerscan/calibration');
    $('calibration-file').textContent = calibration.calibration_file || "the profile's geometry";
    renderZSteps(calibration.z_steps);
  } catch (error) {
    showError('calibration: ' + error.message);
  }
}

async function command(method, path, body) {
  showError('');
  try {
    await api(method, path, body);
  } catch (error) {
    showError(error.message);
  }
}

$('start').addEventListener('click', () => {
  const file = $('start-file').value;
  if (!file) { showError('upload a G-code file (and its STL) first'); return; }
  command('POST', '/api/layerscan/jobs', { file });
});
$('pause').addEventListener('click', () =>
  command('POST', '/api/layerscan/job/' + ($('pause').textContent === 'Resume' ? 'resume' : 'pause')));
$('cancel').addEventListener('click', () => {
  if (window.confirm('Cancel the print? The head is parked safely and the results so far are kept.')) {
    command('POST', '/api/layerscan/job/cancel');
  }
});
$('calibrate').addEventListener('click', () => {
  if (window.confirm("Calibrate from the printer's own Z? It homes and steps the head through known heights over " +
                     "the bed's centre: the bed there must be bare.")) {
    command('POST', '/api/layerscan/calibration/z-steps', {});
  }
});
$('upload-form').addEventListener('submit', async (event) => {
  event.preventDefault();
  const input = $('upload-file');
  if (!input.files.length) return;
  const form = new FormData();
  form.append('file', input.files[0]);
  await command('POST', '/api/files/local', form);
  input.value = '';
  loadFiles();
});

function connect() {
  const events = new EventSource('/api/layerscan/events');
  events.addEventListener('open', () => { $('live').textContent = '● live'; });
  events.addEventListener('error', () => { $('live').textContent = '○ reconnecting'; });  // EventSource retries
  events.addEventListener('state', (event) => renderState(JSON.parse(event.data)));
  events.addEventListener('progress', (event) => {
    const progress = JSON.parse(event.data);
    if (progress.job !== currentJob) return;
    $('job-layer').textContent = progress.layer;
    $('job-layer-count').textContent = progress.layer_count;
    $('job-progress').value = progress.completion;
  });
  events.addEventListener('layer', (event) => {
    const layer = JSON.parse(event.data);
    showLatest(layer);
    $('job-scanned').textContent = document.querySelectorAll('#layers tr[data-scanned="1"]').length;
  });
  events.addEventListener('defect', (event) => {
    addDefect(JSON.parse(event.data));
  });
  events.addEventListener('unscanned', (event) => {
    const unscanned = JSON.parse(event.data);
    if (unscanned.job !== currentJob) return;
    $('job-unscanned').textContent = Number($('job-unscanned').textContent) + 1;
  });
  events.addEventListener('calibration', (event) => {
    const run = JSON.parse(event.data);
    if (run.state === 'running') renderZSteps(run); else loadCalibration();
  });
  events.addEventListener('alert', (event) => {
    const alert = JSON.parse(event.data);
    if (alert.job === currentJob) $('job-alerts').append(element('li', alert.alert));
  });
}

openSession().finally(() => {
  loadFiles();
  loadHistory();
  loadCalibration();
  connect();
});
