// colonypick view: one server-sent-event stream (/api/stream) drives the page; buttons POST.
"use strict";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
let station = params.get("station") || "";
let stream = null;
let status = null;
let runId = null;
let planFor = null;
let planBusy = false;
let firstSeen = {}; // run id -> when this page first saw it running (for elapsed / left)

function q(path) {
  const u = new URL(path, location.origin);
  if (station) u.searchParams.set("station", station);
  return u.pathname + u.search;
}

async function post(path, body) {
  $("message").textContent = "";
  try {
    const r = await fetch(q(path), {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify(body || {}),
    });
    const data = await r.json().catch(() => ({}));
    if (!r.ok) {
      $("message").textContent = data.detail || data.error || `${r.status} ${r.statusText}`;
      return null;
    }
    return data;
  } catch (e) {
    $("message").textContent = `the view does not answer: ${e}`;
    return null;
  }
}

function fmtS(s) {
  if (s == null || !isFinite(s)) return "-";
  s = Math.max(0, Math.round(s));
  return s >= 60 ? `${Math.floor(s / 60)} min ${s % 60} s` : `${s} s`;
}

function showStatus(st) {
  status = st;
  const state = st && st.state ? st.state : "no orchestrator";
  const el = $("state");
  el.textContent = state;
  el.className = "state " + (st && st.state ? st.state : "");
  $("reason").textContent = st && (st.reason || st.error) ? (st.reason || st.error) : "";
  const c = (st && st.counts) || {};
  for (const k of ["found", "pickable", "planned", "picked", "failed", "remaining"]) {
    $(k).textContent = c[k] == null ? 0 : c[k];
  }
  const planned = c.planned || 0;
  const done = (c.picked || 0) + (c.failed || 0);
  $("progress").max = Math.max(1, planned);
  $("progress").value = done;
  $("colony").textContent = st && st.current_colony != null ? st.current_colony : "-";
  const running = st && st.state && !["IDLE", "DONE", "FAULT"].includes(st.state);
  $("start").disabled = !!running;
  $("pause").disabled = !running || st.state === "PAUSED";
  $("resume").disabled = !(st && (st.state === "PAUSED" || st.state === "FAULT"));
  $("abort").disabled = !running && !(st && st.state === "FAULT");
  if (st && st.run_id) {
    $("run-id").textContent = `run ${st.run_id}:`;
    if (!firstSeen[st.run_id]) firstSeen[st.run_id] = Date.now();
    const el = (Date.now() - firstSeen[st.run_id]) / 1000;
    $("elapsed").textContent = running ? fmtS(el) : "-";
    $("eta").textContent = running && done > 0 && planned > done ? fmtS((el / done) * (planned - done)) : "-";
    if (st.run_id !== runId) {
      runId = st.run_id;
      planFor = null;
      loadRuns();
    }
    showWells(st.wells || [], st.destination);
    if (c.found > 0 || planFor === null) loadPlan(st.run_id, c);
    if (!running) loadRuns();
  }
}

let layout = null; // {name, kind, cols, wells} of the run's destination
let layoutFor = null;

async function loadLayout(name) {
  if (!name || name === layoutFor) return;
  layoutFor = name;
  const r = await fetch(q(`/api/layout/${encodeURIComponent(name)}`));
  layout = r.ok ? await r.json() : null;
  $("dest-name").textContent = name + (layout ? ` (${layout.kind})` : "");
  drawWells();
}

function drawWells() {
  const box = $("wells");
  box.innerHTML = "";
  const names = layout ? layout.wells : [];
  const cols = layout ? layout.cols : 12;
  box.style.gridTemplateColumns = `repeat(${cols}, 1fr)`;
  for (const n of names) {
    const d = document.createElement("div");
    d.className = "well";
    d.dataset.well = n;
    d.title = n;
    d.textContent = n;
    box.appendChild(d);
  }
}

let usedWells = [];
function showWells(used, destination) {
  usedWells = used;
  loadLayout(destination).then(() => {
    const set = new Set(usedWells);
    for (const d of $("wells").children) d.classList.toggle("used", set.has(d.dataset.well));
  });
}

let planKey = "";
async function loadPlan(id, c) {
  const key = `${id}:${c.found}:${c.picked}:${c.failed}:${c.planned}`;
  if (planBusy || key === planKey) return;
  planBusy = true;
  try {
    const r = await fetch(q(`/api/runs/${encodeURIComponent(id)}/plan`));
    if (!r.ok) return;
    const plan = await r.json();
    planKey = key;
    planFor = id;
    if (plan.has_image) {
      const img = $("overlay");
      const src = q(`/api/runs/${encodeURIComponent(id)}/image`);
      if (img.dataset.run !== id) {
        img.dataset.run = id;
        img.src = src;
      }
    }
    drawMarks(plan.colonies);
  } finally {
    planBusy = false;
  }
}

