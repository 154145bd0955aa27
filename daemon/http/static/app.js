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
    box.append(el("div", {class: "printer", "data-printer": p.name},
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
         el("button", {onclick: () => act(`/printers/${encodeURIComponent(p.name)}/ready`)},
            p.halted ? "reset printer" : "bed is clear"))));
  }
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
      el("td", {}, row.printer || "–"),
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
      el("td", {title: job.reason || ""}, job.state), el("td", {}, job.printer || "–"),
      el("td", {}, ended),
      el("td", {onclick: (event) => event.stopPropagation()},
         retry ? el("button", {onclick: () => act(`/jobs/${job.id}/retry`)}, "retry") : null)));
  }
}

let lastSnapshot = null;

function draw(snapshot) {
  lastSnapshot = snapshot;
  drawPrinters(snapshot.printers);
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
  source.onerror = () => { status.textContent = "reconnecting…"; };
}

function refresh() {
  get(`${API}/status`).then((r) => r.json()).then((s) => {
    if (s.error) say(s.error);
    else draw(s);
  }).catch((err) => say(`status: ${err}`));
}

refresh();
connect();
