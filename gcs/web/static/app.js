// Columba live view: the daemon's MAVLink monitor, drawn.  No framework, nothing fetched
// from outside.  Messages (gcs/web/feed.py): "scene" on every change of the static things,
// "frame" at the feed rate.  For tests and scripts the rendered state is window.columba:
// scene, lastFrame, rendered (what the map drew: sysid, x, y [m], state) and drawnFrame
// (the frame it drew them from), renderMs (map draw time per frame [ms]), tableMs (table
// and plot refresh, 4 Hz [ms]).
"use strict";

const LEVEL_COLOURS = ["#ffd166", "#4cc9f0", "#80ed99", "#c77dff", "#f78c6b", "#f15bb5", "#9ef01a", "#e0e0e0"];
const FLAG = { known: 1, lost: 2, holding: 4, finished: 8, armed: 16, notJudged: 32 };
const TRAIL_S = 3.0;
const TABLE_PERIOD_MS = 250;

const columba = window.columba = {
  scene: null, lastFrame: null, frames: 0, scenes: 0, rendered: [], renderMs: [], tableMs: [], history: [],
  connected: false,
};

const $ = (id) => document.getElementById(id);
const map = $("map"), plot = $("plot");
let staticLayer = null, staticKey = "", view = null;
let trails = new Map();            // sysid -> [[x, y], ...] [m]
let rows = new Map();              // sysid -> {tr, cells}
let lastTable = 0, dirty = false, lastFrameAt = 0, frameTimes = [];

// ---------------------------------------------------------------- feed
function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.onopen = () => { columba.connected = true; };
  ws.onclose = () => { columba.connected = false; setTimeout(connect, 1000); };
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "scene") onScene(msg);
    else if (msg.type === "frame") onFrame(msg);
  };
}

function onScene(scene) {
  const changedMission = !columba.scene || columba.scene.mission_id !== scene.mission_id;
  columba.scene = scene;
  columba.scenes += 1;
  columba.history = (scene.history || []).slice();
  if (changedMission) trails = new Map();
  staticKey = "";
  buildTable(scene);
  legend(scene);
  $("mission-id").textContent = scene.mission_id || "—";
  $("mission-name").textContent = scene.name || "";
  $("plan-version").textContent = scene.version ? `v${scene.version}` : "—";
  dirty = true;
}

function onFrame(frame) {
  const now = performance.now();
  frameTimes.push(now);
  while (frameTimes.length && now - frameTimes[0] > 2000) frameTimes.shift();
  lastFrameAt = now;
  columba.lastFrame = frame;
  columba.frames += 1;
  const scene = columba.scene;
  if (scene && scene.vehicles && frame.x) {
    const keep = Math.max(2, Math.round(TRAIL_S * Math.max(frameRate(), 1)));
    scene.vehicles.forEach((v, k) => {
      if (frame.x[k] === null) return;
      let t = trails.get(v.sysid);
      if (!t) trails.set(v.sysid, t = []);
      t.push([frame.x[k] / 100, frame.y[k] / 100]);
      if (t.length > keep) t.splice(0, t.length - keep);
    });
    const s = frame.safety || {};
    const h = columba.history;
    if ((frame.phase === "flying" || frame.phase === "holding") && (!h.length || frame.t - h[h.length - 1][0] >= 0.5)) {
      h.push([frame.t, s.separation_now_m]);
      if (h.length > 7200) h.shift();
    }
  }
  header(frame);
  safety(frame);
  dirty = true;
}

function frameRate() { return frameTimes.length > 1 ? 1000 * (frameTimes.length - 1) / (frameTimes[frameTimes.length - 1] - frameTimes[0]) : 0; }

// ---------------------------------------------------------------- header and figures
function header(frame) {
  const phase = frame.phase || "idle";
  const el = $("phase");
  el.textContent = phase.toUpperCase();
  el.className = `phase phase-${phase}`;
  el.dataset.phase = phase;
  $("elapsed").textContent = frame.elapsed_s == null ? "—" : fmtDuration(frame.elapsed_s);
  if (columba.scene && frame.version && frame.version !== columba.scene.version) $("plan-version").textContent = `v${frame.version}`;
}