function drawMarks(colonies) {
  const img = $("overlay");
  const svg = $("marks");
  const w = img.naturalWidth || 640;
  const h = img.naturalHeight || 480;
  svg.setAttribute("viewBox", `0 0 ${w} ${h}`);
  svg.innerHTML = "";
  const ns = "http://www.w3.org/2000/svg";
  for (const c of colonies) {
    const g = document.createElementNS(ns, "g");
    const circle = document.createElementNS(ns, "circle");
    circle.setAttribute("cx", c.u);
    circle.setAttribute("cy", c.v);
    circle.setAttribute("r", c.r);
    circle.setAttribute("fill", "none");
    circle.setAttribute("stroke-width", 2);
    const picked = c.outcome === "picked";
    circle.setAttribute("stroke", picked ? "#0a0" : c.selected ? "#f90" : "#d00");
    const title = document.createElementNS(ns, "title");
    title.textContent = `colony ${c.id}: ` + (c.selected ? `pick ${c.order}, ${c.outcome || "planned"}` : "not selected") + (c.reason ? ` (${c.reason})` : "");
    circle.appendChild(title);
    g.appendChild(circle);
    if (c.order != null) {
      const t = document.createElementNS(ns, "text");
      t.setAttribute("x", c.u + c.r + 2);
      t.setAttribute("y", c.v - c.r);
      t.setAttribute("fill", picked ? "#0f0" : "#fc0");
      t.setAttribute("font-size", 12);
      t.textContent = c.order;
      g.appendChild(t);
    }
    svg.appendChild(g);
  }
}

function addEvent(ev) {
  const li = document.createElement("li");
  const t = new Date(ev.stamp * 1000).toLocaleTimeString();
  const d = ev.details && Object.keys(ev.details).length ? " " + JSON.stringify(ev.details) : "";
  li.textContent = `${t} ${ev.state} ${ev.event}${d}`;
  if (ev.event.endsWith(".failed")) li.className = "failed";
  const list = $("events");
  list.insertBefore(li, list.firstChild);
  while (list.children.length > 200) list.removeChild(list.lastChild);
}

async function loadRuns() {
  const r = await fetch(q("/api/runs"));
  if (!r.ok) return;
  const runs = await r.json();
  const ul = $("runs");
  ul.innerHTML = "";
  for (const run of runs.slice(0, 20)) {
    const li = document.createElement("li");
    const text = `${run.run_id} ${run.state}, plate ${run.plate}, picked ${run.picked}/${run.planned}`;
    if (run.record) {
      const a = document.createElement("a");
      a.href = run.record;
      a.target = "_blank";
      a.textContent = text;
      li.appendChild(a);
    } else {
      li.textContent = text;
    }
    ul.appendChild(li);
  }
}

function showStations(info) {
  const sel = $("station");
  const names = info.stations;
  if (!station) station = info.current;
  sel.innerHTML = "";
  for (const n of names) {
    const o = document.createElement("option");
    o.value = o.textContent = n;
    o.selected = n === station;
    sel.appendChild(o);
  }
}

function connect() {
  if (stream) stream.close();
  stream = new EventSource(q("/api/stream"));
  stream.addEventListener("status", (e) => showStatus(JSON.parse(e.data)));
  stream.addEventListener("event", (e) => addEvent(JSON.parse(e.data)));
  stream.addEventListener("stations", (e) => showStations(JSON.parse(e.data)));
  stream.addEventListener("preview", (e) => {
    $("camera").src = q(`/api/preview.jpg?n=${JSON.parse(e.data).n}`);
  });
  stream.onerror = () => { $("state").textContent = "reconnecting"; };
}

$("station").addEventListener("change", (e) => {
  station = e.target.value;
  runId = null;
  $("events").innerHTML = "";
  connect();
});
$("start-form").addEventListener("submit", async (e) => {
  e.preventDefault();
  const max = $("max").value ? parseInt($("max").value, 10) : null;
  const body = {
    plate: $("plate").value || "plate",
    select: $("select").value.trim() || null,
    destination: $("destination").value.trim() || null,
    max_colonies: max,
    dry_run: $("dry").checked,
  };
  const rep = await post("/api/run", body);
  if (rep && rep.resumed) $("message").textContent = `resumed the unfinished run ${rep.run_id}`;
});
for (const a of ["pause", "resume", "abort"]) {
  $(a).addEventListener("click", () => post(`/api/control/${a}`));
}
$("stop").addEventListener("click", async () => {
  const rep = await post("/api/stop");
  if (rep) $("message").textContent = "arm stopped: every servo holds";
});
$("overlay").addEventListener("load", () => { planKey = ""; if (runId && status) loadPlan(runId, status.counts || {}); });

connect();
loadRuns();
