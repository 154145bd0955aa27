// The slicerd dashboard: one page, no framework. It draws the daemon's
// snapshot (GET /api/slicerd/status) and redraws it on every "status" event
// of the Server-Sent Events stream (/api/slicerd/events), and on every "slicing"
// job event (a slicing's stage and fraction, a few times a second). Every request it
// makes carries the API key it was given: the page's own ?apikey=, else the
// one typed in the header (kept in this browser only) -- as X-Api-Key on a
// fetch, as ?apikey= where the browser sends no headers (EventSource, <img>).
"use strict";

const API = "/api/slicerd";
const keyInput = document.getElementById("api-key");
const pageKey = new URLSearchParams(location.search).get("apikey");
keyInput.value = pageKey || localStorage.getItem("slicerd-api-key") || "";
keyInput.addEventListener("change", () => {
  localStorage.setItem("slicerd-api-key", keyInput.value);
  refresh();
  connect();
  drawAppKeys();
});

function keyHeaders(headers) {
  return keyInput.value ? Object.assign({"X-Api-Key": keyInput.value}, headers) : (headers || {});
}

function withKey(url) {
  if (!keyInput.value) return url;
  return url + (url.includes("?") ? "&" : "?") + `apikey=${encodeURIComponent(keyInput.value)}`;
}

function get(url) {
  return fetch(url, {headers: keyHeaders()});
}

let shownJob = null;

function el(tag, attrs, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs || {})) {
    if (name === "onclick") node.addEventListener("click", value);
    else if (value !== null && value !== undefined) node.setAttribute(name, value);
  }
  for (const child of children) {
    if (child === null || child === undefined) continue;
    node.append(child instanceof Node ? child : String(child));
  }
  return node;
}

function duration(seconds) {
  if (seconds === null || seconds === undefined) return "–";
  const s = Math.round(seconds);
  const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60), r = s % 60;
  const two = (n) => String(n).padStart(2, "0");
  return h ? `${h}:${two(m)}:${two(r)}` : `${m}:${two(r)}`;
}

// a slicing's progress (gcode.progress.StageProgress): "toolpaths 43 % · 0:05 left"
function stageText(s) {
  if (!s) return "";
  let text = s.stage;
  if (s.fraction !== null && s.fraction !== undefined) text += ` ${Math.round(100 * s.fraction)} %`;
  if (s.eta_s !== null && s.eta_s !== undefined) text += ` · ${duration(s.eta_s)} left`;
  return text;
}

function temperature(temps, name) {
  const t = temps && temps[name];
  if (!t) return "–";
  return `${t.actual_c.toFixed(1)}` + (t.target_c !== null && t.target_c !== undefined ? ` / ${t.target_c.toFixed(0)}` : "") + " °C";
}

function say(text, ok) {
  const box = document.getElementById("message");
  box.textContent = text || "";
  box.style.color = ok ? "#2a6" : "#a33";
}

async function act(path, body) {
  const headers = keyHeaders(body === undefined ? {} : {"Content-Type": "application/json"});
  try {
    const reply = await fetch(API + path, {method: "POST", headers,
                                           body: body === undefined ? undefined : JSON.stringify(body)});
    const data = await reply.json();
    say(data.error || data.message, !data.error);
  } catch (err) {
    say(`${path}: ${err}`);
  }
}

// per printer, the nodes kept across redraws (a chart's canvas, the layer view, the
// thumbnail: redrawn, not made again, on every status)
const cards = {};

function cardParts(name) {
  if (!cards[name]) {
    cards[name] = {chart: el("canvas", {class: "chart", "data-field": "chart"}),
                   layer: el("canvas", {class: "layer-view", "data-field": "layer-view"}),
                   thumb: el("img", {class: "thumb", alt: "the part printing", "data-field": "thumbnail"}),
                   thumbJob: null};
    cards[name].thumb.onerror = () => { cards[name].thumb.hidden = true; };
  }
  return cards[name];
}