function fmtDuration(s) {
  const m = Math.floor(s / 60), r = s - 60 * m;
  return `${String(m).padStart(2, "0")}:${r.toFixed(1).padStart(4, "0")}`;
}

function setFig(key, value, text, cls) {
  const dd = $(`s-${key}`);
  if (!dd) return;
  dd.dataset.value = value === null || value === undefined ? "" : String(value);
  dd.textContent = text;
  dd.className = cls || "";
}

function safety(frame) {
  const s = frame.safety;
  if (!s) { for (const dd of document.querySelectorAll("#safety dd")) { dd.textContent = "—"; dd.dataset.value = ""; } return; }
  const scene = columba.scene || {};
  const limit = scene.conflict_m || 0;
  const m = (v) => (v === null || v === undefined ? "—" : `${v.toFixed(3)} m`);
  const sepCls = (v) => (v === null || v === undefined ? "" : v < limit ? "bad" : v < 1.2 * limit ? "warn" : "good");
  setFig("separation_now_m", s.separation_now_m, m(s.separation_now_m), sepCls(s.separation_now_m));
  setFig("min_separation_m", s.min_separation_m, m(s.min_separation_m), sepCls(s.min_separation_m));
  for (const k of ["conflicts", "tube_exits", "disc_exits", "obstacle_contacts", "geofence_breaches"]) {
    const v = s[k];
    setFig(k, v, v === null || v === undefined ? "—" : String(v), v ? (k === "disc_exits" ? "warn" : "bad") : "good");
  }
  const c = s.min_boundary_clearance_m;
  setFig("min_boundary_clearance_m", c, m(c), c === null || c === undefined ? "" : c < 0 ? "bad" : "good");
  const g = s.min_disc_obstacle_gap_m;
  setFig("min_disc_obstacle_gap_m", g, m(g), g === null || g === undefined ? "" : g < 0 ? "bad" : "good");
  setFig("finished", s.finished, `${s.finished} / ${s.count}`, "");
}

// ---------------------------------------------------------------- map
function resize(canvas) {
  const r = canvas.getBoundingClientRect(), dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(r.width * dpr)), h = Math.max(1, Math.round(r.height * dpr));
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; return true; }
  return false;
}

function worldBox(scene) {
  if (scene.bounds) return scene.bounds.slice();
  let b = [Infinity, -Infinity, Infinity, -Infinity];
  for (const t of scene.tubes || []) for (const p of t.left.concat(t.right)) {
    b = [Math.min(b[0], p[0]), Math.max(b[1], p[0]), Math.min(b[2], p[1]), Math.max(b[3], p[1])];
  }
  return isFinite(b[0]) ? b : [-10, 10, -10, 10];
}

function makeView(scene, w, h) {
  const [x0, x1, y0, y1] = worldBox(scene);
  const pad = 28 * (window.devicePixelRatio || 1);
  const k = Math.min((w - 2 * pad) / (x1 - x0), (h - 2 * pad) / (y1 - y0));
  const ox = (w - k * (x1 - x0)) / 2 - k * x0, oy = (h + k * (y1 - y0)) / 2 + k * y0;
  return { k, sx: (x) => ox + k * x, sy: (y) => oy - k * y, box: [x0, x1, y0, y1] };
}

function path(ctx, pts, v) {
  ctx.beginPath();
  pts.forEach((p, i) => (i ? ctx.lineTo(v.sx(p[0]), v.sy(p[1])) : ctx.moveTo(v.sx(p[0]), v.sy(p[1]))));
}

