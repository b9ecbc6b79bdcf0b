// Swarm commander dashboard: one WebSocket stream in, REST commands out, plain canvas drawing.
"use strict";

const PALETTE = ["#4c8dff", "#f0a020", "#3fb950", "#d946ef", "#22d3ee", "#f97316", "#a3e635", "#f43f5e",
  "#eab308", "#8b5cf6", "#14b8a6", "#ec4899"];
const STATE_COLOR = { ok: "#3fb950", stale: "#f0a020", lost: "#e5484d", failsafe: "#d946ef", not_offboard: "#4c8dff" };
const STATE_LABEL = { ok: "ok", stale: "stale", lost: "lost", failsafe: "failsafe", not_offboard: "not OFFBOARD" };
// GPS_RAW_INT's fix_type (MAVLink GPS_FIX_TYPE)
const GPS_FIX = ["no GPS", "no fix", "2D", "3D", "DGPS", "RTK float", "RTK fixed", "static", "PPP"];

const dash = { frames: 0, state: null, samples: [], window: 120, connected: false, reportKey: null, token: null,
  plan: null };
window.__dash = dash;  // for tests and for curious operators in the devtools console

// ---- token: ?token=... in the URL (printed by the commander), kept for this tab -------------
(function initToken() {
  const q = new URLSearchParams(location.search).get("token");
  if (q) sessionStorage.setItem("swarm-token", q);
  dash.token = q || sessionStorage.getItem("swarm-token");
})();

function authHeaders() { return dash.token ? { Authorization: "Bearer " + dash.token } : {}; }
function withToken(url) { return dash.token ? url + (url.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(dash.token) : url; }

function vehicleColor(id) {
  const ids = dash.state ? dash.state.vehicles.map((v) => v.id) : [];
  const k = ids.indexOf(id);
  return PALETTE[(k >= 0 ? k : id) % PALETTE.length];
}

function fmt(x, digits = 1, unit = "") {
  return (x === null || x === undefined || Number.isNaN(x)) ? "—" : x.toFixed(digits) + unit;
}

// ---- stream ---------------------------------------------------------------------------------
let retry = 500;
function connect() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const ws = new WebSocket(withToken(`${proto}//${location.host}/api/stream`));
  ws.onopen = () => { retry = 500; setConn(true); hideBanner(); if (!dash.plan) loadPlan(); };
  ws.onmessage = (ev) => {
    let msg;
    try { msg = JSON.parse(ev.data); } catch (e) { return; }
    if (msg.type === "history") {
      dash.samples = msg.samples || [];
      dash.window = msg.window || dash.window;
    } else if (msg.type === "state") {
      dash.state = msg.state;
      dash.samples.push(msg.sample);
      const tmin = msg.sample.t - dash.window;
      while (dash.samples.length && dash.samples[0].t < tmin) dash.samples.shift();
      dash.frames += 1;
      render();
    }
  };
  ws.onclose = () => {
    setConn(false);
    checkAuth();
    setTimeout(connect, retry);
    retry = Math.min(retry * 2, 5000);
  };
}

// ---- the planned route: fetched once (it does not change during a mission) -----------------------
async function loadPlan() {
  try {
    const r = await fetch("/api/plan", { headers: authHeaders() });
    if (!r.ok) return;  // 404: a control without a plan (the page draws no route)
    const data = await r.json();
    if (Array.isArray(data.route)) dash.plan = data;
  } catch (e) { /* server down: retried on the next connection */ }
}

function nextPhaseText(n) {
  if (!n || !n.name) return "—";
  return n.in === null || n.in === undefined ? n.name : `${n.name} in ${n.in.toFixed(0)} s`;
}

async function checkAuth() {
  try {
    const r = await fetch(withToken("/api/state"), { headers: authHeaders() });
    if (r.status === 401 || r.status === 403) {
      const body = await r.json().catch(() => ({}));
      showBanner(`Not authorised: ${body.error || r.status}. Open the URL printed by the commander (it carries ?token=…).`);
    }
  } catch (e) { /* server down: the connection badge says it */ }
}

function setConn(up) {
  dash.connected = up;
  const el = document.getElementById("conn");
  el.textContent = up ? "live" : "disconnected";
  el.className = "conn " + (up ? "up" : "down");
}
function showBanner(text) { const b = document.getElementById("auth-banner"); b.textContent = text; b.hidden = false; }
function hideBanner() { document.getElementById("auth-banner").hidden = true; }