function drawPrinters(printers) {
  const box = document.getElementById("printers");
  box.replaceChildren();
  if (!printers.length) box.append(el("p", {class: "muted"}, "no printer (slice only)"));
  for (const p of printers) {
    const progress = p.progress || {};
    const printing = p.job !== null && p.job !== undefined;
    const only = (state) => (p.state === state ? null : "");   // enabled in that state only
    const percent = printing && progress.percent !== undefined ? progress.percent : 0;
    const stateClass = p.state.startsWith("waiting") ? "waiting" : p.state;
    const layer = p.layer ? `layer ${p.layer} of ${p.layers}` : (p.layers ? `– of ${p.layers} layers` : "");
    const parts = cardParts(p.name);
    if (printing && parts.thumbJob !== p.job) {
      parts.thumbJob = p.job;
      parts.thumb.hidden = false;
      parts.thumb.src = withKey(`${API}/jobs/${p.job}/thumbnail.png`);
    }
    parts.thumb.hidden = parts.thumb.hidden || !printing;
    const held = (lastSnapshot ? lastSnapshot.queue : []).filter((row) => row.hold && row.printer === p.name);
    const waiting = p.state === "waiting for bed clear" || (held.length && !printing);
    const card = el("div", {class: "printer", "data-printer": p.name},
      el("div", {class: "info"},
        el("h3", {}, p.name, " ", el("span", {class: "muted"}, p.port)),
        el("div", {}, el("span", {class: `state ${stateClass}`, "data-field": "state"}, p.state),
           p.offline_reason ? el("span", {class: "muted"}, ` (${p.offline_reason})`) : null,
           p.halted ? el("span", {class: "muted", "data-field": "halted"}, ` (${p.halted.reason})`) : null),
        p.notice ? el("div", {class: "muted", "data-field": "notice"}, p.notice) : null,
        el("div", {}, "nozzle ", el("span", {"data-field": "nozzle"}, temperature(p.temperatures, "T")),
           " · bed ", el("span", {"data-field": "bed"}, temperature(p.temperatures, "B"))),
        printing ? el("div", {}, `job ${p.job} `, el("b", {}, p.file || "")) : null,
        p.slicing ? el("div", {}, `slicing job ${p.slicing.job} `, el("b", {}, p.slicing.file), ": ",
                       el("span", {"data-field": "slicing"}, stageText(p.slicing))) : null,
        el("div", {class: "bar"}, el("div", {style: `width: ${percent}%`})),
        el("div", {},
           el("span", {"data-field": "percent"}, printing ? `${percent.toFixed(1)} %` : "–"), " · ",
           el("span", {"data-field": "layer"}, layer || "–"), " · ETA ",
           el("span", {"data-field": "eta"}, printing ? duration(progress.eta_s) : "–")),
        el("div", {},
           el("button", {onclick: () => act(`/printers/${encodeURIComponent(p.name)}/pause`), disabled: only("printing")}, "pause"),
           el("button", {onclick: () => act(`/printers/${encodeURIComponent(p.name)}/resume`), disabled: only("paused")}, "resume"),
           el("button", {onclick: () => printing && act(`/jobs/${p.job}/cancel`), disabled: printing ? null : ""}, "cancel"),
           waiting ? null : el("button", {onclick: () => act(`/printers/${encodeURIComponent(p.name)}/ready`)},
              p.halted ? "reset printer" : "bed is clear"))),
      el("div", {class: "pictures"}, parts.thumb, printing && p.layer ? parts.layer : null),
      waiting ? el("div", {class: "call-to-action", "data-field": "bed-clear"},
        el("div", {}, el("b", {}, "Is the bed clear? "),
           held.length ? `${held[0].file} waits to print on ${p.name}.` : `The last print is on ${p.name}'s bed.`,
           " Take the part off, then:"),
        el("button", {onclick: () => act(`/printers/${encodeURIComponent(p.name)}/ready`)},
           held.length ? "Bed is clear: print it" : "Bed is clear")) : null,
      parts.chart,
      el("div", {class: "legend"}, el("i", {style: "background:#d62828"}), "nozzle",
         el("i", {style: "background:#1d6fb8"}), "bed", " (dashed: target; up to the last 30 minutes)"));
    dropTarget(card, p.name);
    box.append(card);
    drawChart(parts.chart, history[p.name] || []);
    if (printing && p.layer) drawLayer(parts.layer, p.job, p.layer, progress.lines_done || 0);
  }
}

// -- the temperature chart: the last 30 minutes, from /temperatures, then each status --
const HISTORY_S = 30 * 60;
const history = {};     // printer -> [{time, tool0: {actual, target}, bed: {...}}]

function remember(printers) {
  const now = Date.now() / 1000;
  for (const p of printers) {
    const t = p.temperatures;
    if (!t || (!t.T && !t.T0 && !t.B)) continue;
    const rows = history[p.name] || (history[p.name] = []);
    if (rows.length && now - rows[rows.length - 1].time < 1.5) continue;
    const nozzle = t.T0 || t.T || {}, bed = t.B || {};
    rows.push({time: now, tool0: {actual: nozzle.actual_c, target: nozzle.target_c},
               bed: {actual: bed.actual_c, target: bed.target_c}});
    while (rows.length && now - rows[0].time > HISTORY_S) rows.shift();
  }
}