function drawStatic(scene, w, h) {
  const layer = document.createElement("canvas");
  layer.width = w; layer.height = h;
  const ctx = layer.getContext("2d"), v = view, dpr = window.devicePixelRatio || 1;
  ctx.fillStyle = "#0a0e13"; ctx.fillRect(0, 0, w, h);
  const [x0, x1, y0, y1] = v.box;
  // grid, 1 / 2 / 5 / 10 m depending on the scale
  const step = [1, 2, 5, 10, 20, 50, 100].find((s) => s * v.k >= 40 * dpr) || 100;
  ctx.strokeStyle = "#161d26"; ctx.lineWidth = 1; ctx.fillStyle = "#4a5666"; ctx.font = `${10 * dpr}px DejaVu Sans Mono, monospace`;
  for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) {
    ctx.beginPath(); ctx.moveTo(v.sx(x), v.sy(y0)); ctx.lineTo(v.sx(x), v.sy(y1)); ctx.stroke();
    ctx.fillText(`${x}`, v.sx(x) + 2 * dpr, v.sy(y0) - 3 * dpr);
  }
  for (let y = Math.ceil(y0 / step) * step; y <= y1; y += step) {
    ctx.beginPath(); ctx.moveTo(v.sx(x0), v.sy(y)); ctx.lineTo(v.sx(x1), v.sy(y)); ctx.stroke();
    if (y > y0) ctx.fillText(`${y}`, v.sx(x0) + 2 * dpr, v.sy(y) - 2 * dpr);  // the corner is the x axis's
  }
  // bounds
  ctx.strokeStyle = "#3b4a5c"; ctx.lineWidth = 1.5 * dpr; ctx.setLineDash([6 * dpr, 4 * dpr]);
  ctx.strokeRect(v.sx(x0), v.sy(y1), v.k * (x1 - x0), v.k * (y1 - y0));
  ctx.setLineDash([]);
  // tubes: older versions faded first, the active one on top
  const tubes = (scene.tubes || []).slice().sort((a, b) => a.version - b.version);
  for (const t of tubes) {
    const poly = t.left.concat(t.right.slice().reverse());
    path(ctx, poly, v); ctx.closePath();
    ctx.fillStyle = t.active ? "rgba(76, 201, 240, 0.10)" : "rgba(134, 147, 163, 0.05)";
    ctx.fill();
    ctx.strokeStyle = t.active ? "rgba(76, 201, 240, 0.85)" : "rgba(134, 147, 163, 0.35)";
    ctx.lineWidth = (t.active ? 1.6 : 1) * dpr;
    if (!t.active) ctx.setLineDash([4 * dpr, 4 * dpr]);
    path(ctx, t.left, v); ctx.stroke(); path(ctx, t.right, v); ctx.stroke();
    ctx.setLineDash([]);
    if (t.active) {
      // start terminal and finishing line
      const line = (a, b, colour) => { ctx.strokeStyle = colour; ctx.lineWidth = 2.5 * dpr; path(ctx, [a, b], v); ctx.stroke(); };
      line(t.left[0], t.right[0], "rgba(128, 237, 153, 0.8)");
      line(t.left[t.left.length - 1], t.right[t.right.length - 1], "rgba(255, 255, 255, 0.85)");
    } else {
      const e = t.left[Math.floor(t.left.length / 2)];
      ctx.fillStyle = "rgba(134, 147, 163, 0.6)"; ctx.fillText(`v${t.version}`, v.sx(e[0]) + 3 * dpr, v.sy(e[1]) - 3 * dpr);
    }
  }
  // obstacles
  const obs = scene.obstacles || { discs: [], polygons: [] };
  ctx.fillStyle = "rgba(248, 81, 73, 0.22)"; ctx.strokeStyle = "rgba(248, 81, 73, 0.9)"; ctx.lineWidth = 1.5 * dpr;
  for (const [x, y, r] of obs.discs) {
    ctx.beginPath(); ctx.arc(v.sx(x), v.sy(y), r * v.k, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
  }
  for (const p of obs.polygons) { path(ctx, p, v); ctx.closePath(); ctx.fill(); ctx.stroke(); }
  // scale bar
  const bar = step * v.k, bx = w - bar - 16 * dpr, by = h - 16 * dpr;
  ctx.strokeStyle = "#d6dde6"; ctx.lineWidth = 2 * dpr;
  ctx.beginPath(); ctx.moveTo(bx, by); ctx.lineTo(bx + bar, by); ctx.moveTo(bx, by - 4 * dpr); ctx.lineTo(bx, by);
  ctx.moveTo(bx + bar, by - 4 * dpr); ctx.lineTo(bx + bar, by); ctx.stroke();
  ctx.fillStyle = "#d6dde6"; ctx.fillText(`${step} m`, bx + bar / 2 - 10 * dpr, by - 6 * dpr);
  return layer;
}