// ---- commands -------------------------------------------------------------------------------
function confirmDialog(text) {
  return new Promise((resolve) => {
    const modal = document.getElementById("confirm");
    const ok = document.getElementById("confirm-ok");
    const cancel = document.getElementById("confirm-cancel");
    document.getElementById("confirm-text").textContent = text;
    modal.hidden = false;
    cancel.focus();
    const done = (answer) => {
      modal.hidden = true;
      ok.onclick = cancel.onclick = null;
      document.removeEventListener("keydown", onKey);
      resolve(answer);
    };
    const onKey = (ev) => { if (ev.key === "Escape") done(false); };
    ok.onclick = () => done(true);
    cancel.onclick = () => done(false);
    document.addEventListener("keydown", onKey);
  });
}

function showResult(status, text) {
  const el = document.getElementById("result");
  el.dataset.status = status;
  el.textContent = text;
}

async function sendCommand(name, vehicle, group) {
  const label = group != null ? `${name} group ${group}` : vehicle != null ? `${name} vehicle ${vehicle}` : name;
  showResult("pending", `${label}: sending…`);
  const body = { command: name };
  if (vehicle != null) body.vehicle = vehicle;
  if (group != null) body.group = group;
  try {
    const r = await fetch("/api/command", {
      method: "POST", headers: { "Content-Type": "application/json", ...authHeaders() }, body: JSON.stringify(body),
    });
    const data = await r.json().catch(() => ({ error: `HTTP ${r.status}` }));
    if (!r.ok) showResult("error", `${label}: error ${r.status} — ${data.error}`);
    else if (data.accepted) showResult("accepted", `${label}: accepted — ${data.message}`);
    else showResult("refused", `${label}: refused — ${data.message}`);
  } catch (e) {
    showResult("error", `${label}: no answer from the commander (${e})`);
  }
}

document.addEventListener("click", async (ev) => {
  const btn = ev.target.closest("button[data-command]");
  if (!btn) return;
  const name = btn.dataset.command;
  const vehicle = btn.dataset.vehicle ? parseInt(btn.dataset.vehicle, 10) : null;
  const group = btn.dataset.group || null;
  if (btn.dataset.confirm && !(await confirmDialog(btn.dataset.confirm))) {
    const who = group != null ? " group " + group : vehicle != null ? " vehicle " + vehicle : "";
    showResult("none", `${name}${who}: cancelled`);
    return;
  }
  btn.disabled = true;
  try { await sendCommand(name, vehicle, group); } finally { btn.disabled = false; }
});

// ---- rendering ------------------------------------------------------------------------------
function render() {
  const s = dash.state;
  if (!s) return;
  document.getElementById("mission").textContent = s.mission || "—";
  document.getElementById("phase").textContent = s.phase || "—";
  document.getElementById("next-phase").textContent = nextPhaseText(s.next_phase);
  document.getElementById("elapsed").textContent = fmt(s.elapsed, 1, " s");
  const tick = s.tick || {};
  document.getElementById("tick-status").textContent = tick.status || "—";
  document.getElementById("misses").textContent = tick.deadline_misses ?? "—";
  renderTable(s);
  renderGroups(s);
  drawTopView(document.getElementById("topview"), s);
  drawPlots();
  const key = s.report || null;
  if (key !== dash.reportKey) { dash.reportKey = key; loadReport(); }
}

function cell(tr, i) {
  while (tr.children.length <= i) tr.appendChild(document.createElement("td"));
  return tr.children[i];
}