async function loadHistory() {
  try {
    const data = await (await get(`${API}/temperatures`)).json();
    for (const [name, rows] of Object.entries(data.printers || {})) {
      history[name] = rows.concat(history[name] || []);
    }
    if (lastSnapshot) draw(lastSnapshot);
  } catch (err) { /* the chart fills from the stream */ }
}

function drawChart(canvas, rows) {
  const width = canvas.clientWidth || 400, height = canvas.clientHeight || 140;
  const ratio = window.devicePixelRatio || 1;
  canvas.width = width * ratio; canvas.height = height * ratio;
  const g = canvas.getContext("2d");
  g.scale(ratio, ratio);
  g.clearRect(0, 0, width, height);
  const values = rows.flatMap((r) => [r.tool0.actual, r.tool0.target, r.bed.actual, r.bed.target])
                     .filter((v) => typeof v === "number");
  const top = Math.max(50, ...values) * 1.1;
  // the time the samples cover, 2 to 30 minutes
  const now = Date.now() / 1000, left = 30;
  const span = Math.min(HISTORY_S, Math.max(120, rows.length ? now - rows[0].time : 0));
  const X = (t) => left + (width - left - 4) * (1 - (now - t) / span);
  const Y = (v) => height - 14 - (height - 20) * v / top;
  g.font = "10px system-ui, sans-serif"; g.fillStyle = "#888"; g.strokeStyle = "#eee";
  for (let v = 0; v <= top; v += top > 150 ? 50 : 25) {
    g.beginPath(); g.moveTo(left, Y(v)); g.lineTo(width, Y(v)); g.stroke();
    g.fillText(`${v}°`, 2, Y(v) + 3);
  }
  g.fillText(`−${Math.round(span / 60)} min`, left, height - 2); g.fillText("now", width - 22, height - 2);
  canvas.dataset.points = String(rows.length);
  for (const [heater, colour] of [["tool0", "#d62828"], ["bed", "#1d6fb8"]]) {
    for (const [field, dash] of [["target", [4, 3]], ["actual", []]]) {
      g.beginPath(); g.setLineDash(dash); g.strokeStyle = colour; g.lineWidth = 1.5;
      let started = false;
      for (const r of rows) {
        const v = r[heater][field];
        if (typeof v !== "number") { started = false; continue; }
        if (started) g.lineTo(X(r.time), Y(v)); else g.moveTo(X(r.time), Y(v));
        started = true;
      }
      g.stroke();
    }
  }
  g.setLineDash([]);
}

// -- the live layer view: the layer printing, done in one colour and left in another --
const layerCache = new Map();   // "job:layer" -> the layer's moves

async function drawLayer(canvas, job, layer, done) {
  const key = `${job}:${layer}`;
  let moves = layerCache.get(key);
  if (moves === undefined) {
    layerCache.set(key, null);      // asked once
    try {
      const reply = await get(`${API}/jobs/${job}/layers/${layer}`);
      moves = reply.ok ? await reply.json() : null;
    } catch (err) { moves = null; }
    layerCache.set(key, moves);
    if (layerCache.size > 6) layerCache.delete(layerCache.keys().next().value);
  }
  if (!moves) return;
  const size = canvas.clientWidth || 180, ratio = window.devicePixelRatio || 1;
  canvas.width = size * ratio; canvas.height = size * ratio;
  const g = canvas.getContext("2d");
  g.scale(ratio, ratio);
  const extruded = moves.segments.filter((s) => s[5]);
  const bed = moves.bed || {x_mm: Math.max(1, ...extruded.map((s) => Math.max(s[0], s[2]))),
                            y_mm: Math.max(1, ...extruded.map((s) => Math.max(s[1], s[3])))};
  // the part's own extent, with a margin, so a small part is seen
  const xs = extruded.flatMap((s) => [s[0], s[2]]), ys = extruded.flatMap((s) => [s[1], s[3]]);
  const x0 = xs.length ? Math.min(...xs) : 0, x1 = xs.length ? Math.max(...xs) : bed.x_mm;
  const y0 = ys.length ? Math.min(...ys) : 0, y1 = ys.length ? Math.max(...ys) : bed.y_mm;
  const extent = Math.max(x1 - x0, y1 - y0, 1) * 1.1;
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  const P = (x, y) => [size / 2 + (x - cx) * size / extent, size / 2 - (y - cy) * size / extent];
  g.clearRect(0, 0, size, size);
  g.lineWidth = Math.max(1, size / extent * 0.45);
  g.lineCap = "round";
  let doneCount = 0;
  for (const [isDone, colour] of [[false, "#cfd8dc"], [true, "#2a9d8f"]]) {
    g.beginPath(); g.strokeStyle = colour;
    for (const s of extruded) {
      if ((s[4] < done) !== isDone) continue;
      if (isDone) doneCount += 1;
      const [ax, ay] = P(s[0], s[1]), [bx, by] = P(s[2], s[3]);
      g.moveTo(ax, ay); g.lineTo(bx, by);
    }
    g.stroke();
  }
  canvas.dataset.layer = String(layer);
  canvas.dataset.done = String(doneCount);
  canvas.dataset.moves = String(extruded.length);
  canvas.title = `layer ${layer}: ${doneCount} of ${extruded.length} moves done`;
}