function stateOf(f) {
  if (!(f & FLAG.known)) return "unknown";
  if (f & FLAG.lost) return "lost";
  if (f & FLAG.finished) return "finished";
  if (f & FLAG.holding) return "holding";
  return f & FLAG.armed ? "flying" : "landed";
}

function render() {
  requestAnimationFrame(render);
  const resized = resize(map);
  if (!dirty && !resized) return;
  dirty = false;
  const t0 = performance.now();
  const ctx = map.getContext("2d"), w = map.width, h = map.height, scene = columba.scene, frame = columba.lastFrame;
  const dpr = window.devicePixelRatio || 1;
  if (!scene || !scene.mission_id) {
    ctx.fillStyle = "#0a0e13"; ctx.fillRect(0, 0, w, h);
    ctx.fillStyle = "#8693a3"; ctx.font = `${14 * dpr}px DejaVu Sans, sans-serif`;
    ctx.fillText(columba.connected ? "no mission uploaded" : "connecting to the daemon…", 24 * dpr, 40 * dpr);
    columba.rendered = [];
    return;
  }
  const key = `${w}x${h}:${scene.mission_id}:${scene.version}:${columba.scenes}`;
  if (key !== staticKey) { view = makeView(scene, w, h); staticLayer = drawStatic(scene, w, h); staticKey = key; }
  ctx.drawImage(staticLayer, 0, 0);
  const rendered = [];
  if (frame && frame.x && frame.mission_id === scene.mission_id) {
    const v = view, r = Math.max(scene.r_p * v.k, 2.5 * dpr);
    // trails
    ctx.lineWidth = 1.2 * dpr;
    scene.vehicles.forEach((veh) => {
      const t = trails.get(veh.sysid);
      if (!t || t.length < 2) return;
      ctx.strokeStyle = colourOf(veh.level, 0.45); path(ctx, t, v); ctx.stroke();
    });
    ctx.font = `bold ${Math.max(8, Math.min(12, r * 0.9 / dpr)) * dpr}px DejaVu Sans, sans-serif`;
    ctx.textAlign = "center"; ctx.textBaseline = "middle";
    scene.vehicles.forEach((veh, k) => {
      if (frame.x[k] === null) return;
      const x = frame.x[k] / 100, y = frame.y[k] / 100, f = frame.f[k], state = stateOf(f);
      rendered.push({ sysid: veh.sysid, x, y, state });
      const cx = v.sx(x), cy = v.sy(y);
      ctx.beginPath(); ctx.arc(cx, cy, r, 0, 2 * Math.PI);
      ctx.fillStyle = state === "lost" ? "#4b5563" : colourOf(veh.level, state === "finished" ? 0.35 : 0.92);
      ctx.fill();
      ctx.lineWidth = 1.5 * dpr; ctx.strokeStyle = "rgba(0,0,0,0.6)"; ctx.stroke();
      if (state === "holding") { ctx.beginPath(); ctx.arc(cx, cy, r + 2.5 * dpr, 0, 2 * Math.PI); ctx.lineWidth = 2.5 * dpr; ctx.strokeStyle = "#f0a030"; ctx.stroke(); }
      if (state === "lost") {
        ctx.strokeStyle = "#f85149"; ctx.lineWidth = 2 * dpr; const d = r * 0.7;
        ctx.beginPath(); ctx.moveTo(cx - d, cy - d); ctx.lineTo(cx + d, cy + d); ctx.moveTo(cx + d, cy - d); ctx.lineTo(cx - d, cy + d); ctx.stroke();
      }
      if (r >= 7 * dpr && state !== "lost") { ctx.fillStyle = "#0b0f14"; ctx.fillText(String(veh.label ?? veh.sysid), cx, cy + 0.5); }
    });
    ctx.textAlign = "start"; ctx.textBaseline = "alphabetic";
  }
  columba.rendered = rendered;
  columba.drawnFrame = frame;
  const ms = performance.now() - t0;
  columba.renderMs.push(ms);
  if (columba.renderMs.length > 600) columba.renderMs.shift();
  const now = performance.now();
  if (now - lastTable >= TABLE_PERIOD_MS) {
    lastTable = now; updateTable(); drawPlot(); info();
    columba.tableMs.push(performance.now() - now);
    if (columba.tableMs.length > 600) columba.tableMs.shift();
  }
}