function renderTable(s) {
  const tbody = document.querySelector("#vehicles tbody");
  const seen = new Set();
  for (const v of s.vehicles) {
    seen.add(String(v.id));
    let tr = tbody.querySelector(`tr[data-id="${v.id}"]`);
    if (!tr) {
      tr = document.createElement("tr");
      tr.dataset.id = v.id;
      tbody.appendChild(tr);
      const btn = document.createElement("button");
      btn.textContent = "Land";
      btn.className = "danger";
      btn.dataset.command = "land";
      btn.dataset.vehicle = v.id;
      btn.dataset.confirm = `Land vehicle ${v.id}?`;
      cell(tr, 11).appendChild(btn);
      const back = document.createElement("button");
      back.textContent = "Rejoin";
      back.dataset.command = "rejoin";
      back.dataset.vehicle = v.id;
      back.dataset.confirm = `Take vehicle ${v.id} back into the formation (OFFBOARD)?`;
      cell(tr, 11).appendChild(back);
    }
    const st = v.state || "ok";
    tr.className = "st-" + st;
    tr.dataset.state = st;
    tr.dataset.landed = v.landed;
    const c0 = cell(tr, 0);
    if (!c0.firstChild) {
      const dot = document.createElement("span"); dot.className = "vdot";
      c0.append(dot, document.createTextNode(String(v.id)));
    }
    c0.firstChild.style.background = vehicleColor(v.id);  // CSSOM, allowed by the CSP
    cell(tr, 1).innerHTML = `<span class="badge st-${st}">${STATE_LABEL[st] || st}</span>`;
    cell(tr, 2).textContent = fmt(v.link_age, 1, " s") +
      (v.pose_age == null ? "" : " · pose " + fmt(v.pose_age, 2, " s")) +
      (v.pose_delay == null ? "" : " (delivered " + fmt(v.pose_delay * 1000, 0, " ms") + " late)") +
      (v.spoofers && v.spoofers.length ? " ⚠ spoofed by " + v.spoofers.join(", ") : "");
    cell(tr, 3).textContent = v.mode;
    cell(tr, 4).textContent = v.armed ? "armed" : "disarmed";
    cell(tr, 5).textContent = v.landed;
    cell(tr, 6).textContent = v.battery == null ? "—" : Math.round(v.battery * 100) + " %";
    cell(tr, 7).textContent = (v.gps_fix == null ? "—" : GPS_FIX[v.gps_fix] || "fix " + v.gps_fix) +
      (v.rtcm_age == null ? "" : " · RTCM " + fmt(v.rtcm_age, 1, " s") + " ago");
    cell(tr, 7).className = "gps";
    tr.dataset.gpsFix = v.gps_fix == null ? "" : v.gps_fix;
    cell(tr, 8).textContent = fmt(v.error, 2, " m");
    cell(tr, 8).className = "err";
    const p = v.position || [];
    cell(tr, 9).textContent = p.length === 3 ? p.map((c) => c.toFixed(1)).join(", ") : "—";
    const d = v.disturbance || [];
    cell(tr, 10).textContent = d.length >= 3 && d.slice(0, 3).every((c) => c != null)
      ? d.slice(0, 3).map((c) => c.toFixed(2)).join(", ") : "—";
    cell(tr, 10).className = "dist";
  }
  for (const tr of [...tbody.children]) if (!seen.has(tr.dataset.id)) tr.remove();
}

// One row per group of a mission flown as groups: its vehicles and the four group commands
// (the runner's hold/land/rtl/rejoin GROUP, the console's too); hidden without groups.
const GROUP_BUTTONS = [
  ["hold_group", "Hold", ""], ["land_group", "Land", "danger"], ["rtl_group", "RTL", "danger"],
  ["rejoin_group", "Rejoin", ""],
];
const GROUP_CONFIRM = {
  land_group: (g, ids) => `Land group ${g} (vehicles ${ids})?`,
  rtl_group: (g, ids) => `Return group ${g} (vehicles ${ids}) to launch?`,
  rejoin_group: (g, ids) => `Take group ${g} (vehicles ${ids}) back into its formation (OFFBOARD)?`,
};

function renderGroups(s) {
  const groups = s.groups || {};
  const names = Object.keys(groups);
  const panel = document.getElementById("groups");
  panel.hidden = names.length === 0;
  const tbody = document.querySelector("#group-table tbody");
  for (const name of names) {
    if (tbody.querySelector(`tr[data-group="${CSS.escape(name)}"]`)) continue;
    const ids = groups[name].join(", ");
    const tr = document.createElement("tr");
    tr.dataset.group = name;
    cell(tr, 0).textContent = name;
    cell(tr, 1).textContent = ids;
    for (const [command, label, cls] of GROUP_BUTTONS) {
      const b = document.createElement("button");
      b.textContent = label;
      if (cls) b.className = cls;
      b.dataset.command = command;
      b.dataset.group = name;
      if (GROUP_CONFIRM[command]) b.dataset.confirm = GROUP_CONFIRM[command](name, ids);
      cell(tr, 2).appendChild(b);
    }
    tbody.appendChild(tr);
  }
  for (const tr of [...tbody.children]) if (!(tr.dataset.group in groups)) tr.remove();
}