function drawQueue(queue) {
  const body = document.querySelector("#queue tbody");
  body.replaceChildren();
  const waiting = queue.filter((row) => row.position > 0).length;
  for (const row of queue) {
    const pos = row.position;
    body.append(el("tr", {class: "clickable", "data-job": row.id, onclick: () => showJob(row.id)},
      el("td", {class: "num"}, pos === 0 ? "now" : pos),
      el("td", {class: "num"}, row.id),
      el("td", {}, row.file, row.copy ? ` (copy ${row.copy})` : "", row.profile ? ` (profile ${row.profile})` : ""),
      el("td", {}, row.state + (row.hold ? " (held: bed is clear starts it)" : ""),
         row.slicing_progress ? el("span", {class: "muted", "data-field": "stage"},
                                   ` (${stageText(row.slicing_progress)})`) : null),
      el("td", {}, (row.printer || "–") + (row.host ? ` @ ${row.host}` : "")),
      el("td", {class: "num"}, duration(row.eta_s)),
      el("td", {onclick: (event) => event.stopPropagation()},
         pos > 1 ? el("button", {onclick: () => act(`/jobs/${row.id}/move`, {position: pos - 1})}, "▲") : null,
         pos > 0 && pos < waiting ? el("button", {onclick: () => act(`/jobs/${row.id}/move`, {position: pos + 1})}, "▼") : null,
         el("button", {onclick: () => act(`/jobs/${row.id}/cancel`)}, "cancel"))));
  }
  if (!queue.length) body.append(el("tr", {}, el("td", {colspan: 7, class: "muted"}, "nothing queued")));
}

function drawRecent(recent) {
  const body = document.querySelector("#recent tbody");
  body.replaceChildren();
  for (const job of recent) {
    const ended = job.finished_at ? new Date(job.finished_at * 1000).toLocaleString() : "–";
    const retry = ["failed", "cancelled", "interrupted"].includes(job.state);
    body.append(el("tr", {class: "clickable", "data-job": job.id, onclick: () => showJob(job.id)},
      el("td", {class: "num"}, job.id), el("td", {}, job.file),
      el("td", {title: job.reason || ""}, job.state),
      el("td", {}, (job.printer || "–") + (job.host ? ` @ ${job.host}` : "")),
      el("td", {}, ended),
      el("td", {onclick: (event) => event.stopPropagation()},
         retry ? el("button", {onclick: () => act(`/jobs/${job.id}/retry`)}, "retry") : null)));
  }
}

// a farm (daemon.store: postgresql): every printer of every host, with its host
function drawFarm(farm) {
  document.getElementById("farm-view").hidden = !farm;
  if (!farm) return;
  const body = document.querySelector("#farm tbody");
  body.replaceChildren();
  for (const p of farm.printers) {
    const host = farm.hosts.find((h) => h.host === p.host);
    body.append(el("tr", {"data-printer": p.name},
      el("td", {}, p.host + (host && !host.alive ? " (down)" : "")), el("td", {}, p.name),
      el("td", {}, p.state)));
  }
}

let lastSnapshot = null;

function draw(snapshot) {
  lastSnapshot = snapshot;
  remember(snapshot.printers);
  drawPrinters(snapshot.printers);
  drawFarm(snapshot.farm);
  drawQueue(snapshot.queue);
  drawRecent(snapshot.recent);
}