function colourOf(level, alpha) {
  const hex = LEVEL_COLOURS[Math.min(level, LEVEL_COLOURS.length - 1)];
  const n = parseInt(hex.slice(1), 16);
  return `rgba(${n >> 16}, ${(n >> 8) & 255}, ${n & 255}, ${alpha})`;
}

function swatch(colour, border, ring) {
  const sw = document.createElement("span");
  sw.className = ring ? "sw ring" : "sw";
  if (ring) sw.style.borderColor = colour; else sw.style.background = colour;
  if (border) sw.style.border = `1px solid ${border}`;
  return sw;
}

function legend(scene) {
  const el = $("legend");
  el.textContent = "";
  if (!scene.vehicles) return;
  const levels = [...new Set(scene.vehicles.map((v) => v.level))].sort((a, b) => a - b);
  const item = (sw, label) => { const d = document.createElement("div"); d.appendChild(sw); d.appendChild(document.createTextNode(label)); el.appendChild(d); };
  for (const l of levels) item(swatch(colourOf(l, 1)), l === 0 ? "leader" : `level ${l}`);
  item(swatch("#f0a030", null, true), "holding");
  item(swatch("#4b5563", "#f85149"), "lost");
  item(swatch(colourOf(levels[0] || 0, 0.35)), "past the finish");
  const d = document.createElement("div"); d.className = "muted"; d.textContent = `disc radius r_p = ${scene.r_p} m`; el.appendChild(d);
}

function info() {
  const el = $("map-info"), frame = columba.lastFrame;
  const age = lastFrameAt ? (performance.now() - lastFrameAt) / 1000 : Infinity;
  const conn = $("conn");
  if (!columba.connected) { conn.className = "conn conn-down"; conn.textContent = "● offline"; }
  else if (age > 1.0) { conn.className = "conn conn-stale"; conn.textContent = `● stale ${age.toFixed(1)} s`; }
  else { conn.className = "conn conn-up"; conn.textContent = "● live"; }
  $("rate").textContent = `${frameRate().toFixed(0)} Hz`;
  const ms = columba.renderMs.slice(-60).sort((a, b) => a - b);
  const tube = columba.scene && columba.scene.tubes ? columba.scene.tubes.length - 1 : 0;
  el.textContent = (frame && frame.t ? new Date(frame.t * 1000).toISOString().slice(11, 21) + " UTC" : "")
    + (ms.length ? `  ·  draw ${ms[Math.floor(ms.length / 2)].toFixed(1)} ms` : "")
    + (tube > 0 ? `  ·  ${tube} older plan version${tube > 1 ? "s" : ""} faded` : "");
}

// ---------------------------------------------------------------- table
function buildTable(scene) {
  const body = document.querySelector("#vehicles tbody");
  body.textContent = "";
  rows = new Map();
  for (const v of scene.vehicles || []) {
    const tr = document.createElement("tr");
    tr.dataset.sysid = v.sysid;
    const cells = {};
    for (const c of ["id", "level", "state", "mode", "armed", "alt", "speed", "progress", "age", "link", "xy"]) {
      const td = document.createElement("td"); cells[c] = td; tr.appendChild(td);
    }
    cells.id.className = "id";
    const dot = document.createElement("span"); dot.className = "dot"; dot.style.background = colourOf(v.level, 1);
    cells.id.appendChild(dot); cells.id.appendChild(document.createTextNode(String(v.label ?? v.sysid)));
    cells.level.textContent = v.level === 0 ? "leader" : String(v.level);
    const bar = document.createElement("span"); bar.className = "bar-cell"; bar.appendChild(document.createElement("i"));
    const label = document.createElement("span"); label.textContent = "—";
    cells.progress.appendChild(bar); cells.progress.appendChild(label);
    body.appendChild(tr);
    rows.set(v.sysid, { tr, cells });
  }
}

function text(td, s) { if (td.textContent !== s) td.textContent = s; }
function cls(el, c) { if (el.className !== c) el.className = c; }