function fitCanvas(canvas) {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
    canvas.width = Math.round(w * dpr); canvas.height = Math.round(h * dpr);
  }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  return [ctx, w, h];
}

function niceStep(span, target) {
  const raw = span / Math.max(1, target);
  const mag = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const m of [1, 2, 5, 10]) if (m * mag >= raw) return m * mag;
  return 10 * mag;
}

function drawTopView(canvas, s) {
  const [ctx, w, h] = fitCanvas(canvas);
  const pts = [];
  for (const v of s.vehicles) {
    if (v.position) pts.push(v.position);
    if (v.slot) pts.push(v.slot);
  }
  const route = dash.plan ? dash.plan.route : [];
  for (const p of route) pts.push(p);
  let xmin = -5, xmax = 5, ymin = -5, ymax = 5;
  if (pts.length) {
    xmin = Math.min(...pts.map((p) => p[0])); xmax = Math.max(...pts.map((p) => p[0]));
    ymin = Math.min(...pts.map((p) => p[1])); ymax = Math.max(...pts.map((p) => p[1]));
  }
  const cx = (xmin + xmax) / 2, cy = (ymin + ymax) / 2;
  const span = Math.max(xmax - xmin, ymax - ymin, 10) * 1.25;
  const scale = Math.min(w, h) / span;   // px per metre, equal on both axes
  const X = (x) => w / 2 + (x - cx) * scale, Y = (y) => h / 2 - (y - cy) * scale;
  // grid
  const step = niceStep(span, 8);
  ctx.strokeStyle = "#1f2737"; ctx.lineWidth = 1; ctx.fillStyle = "#56627a"; ctx.font = "11px system-ui";
  const x0 = Math.floor((cx - w / scale / 2) / step) * step, y0 = Math.floor((cy - h / scale / 2) / step) * step;
  for (let x = x0; X(x) <= w; x += step) {
    ctx.beginPath(); ctx.moveTo(X(x), 0); ctx.lineTo(X(x), h); ctx.stroke();
    ctx.fillText(`${+x.toFixed(1)}`, X(x) + 3, h - 4);
  }
  for (let y = y0; Y(y) >= 0; y += step) {
    ctx.beginPath(); ctx.moveTo(0, Y(y)); ctx.lineTo(w, Y(y)); ctx.stroke();
    ctx.fillText(`${+y.toFixed(1)}`, 3, Y(y) - 3);
  }
  ctx.fillText("E (m) →", w - 56, h - 18); ctx.fillText("↑ N (m)", 4, 14);
  // the planned route of the reference (formation centre), under everything else
  canvas.dataset.routePoints = String(route.length);
  if (route.length) {
    ctx.strokeStyle = "rgba(230,235,245,.35)"; ctx.lineWidth = 1; ctx.setLineDash([]);
    ctx.beginPath(); ctx.moveTo(X(route[0][0]), Y(route[0][1]));
    for (const p of route) ctx.lineTo(X(p[0]), Y(p[1]));
    ctx.stroke();
    ctx.fillStyle = "rgba(230,235,245,.5)";
    ctx.beginPath(); ctx.arc(X(route[0][0]), Y(route[0][1]), 3, 0, 2 * Math.PI); ctx.fill();
  }
  const byId = new Map(s.vehicles.map((v) => [v.id, v]));
  // graph edges between current positions
  ctx.strokeStyle = "rgba(170,180,200,.45)"; ctx.lineWidth = 1.5; ctx.setLineDash([]);
  for (const [a, b] of s.edges || []) {
    const va = byId.get(a), vb = byId.get(b);
    if (!va || !vb || !va.position || !vb.position) continue;
    ctx.beginPath(); ctx.moveTo(X(va.position[0]), Y(va.position[1]));
    ctx.lineTo(X(vb.position[0]), Y(vb.position[1])); ctx.stroke();
  }
  // slots and the line to them
  for (const v of s.vehicles) {
    if (!v.slot || !v.position) continue;
    const col = vehicleColor(v.id);
    ctx.strokeStyle = col; ctx.lineWidth = 1; ctx.setLineDash([4, 4]);
    ctx.beginPath(); ctx.moveTo(X(v.position[0]), Y(v.position[1])); ctx.lineTo(X(v.slot[0]), Y(v.slot[1])); ctx.stroke();
    ctx.setLineDash([]); ctx.lineWidth = 2;
    ctx.beginPath(); ctx.arc(X(v.slot[0]), Y(v.slot[1]), Math.max(7, 0.5 * scale), 0, 2 * Math.PI); ctx.stroke();
  }
  // vehicles: a triangle pointing along yaw (ENU, from east counter-clockwise)
  for (const v of s.vehicles) {
    if (!v.position) continue;
    const px = X(v.position[0]), py = Y(v.position[1]), yaw = v.yaw || 0, r = 11;
    const pt = (a, d) => [px + d * Math.cos(a), py - d * Math.sin(a)];
    const tip = pt(yaw, r * 1.3), l = pt(yaw + 2.5, r), rr = pt(yaw - 2.5, r);
    ctx.beginPath(); ctx.moveTo(...tip); ctx.lineTo(...l); ctx.lineTo(px, py); ctx.lineTo(...rr); ctx.closePath();
    ctx.fillStyle = vehicleColor(v.id); ctx.fill();
    const st = v.state || "ok";
    ctx.lineWidth = st === "ok" ? 1 : 3; ctx.strokeStyle = st === "ok" ? "#0b0e14" : STATE_COLOR[st] || "#fff";
    ctx.stroke();
    ctx.fillStyle = "#e4e8f0"; ctx.font = "bold 12px system-ui";
    ctx.fillText(String(v.id), px + 12, py - 8);
    ctx.fillStyle = "#8d98ad"; ctx.font = "11px system-ui";
    ctx.fillText(`${v.position[2].toFixed(1)} m${st !== "ok" ? " · " + (STATE_LABEL[st] || st) : ""}`, px + 12, py + 6);
  }
  // scale bar
  const bar = niceStep(span, 5);
  ctx.strokeStyle = "#c9d1e0"; ctx.lineWidth = 2;
  ctx.beginPath(); ctx.moveTo(w - 20 - bar * scale, 20); ctx.lineTo(w - 20, 20); ctx.stroke();
  ctx.fillStyle = "#c9d1e0"; ctx.fillText(`${bar} m`, w - 20 - bar * scale, 34);
}