function rows(table, pairs) {
  const body = document.querySelector(`#${table} tbody`);
  body.replaceChildren();
  for (const [name, value] of pairs) {
    if (value === null || value === undefined) continue;
    body.append(el("tr", {}, el("th", {}, name), el("td", {class: "num"}, value)));
  }
}

function fixed(value, digits, unit) {
  return typeof value === "number" ? `${value.toFixed(digits)}${unit ? " " + unit : ""}` : value;
}

async function showJob(id) {
  shownJob = id;
  const reply = await get(`${API}/jobs/${id}`);
  const job = await reply.json();
  if (job.error) { say(job.error); return; }
  document.getElementById("job-view").hidden = false;
  document.getElementById("job-title").textContent = `${job.id}: ${job.file} (${job.state})`;
  const r = job.result || {};
  rows("job-facts", [
    ["state", job.state], ["reason", job.reason], ["printer", job.printer],
    ["direction", r.direction ? r.direction.map((v) => v.toFixed(3)).join(", ") : null],
    ["layer height", fixed(r.layer_height_mm, 3, "mm")], ["layers", r.layers],
    ["height", fixed(r.height_mm, 2, "mm")],
    ["estimated time", r.estimated_time_s !== undefined ? duration(r.estimated_time_s) : null],
    ["filament", fixed(r.filament_g, 1, "g")], ["method", r.method]]);
  const terms = job.orientation_terms || {};
  rows("job-terms", Object.entries(terms).map(([k, v]) => [k, typeof v === "number" ? fixed(v, 2) : v]));
  const img = document.getElementById("job-thumbnail");
  img.hidden = !job.thumbnail;
  document.getElementById("job-thumbnail-none").hidden = !!job.thumbnail;
  if (job.thumbnail) img.src = withKey(job.thumbnail);
  else img.removeAttribute("src");
  const preview = document.getElementById("preview");
  const none = document.getElementById("preview-none");
  const controls = document.getElementById("preview-controls");
  preview.replaceChildren();
  controls.hidden = true;
  none.textContent = job.preview ? "slicing the preview…" : "no layer preview (a G-code file, or not sliced yet)";
  if (!job.preview) return;
  const svgReply = await get(job.preview);
  if (shownJob !== id) return;
  if (!svgReply.ok) { none.textContent = (await svgReply.json()).error; return; }
  const doc = new DOMParser().parseFromString(await svgReply.text(), "image/svg+xml");
  const svg = document.importNode(doc.documentElement, true);
  preview.append(svg);
  none.textContent = "";
  const layers = svg.querySelectorAll("g.layer");
  const slider = document.getElementById("preview-layer");
  const label = document.getElementById("preview-label");
  slider.max = Math.max(layers.length - 1, 0);
  slider.value = 0;
  const show = () => {
    layers.forEach((g, i) => g.classList.toggle("shown", i === Number(slider.value)));
    const g = layers[Number(slider.value)];
    label.textContent = g ? `layer ${Number(slider.value) + 1} of ${layers.length}, z ${Number(g.dataset.z).toFixed(2)} mm` : "";
  };
  slider.oninput = show;
  controls.hidden = layers.length === 0;
  show();
}

let source = null;

function connect() {
  const status = document.getElementById("connection");
  if (source) source.close();
  source = new EventSource(withKey(`${API}/events`));
  source.addEventListener("status", (event) => {
    status.textContent = "live";
    draw(JSON.parse(event.data));
  });
  source.addEventListener("job", (event) => {
    const e = JSON.parse(event.data);
    if (e.event === "slicing" && lastSnapshot) {
      // each stage as it starts, between two status snapshots: into the job's queue row
      // and its printer's card
      const report = {stage: e.stage, fraction: e.fraction, eta_s: e.eta_s, job: e.job_id, file: e.file};
      for (const row of lastSnapshot.queue) {
        if (row.id === e.job_id) Object.assign(row, {state: e.job_state, slicing_progress: report});
      }
      for (const p of lastSnapshot.printers) if (p.name === e.printer) p.slicing = report;
      draw(lastSnapshot);
    }
    // a print's percentages and a slicing's stages come often: the status redraws them
    if (shownJob === e.job_id && e.event !== "progress" && e.event !== "slicing") showJob(e.job_id);
  });
  source.addEventListener("appkeys", drawAppKeys);
  source.onerror = () => { status.textContent = "reconnecting…"; };
}