function visibleRows(count) {
  // the rows in the table's viewport (and a few around): only their cells are redrawn
  const wrap = document.querySelector(".table-wrap"), first = rows.values().next().value;
  if (!first || !count) return [0, count];
  const h = first.tr.offsetHeight || 20;
  const top = Math.max(0, Math.floor(wrap.scrollTop / h) - 5);
  return [top, Math.min(count, top + Math.ceil(wrap.clientHeight / h) + 10)];
}

function updateTable() {
  const scene = columba.scene, frame = columba.lastFrame;
  if (!scene || !scene.vehicles || !frame || !frame.x) return;
  const [lo, hi] = visibleRows(scene.vehicles.length);
  scene.vehicles.forEach((v, k) => {
    const row = rows.get(v.sysid);
    if (!row) return;
    const c = row.cells, tr = row.tr, f = frame.f[k], state = stateOf(f), known = frame.x[k] !== null;
    // every row's data attributes (what scripts and tests read); the cells of the rows in view
    tr.dataset.state = state;
    tr.dataset.x = known ? (frame.x[k] / 100).toFixed(2) : "";
    tr.dataset.y = known ? (frame.y[k] / 100).toFixed(2) : "";
    if (k < lo || k >= hi) return;
    text(c.state, f & FLAG.notJudged ? "no origin" : state);
    cls(c.state, `state-${state}`);
    const mode = frame.m[k] >= 0 ? scene.modes[frame.m[k]] : "—";
    text(c.mode, mode);
    text(c.armed, f & FLAG.armed ? "yes" : "no");
    text(c.alt, known ? (frame.z[k] / 100).toFixed(2) : "—");
    text(c.speed, known ? (Math.hypot(frame.vx[k], frame.vy[k]) / 100).toFixed(2) : "—");
    const p = frame.p[k];
    const bar = c.progress.firstChild.firstChild, label = c.progress.lastChild;
    const width = p >= 0 ? `${p / 10}%` : "0%";
    if (bar.style.width !== width) bar.style.width = width;
    text(label, p >= 0 ? `${(p / 10).toFixed(0)} %` : "—");
    const age = frame.age[k];
    text(c.age, age < 0 ? "never" : age < 10000 ? `${(age / 1000).toFixed(2)} s` : `${(age / 1000).toFixed(0)} s`);
    cls(c.age, age < 0 || age > 2000 ? "age-dead" : age > 500 ? "age-old" : "");
    const lq = frame.lq[k];
    text(c.link, lq < 0 ? "—" : `${lq} %  ${frame.hz[k]} Hz`);
    cls(c.link, lq < 0 ? "" : lq < 80 ? "lq-bad" : lq < 95 ? "lq-warn" : "");
    text(c.xy, known ? `${(frame.x[k] / 100).toFixed(2)}, ${(frame.y[k] / 100).toFixed(2)}` : "—");
  });
}

// ---------------------------------------------------------------- min-separation plot
function drawPlot() {
  resize(plot);
  const ctx = plot.getContext("2d"), w = plot.width, h = plot.height, dpr = window.devicePixelRatio || 1;
  ctx.fillStyle = "#1b232d"; ctx.fillRect(0, 0, w, h);
  const scene = columba.scene, data = columba.history.filter((p) => p[1] !== null && p[1] !== undefined);
  ctx.font = `${10 * dpr}px DejaVu Sans Mono, monospace`;
  ctx.fillStyle = "#8693a3";
  ctx.fillText("min separation now [m] over time", 8 * dpr, 13 * dpr);
  if (!scene || !scene.conflict_m || data.length < 2) { ctx.fillText("(from the start command on)", 8 * dpr, 28 * dpr); return; }
  const L = 34 * dpr, R = 8 * dpr, T = 20 * dpr, B = 16 * dpr;
  const t0 = data[0][0], t1 = data[data.length - 1][0];
  const ymax = Math.max(scene.conflict_m * 2, ...data.map((p) => p[1])) * 1.1;
  const sx = (t) => L + (w - L - R) * (t - t0) / Math.max(t1 - t0, 1e-6), sy = (y) => h - B - (h - T - B) * y / ymax;
  ctx.strokeStyle = "#2a3441"; ctx.lineWidth = 1;
  for (const y of [0, ymax / 2, ymax]) { ctx.beginPath(); ctx.moveTo(L, sy(y)); ctx.lineTo(w - R, sy(y)); ctx.stroke(); ctx.fillText(y.toFixed(1), 4 * dpr, sy(y) + 3 * dpr); }
  ctx.fillText(`${(t1 - t0).toFixed(0)} s`, w - R - 30 * dpr, h - 3 * dpr);
  ctx.strokeStyle = "#f85149"; ctx.setLineDash([5 * dpr, 4 * dpr]); ctx.lineWidth = 1.2 * dpr;
  ctx.beginPath(); ctx.moveTo(L, sy(scene.conflict_m)); ctx.lineTo(w - R, sy(scene.conflict_m)); ctx.stroke();
  ctx.setLineDash([]);
  ctx.fillStyle = "#f85149"; ctx.fillText("2 rp", w - R - 30 * dpr, sy(scene.conflict_m) - 3 * dpr);
  ctx.strokeStyle = "#4cc9f0"; ctx.lineWidth = 1.6 * dpr;
  ctx.beginPath();
  data.forEach((p, i) => (i ? ctx.lineTo(sx(p[0]), sy(p[1])) : ctx.moveTo(sx(p[0]), sy(p[1]))));
  ctx.stroke();
}