function drawPlot(canvas, series, opts = {}) {
  const [ctx, w, h] = fitCanvas(canvas);
  const L = 44, R = 8, T = 8, B = 18;
  const samples = dash.samples;
  const tmax = samples.length ? samples[samples.length - 1].t : 0;
  // Show what we have (at least 30 s, at most the server's history window), growing in 30 s steps.
  const have = samples.length ? tmax - samples[0].t : 0;
  const shown = Math.min(dash.window, Math.max(30, Math.ceil(have / 30) * 30));
  const tmin = tmax - shown;
  let ymin = Infinity, ymax = -Infinity;
  for (const s of series) {
    for (const [, y] of s.points) {
      if (y === null) continue;  // a gap, not a zero
      if (y < ymin) ymin = y;
      if (y > ymax) ymax = y;
    }
  }
  if (!Number.isFinite(ymin)) { ymin = 0; ymax = 1; }
  if (opts.zero) ymin = Math.min(0, ymin);
  if (ymax - ymin < 1e-9) ymax = ymin + 1;
  ymax += (ymax - ymin) * 0.08;
  const X = (t) => L + (t - tmin) / (tmax - tmin || 1) * (w - L - R);
  const Y = (y) => T + (1 - (y - ymin) / (ymax - ymin)) * (h - T - B);
  ctx.font = "10px system-ui"; ctx.fillStyle = "#6b768c"; ctx.strokeStyle = "#1f2737"; ctx.lineWidth = 1;
  const ys = niceStep(ymax - ymin, 4);
  for (let y = Math.ceil(ymin / ys) * ys; y <= ymax; y += ys) {
    ctx.beginPath(); ctx.moveTo(L, Y(y)); ctx.lineTo(w - R, Y(y)); ctx.stroke();
    ctx.fillText(+y.toFixed(3) + "", 4, Y(y) + 3);
  }
  const xs = niceStep(shown, 6);
  for (let d = 0; d <= shown; d += xs) {
    const t = tmax - d;
    ctx.beginPath(); ctx.moveTo(X(t), T); ctx.lineTo(X(t), h - B); ctx.stroke();
    ctx.fillText(d === 0 ? "now" : `−${d} s`, X(t) - 12, h - 5);
  }
  for (const s of series) {
    ctx.strokeStyle = s.color; ctx.lineWidth = s.width || 1.6; ctx.setLineDash(s.dash || []);
    ctx.beginPath();
    let pen = false;
    for (const [t, y] of s.points) {
      if (y === null) { pen = false; continue; }
      if (pen) ctx.lineTo(X(t), Y(y)); else { ctx.moveTo(X(t), Y(y)); pen = true; }
    }
    ctx.stroke();
  }
  ctx.setLineDash([]);
  let lx = L + 6;
  ctx.font = "11px system-ui";
  for (const s of series) {
    if (!s.label) continue;
    ctx.fillStyle = s.color; ctx.fillRect(lx, T + 4, 10, 3);
    ctx.fillStyle = "#c9d1e0"; ctx.fillText(s.label, lx + 13, T + 9);
    lx += 20 + ctx.measureText(s.label).width;
  }
}