function refresh() {
  get(`${API}/status`).then((r) => r.json()).then((s) => {
    if (s.error) say(s.error);
    else draw(s);
  }).catch((err) => say(`status: ${err}`));
}

// -- upload from the page: the file picker, or a file dropped on the page or a printer's
// card (that printer's inbox folder), through OctoPrint's upload (POST /api/files/local)
function upload(file, printer) {
  const bar = el("div", {});
  const row = el("div", {class: "upload", "data-upload": file.name},
    el("span", {}, `${file.name}${printer ? " → " + printer : ""}`),
    el("div", {class: "bar"}, bar), el("span", {"data-field": "upload-state"}, "0 %"));
  document.getElementById("uploads").append(row);
  const form = new FormData();
  form.append("print", "true");
  form.append("path", printer || "");
  form.append("file", file, file.name);
  const xhr = new XMLHttpRequest();   // fetch() reports no upload progress
  xhr.open("POST", "/api/files/local");
  if (keyInput.value) xhr.setRequestHeader("X-Api-Key", keyInput.value);
  xhr.upload.onprogress = (event) => {
    if (!event.lengthComputable) return;
    const percent = 100 * event.loaded / event.total;
    bar.style.width = `${percent}%`;
    row.lastChild.textContent = `${percent.toFixed(0)} %`;
  };
  xhr.onload = () => {
    let data = {};
    try { data = JSON.parse(xhr.responseText); } catch (err) { /* not JSON */ }
    bar.style.width = "100%";
    if (xhr.status === 201) {
      row.lastChild.textContent = `job ${data.slicerd.job}`;
      say(`${file.name}: uploaded, job ${data.slicerd.job}`, true);
      setTimeout(() => row.remove(), 8000);
    } else {
      row.lastChild.textContent = "refused";
      say(`${file.name}: ${data.error || xhr.status}`);
    }
  };
  xhr.onerror = () => { row.lastChild.textContent = "failed"; say(`${file.name}: upload failed`); };
  xhr.send(form);
}

document.getElementById("upload-input").addEventListener("change", (event) => {
  for (const file of event.target.files) upload(file, null);
  event.target.value = "";
});

const hint = document.getElementById("drop-hint");
let dragDepth = 0;
const carriesFiles = (event) => event.dataTransfer && Array.from(event.dataTransfer.types || []).includes("Files");
document.addEventListener("dragenter", (event) => { if (carriesFiles(event)) { dragDepth += 1; hint.hidden = false; } });
document.addEventListener("dragleave", () => { dragDepth = Math.max(0, dragDepth - 1); if (!dragDepth) hint.hidden = true; });
document.addEventListener("dragover", (event) => { if (carriesFiles(event)) event.preventDefault(); });
document.addEventListener("drop", (event) => {
  event.preventDefault();
  dragDepth = 0; hint.hidden = true;
  for (const file of (event.dataTransfer ? event.dataTransfer.files : [])) upload(file, event.printer || null);
});

function dropTarget(card, name) {
  card.addEventListener("dragover", () => card.classList.add("drop-target"));
  card.addEventListener("dragleave", () => card.classList.remove("drop-target"));
  card.addEventListener("drop", (event) => { card.classList.remove("drop-target"); event.printer = name; });
}

// -- application keys: a client (Home Assistant, a phone app) asks; a person allows it --
async function drawAppKeys() {
  let data;
  try {
    const reply = await get(`${API}/appkeys`);
    if (!reply.ok) return;
    data = await reply.json();
  } catch (err) { return; }
  const box = document.getElementById("appkey-requests");
  box.replaceChildren();
  for (const req of data.pending) {
    const decide = async (decision) => {
      const reply = await fetch(`${API}/appkeys/${encodeURIComponent(req.token)}/${decision}`,
                                {method: "POST", headers: keyHeaders()});
      const answer = await reply.json();
      say(answer.error || `${req.app}: ${answer.allowed ? "allowed" : "denied"}`, !answer.error);
      drawAppKeys();
    };
    box.append(el("div", {class: "appkey", "data-app": req.app},
      el("span", {}, el("b", {}, req.app), req.user ? ` (user ${req.user})` : "",
         " wants its own API key for this printer"),
      el("button", {class: "allow", onclick: () => decide("allow")}, "Allow"),
      el("button", {class: "deny", onclick: () => decide("deny")}, "Deny")));
  }
  document.getElementById("appkeys").hidden = data.pending.length === 0;
}

refresh();
connect();
loadHistory();
drawAppKeys();