// ---------------------------------------------------------------- controls
function say(kind, msg) { const el = $("message"); el.dataset.kind = kind; el.textContent = msg; }

async function control(url, init) {
  const token = $("token").value.trim();
  sessionStorage.setItem("columba-token", token);
  const headers = Object.assign({}, init.headers || {});
  if (token) headers.Authorization = `Bearer ${token}`;
  let res, body;
  try {
    res = await fetch(url, Object.assign({}, init, { headers }));
    body = await res.json();
  } catch (err) { say("error", `no answer from the daemon: ${err}`); return null; }
  return { status: res.status, body };
}

async function command(name) {
  const mission = columba.scene && columba.scene.mission_id;
  const r = await control("/api/command", { method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify({ command: name, mission_id: mission || null }) });
  if (!r) return;
  if (r.body.ok) say("ok", `${name}: accepted (seq ${r.body.seq}), phase ${r.body.phase}`);
  else say("error", `${name} refused (${r.status}): ${r.body.error}`);
}

async function upload() {
  const input = $("mission-file");
  if (!input.files.length) { say("error", "choose a mission file (.toml) first"); return; }
  const file = input.files[0], start = $("upload-start").checked;
  say("", `uploading ${file.name}: validating and planning…`);
  const r = await control(`/api/upload?name=${encodeURIComponent(file.name)}&start=${start ? 1 : 0}`,
    { method: "POST", headers: { "Content-Type": "application/toml" }, body: await file.arrayBuffer() });
  if (!r) return;
  const b = r.body;
  if (b.ok) say("ok", `${b.mission_id} v${b.version}: ${b.summary && b.summary.unchanged ? "unchanged" : "planned"}`
    + (b.summary && b.summary.tube_length_m ? `, tube ${b.summary.tube_length_m} m` : "") + `, phase ${b.summary ? b.summary.phase : "?"}`);
  else say("error", `upload refused (${r.status})${b.field ? ` [${b.field}]` : ""}: ${b.error}`);
}

function confirmAbort() {
  const dlg = $("confirm");
  const id = columba.scene && columba.scene.mission_id;
  $("confirm-title").textContent = `Abort mission ${id || ""}?`;
  dlg.hidden = false;
  $("confirm-ok").focus();
}

function init() {
  $("token").value = sessionStorage.getItem("columba-token") || "";
  for (const b of document.querySelectorAll("button[data-command]")) {
    const name = b.dataset.command;
    b.addEventListener("click", () => (name === "abort" ? confirmAbort() : command(name)));
  }
  $("btn-upload").addEventListener("click", upload);
  $("confirm-cancel").addEventListener("click", () => { $("confirm").hidden = true; say("", "abort cancelled"); });
  $("confirm-ok").addEventListener("click", () => { $("confirm").hidden = true; command("abort"); });
  window.addEventListener("resize", () => { dirty = true; });
  document.querySelector(".table-wrap").addEventListener("scroll", () => { lastTable = 0; dirty = true; });
  connect();
  setInterval(info, 500);  // the link indicator turns stale / offline even when no frame comes
  requestAnimationFrame(render);
}

init();