function pointsOf(getter) {
  const out = [];
  for (const s of dash.samples) {
    const y = getter(s);
    out.push([s.t, (y === null || y === undefined) ? null : y]);
  }
  return out;
}

function drawPlots() {
  const ids = dash.state ? dash.state.vehicles.map((v) => v.id) : [];
  drawPlot(document.getElementById("plot-alt"),
    ids.map((id) => ({ label: String(id), color: vehicleColor(id), points: pointsOf((s) => s.alt[id]) })),
    { zero: true });
  drawPlot(document.getElementById("plot-err"), [
    { label: "formation", color: "#d946ef", points: pointsOf((s) => s.formation_error) },
    { label: "tracking", color: "#f0a020", points: pointsOf((s) => s.tracking_error) },
  ], { zero: true });
  drawPlot(document.getElementById("plot-solve"), [
    { label: "solve", color: "#4c8dff", points: pointsOf((s) => (s.solve_time == null ? null : s.solve_time * 1000)) },
    { label: "deadline", color: "#e5484d", dash: [5, 4], points: pointsOf((s) => (s.deadline == null ? null : s.deadline * 1000)) },
  ], { zero: true });
}

// ---- report ---------------------------------------------------------------------------------
function esc(t) { const d = document.createElement("div"); d.textContent = String(t); return d.innerHTML; }

function flatten(obj, prefix = "", out = []) {
  for (const [k, v] of Object.entries(obj)) {
    const key = prefix ? `${prefix}.${k}` : k;
    if (v && typeof v === "object" && !Array.isArray(v) && prefix.split(".").length < 3) flatten(v, key, out);
    else out.push([key, v]);
  }
  return out;
}

async function loadReport() {
  const section = document.getElementById("report");
  if (!dash.reportKey) { section.hidden = true; return; }
  let data;
  try {
    const r = await fetch("/api/report", { headers: authHeaders() });
    data = await r.json();
    if (!r.ok || !data.available) { section.hidden = true; return; }
  } catch (e) { return; }
  document.getElementById("report-path").textContent = data.path;
  const metrics = document.getElementById("report-metrics");
  if (data.metrics && typeof data.metrics === "object") {
    const rows = flatten(data.metrics).map(([k, v]) =>
      `<tr><td>${esc(k)}</td><td>${esc(typeof v === "number" ? +v.toPrecision(5) : JSON.stringify(v))}</td></tr>`);
    metrics.innerHTML = `<table class="metrics"><thead><tr><th>metric</th><th>value</th></tr></thead><tbody>${rows.join("")}</tbody></table>`;
  } else if (data.metrics_md) {
    metrics.innerHTML = `<pre>${esc(data.metrics_md)}</pre>`;
  } else metrics.innerHTML = "";
  const figs = document.getElementById("report-figures");
  figs.innerHTML = "";
  const others = [];
  for (const f of data.files) {
    if (["png", "svg", "jpg", "jpeg"].includes(f.kind)) {
      const fig = document.createElement("figure");
      const img = document.createElement("img");
      img.src = withToken(f.url); img.alt = f.name; img.loading = "lazy";
      const cap = document.createElement("figcaption"); cap.textContent = f.name;
      fig.append(img, cap); figs.appendChild(fig);
    } else others.push(f);
  }
  if (others.length) {
    const p = document.createElement("p"); p.className = "files";
    for (const f of others) {
      const a = document.createElement("a"); a.href = withToken(f.url); a.textContent = f.name; a.target = "_blank";
      p.appendChild(a);
    }
    figs.appendChild(p);
  }
  section.hidden = false;
}

window.addEventListener("resize", render);
connect();
