// The operator page (docs/api.md, "The operator page"): plain JS, nothing from the network
// but this service. The key lives in sessionStorage (gone when the tab closes) and goes
// out as "Authorization: Bearer" on every request, the live stream's included (read with
// fetch: EventSource cannot send the header).
"use strict";

const KEY = "lfd-deburr-key";
const TRACE_POINTS = 600; // 60 s at 10 Hz per session
const $ = (id) => document.getElementById(id);
const traces = new Map(); // session id -> {t: [], fn: [], ft: [], dz: [], dx: [], dv: []}
let stream = null; // AbortController of the live stream
let lastCells = new Map(); // cell -> state (a running -> idle change reloads the passes)
let timers = [];
let lastPasses = null; // the frames' count of scans posted: the pass list changed

function key() { return sessionStorage.getItem(KEY); }

function el(tag, text, cls) {
  const e = document.createElement(tag);
  if (text !== undefined && text !== null) e.textContent = String(text);
  if (cls) e.className = cls;
  return e;
}

function status(text) { $("status").textContent = text; }

// -- login ---------------------------------------------------------------------------
async function problemText(r) {
  try { const p = await r.json(); return p.detail || p.title || r.statusText; }
  catch (_) { return r.statusText; }
}

function loginError(text) {
  const e = $("login-error");
  e.textContent = text;
  e.hidden = !text;
}

async function api(path) {
  const r = await fetch(path, { headers: { Authorization: "Bearer " + key() } });
  if (r.status === 401) { logout("The key was refused: " + (await problemText(r))); throw new Error("401"); }
  return r;
}

async function tryLogin(k) {
  let r;
  try {
    r = await fetch("/v1/live/passes?limit=1", { headers: { Authorization: "Bearer " + k } });
  } catch (e) {
    loginError("The service cannot be reached (" + e.message + ").");
    return false;
  }
  if (r.status === 401) { loginError("Wrong key: this key is unknown or revoked."); return false; }
  if (r.status === 403) { loginError("This key may not read the cells: " + (await problemText(r))); return false; }
  if (!r.ok) { loginError("The service answered " + r.status + ": " + (await problemText(r))); return false; }
  return true;
}

async function onLogin(ev) {
  ev.preventDefault();
  const k = $("key").value.trim();
  if (!k) { loginError("Type an API key."); return; }
  loginError("");
  if (await tryLogin(k)) {
    sessionStorage.setItem(KEY, k);
    $("key").value = "";
    start();
  }
}

function logout(message) {
  sessionStorage.removeItem(KEY);
  if (stream) { stream.abort(); stream = null; }
  timers.forEach(clearInterval);
  timers = [];
  $("main-view").hidden = true;
  $("logout").hidden = true;
  $("login-view").hidden = false;
  status("");
  loginError(message || "");
}

function start() {
  $("login-view").hidden = true;
  $("main-view").hidden = false;
  $("logout").hidden = false;
  connect();
  loadPasses();
  loadReports();
  timers.push(setInterval(loadPasses, 10000), setInterval(loadReports, 30000));
}

// -- the live stream -----------------------------------------------------------------
async function connect() {
  if (stream) stream.abort();
  const ctl = new AbortController();
  stream = ctl;
  status("connecting…");
  try {
    const r = await fetch("/v1/live", { headers: { Authorization: "Bearer " + key() }, signal: ctl.signal });
    if (r.status === 401) { logout("The key was refused: " + (await problemText(r))); return; }
    if (!r.ok) throw new Error(r.status + " " + (await problemText(r)));
    status("live");
    const reader = r.body.getReader();
    const dec = new TextDecoder();
    let buf = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) break;
      buf += dec.decode(value, { stream: true });
      let i;
      while ((i = buf.indexOf("\n\n")) >= 0) {
        const chunk = buf.slice(0, i);
        buf = buf.slice(i + 2);
        const end = onEvent(chunk);
        if (end === "key revoked") { logout("The key was revoked."); return; }
        if (end) throw new Error(end);
      }
    }
    throw new Error("the stream ended");
  } catch (e) {
    if (ctl.signal.aborted) return;
    status("disconnected (" + e.message + "); retrying…");
    setTimeout(() => { if (stream === ctl && key()) connect(); }, 2000);
  }
}

function onEvent(chunk) {
  let event = "message";
  const data = [];
  for (const line of chunk.split("\n")) {
    if (line.startsWith("event:")) event = line.slice(6).trim();
    else if (line.startsWith("data:")) data.push(line.slice(5).trimStart());
  }
  if (event === "end") {
    try { return JSON.parse(data.join("\n")).reason || "end"; } catch (_) { return "end"; }
  }
  if (!data.length) return null;
  const frame = JSON.parse(data.join("\n"));
  if (frame.type === "live") render(frame);
  return null;
}

// -- rendering -------------------------------------------------------------------------
function render(frame) {
  renderCells(frame.cells);
  const open = new Set();
  for (const s of frame.sessions) {
    open.add(s.id);
    let tr = traces.get(s.id);
    if (!tr) { tr = { t: [], fn: [], ft: [], dz: [], dx: [], dv: [] }; traces.set(s.id, tr); }
    const t = s.t;
    if (t === null || (tr.t.length && t <= tr.t[tr.t.length - 1])) continue; // no new cycle
    tr.t.push(t);
    for (const k of ["fn", "ft", "dz", "dx", "dv"]) tr[k].push(s[k] === undefined ? null : s[k]);
    if (tr.t.length > TRACE_POINTS) for (const k in tr) tr[k].shift();
  }
  // the session shown: the newest open one, else the last one seen
  const shown = frame.sessions.length ? frame.sessions[frame.sessions.length - 1].id : [...traces.keys()].pop();
  for (const id of [...traces.keys()]) if (!open.has(id) && id !== shown) traces.delete(id);
  drawTraces(shown);
  renderAlarms(frame.alarms);
  let closed = false;
  for (const c of frame.cells) {
    const before = lastCells.get(c.cell);
    if (before && before !== "idle" && c.state === "idle") closed = true;
    lastCells.set(c.cell, c.state);
  }
  if (closed || (lastPasses !== null && frame.passes !== lastPasses)) loadPasses();
  lastPasses = frame.passes;
  status("live · " + new Date().toLocaleTimeString());
}

function renderCells(cells) {
  const box = $("cells");
  box.replaceChildren();
  for (const c of cells) {
    const card = el("div", null, "cell state-" + c.state);
    card.dataset.cell = c.cell;
    card.dataset.state = c.state;
    card.append(el("div", c.cell, "name"), el("div", c.state, "state"));
    if (c.session_id) card.append(el("div", "session " + c.session_id, "detail"));
    if (c.policy) card.append(el("div", "policy " + c.policy + (c.model_id ? " · model " + c.model_id : ""), "detail"));
    if (c.alarms && c.alarms.length) card.append(el("div", "alarms: " + c.alarms.join(", "), "detail"));
    box.append(card);
  }
}

function renderAlarms(alarms) {
  const ul = $("alarms");
  ul.replaceChildren();
  if (!alarms.length) { ul.append(el("li", "none", "muted none")); return; }
  for (const a of [...alarms].reverse()) {
    const li = el("li", `${a.time.slice(11, 19)} ${a.cell}: ${a.alarm} ${a.state} (session ${a.session_id}, ${a.count} cycles)`, a.state);
    li.dataset.alarm = a.alarm;
    li.dataset.state = a.state;
    li.dataset.cell = a.cell;
    ul.append(li);
  }
}

const COLORS = { fn: "#1c7ed6", ft: "#e8590c", dz: "#1c7ed6", dx: "#e8590c", dv: "#2f9e44" };

function drawTraces(id) {
  const tr = id ? traces.get(id) : null;
  $("trace-session").textContent = id ? "session " + id : "(no session)";
  plot($("trace-force"), tr, ["fn", "ft"]);
  plot($("trace-corr"), tr, ["dz", "dx", "dv"]);
  const n = tr ? tr.t.length : 0;
  $("trace-force-fig").dataset.points = n;
  $("trace-corr-fig").dataset.points = n;
}

function plot(canvas, tr, keys) {
  const g = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, L = 48, B = 18;
  g.clearRect(0, 0, W, H);
  g.fillStyle = "#fff"; g.fillRect(0, 0, W, H);
  g.strokeStyle = "#d0d5dc"; g.strokeRect(L, 4, W - L - 4, H - B - 4);
  if (!tr || tr.t.length < 1) return;
  let lo = Infinity, hi = -Infinity;
  for (const k of keys) for (const v of tr[k]) if (v !== null) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  if (!isFinite(lo)) return;
  if (hi - lo < 1e-9) { hi += 0.5; lo -= 0.5; }
  const t0 = tr.t[0], t1 = Math.max(tr.t[tr.t.length - 1], t0 + 1e-9);
  const x = (t) => L + (t - t0) / (t1 - t0) * (W - L - 8);
  const y = (v) => 4 + (hi - v) / (hi - lo) * (H - B - 8);
  g.fillStyle = "#5a6372"; g.font = "11px sans-serif";
  g.fillText(hi.toPrecision(3), 2, 14); g.fillText(lo.toPrecision(3), 2, H - B);
  g.fillText(t0.toFixed(2) + " s", L, H - 4); g.fillText(t1.toFixed(2) + " s", W - 60, H - 4);
  for (const k of keys) {
    g.strokeStyle = COLORS[k]; g.lineWidth = 1.5; g.beginPath();
    let pen = false;
    tr.t.forEach((t, i) => {
      const v = tr[k][i];
      if (v === null) { pen = false; return; }
      if (pen) g.lineTo(x(t), y(v)); else g.moveTo(x(t), y(v));
      pen = true;
    });
    g.stroke();
  }
}

// -- passes and reports ----------------------------------------------------------------
async function loadPasses() {
  let doc;
  try {
    const r = await api("/v1/live/passes?limit=200");
    if (!r.ok) return;
    doc = await r.json();
  } catch (_) { return; }
  const passes = doc.passes.slice().reverse(); // oldest first: pass 1, 2, ...
  const body = $("passes").tBodies[0];
  body.replaceChildren();
  passes.forEach((p, i) => {
    const res = p.result || {};
    const tr = el("tr");
    tr.dataset.session = p.session_id;
    const num = (v) => el("td", v === null || v === undefined ? "–" : v.toFixed(4), "num");
    tr.append(el("td", i + 1, "num"), el("td", (p.closed || "").slice(0, 19).replace("T", " ")), el("td", p.cell),
      el("td", p.policy), el("td", p.model_id || "–"), num(res.rms_mm), num(res.max_abs_mm),
      el("td", res.verdict || "–", res.verdict || ""));
    body.prepend(tr); // newest on top
  });
  drawPasses(passes);
}

const SVG = "http://www.w3.org/2000/svg";
function svg(tag, attrs, text) {
  const e = document.createElementNS(SVG, tag);
  for (const k in attrs) e.setAttribute(k, attrs[k]);
  if (text !== undefined) e.textContent = text;
  return e;
}

function drawPasses(passes) {
  const s = $("pass-plot");
  s.replaceChildren();
  const W = 640, H = 220, L = 56, B = 28, T = 10, R = 10;
  s.append(svg("rect", { x: L, y: T, width: W - L - R, height: H - T - B, fill: "none", stroke: "#d0d5dc" }));
  s.append(svg("text", { x: 4, y: H / 2, "font-size": 11, fill: "#5a6372" }, "RMS (mm)"));
  s.append(svg("text", { x: W / 2, y: H - 6, "font-size": 11, fill: "#5a6372" }, "pass"));
  const pts = passes.map((p, i) => [i + 1, p.result ? p.result.rms_mm : null, p]).filter((q) => q[1] !== null && q[1] !== undefined);
  if (!pts.length) {
    s.append(svg("text", { x: W / 2, y: H / 2, "font-size": 12, "text-anchor": "middle", fill: "#7b8594" }, "no pass with a posted scan yet"));
    return;
  }
  const hi = Math.max(...pts.map((q) => q[1])) * 1.1 || 1;
  const n = Math.max(passes.length, 2);
  const x = (i) => L + (i - 1) / (n - 1) * (W - L - R - 10) + 5;
  const y = (v) => T + (hi - v) / hi * (H - T - B);
  s.append(svg("text", { x: L - 4, y: T + 10, "font-size": 10, "text-anchor": "end", fill: "#5a6372" }, hi.toPrecision(3)));
  s.append(svg("text", { x: L - 4, y: H - B, "font-size": 10, "text-anchor": "end", fill: "#5a6372" }, "0"));
  const tol = passes.map((p) => p.result && p.result.tolerance_mm).find((v) => v);
  const byCell = new Map();
  for (const q of pts) { const c = q[2].cell; if (!byCell.has(c)) byCell.set(c, []); byCell.get(c).push(q); }
  const palette = ["#1c7ed6", "#e8590c", "#2f9e44", "#ae3ec9", "#f08c00", "#0c8599"];
  let k = 0;
  for (const [cell, qs] of byCell) {
    const color = palette[k++ % palette.length];
    s.append(svg("polyline", { points: qs.map((q) => x(q[0]) + "," + y(q[1])).join(" "), fill: "none", stroke: color, "stroke-width": 1.5 }));
    for (const q of qs) {
      const dot = svg("circle", { cx: x(q[0]), cy: y(q[1]), r: 3.5, fill: color, class: "pass-point" });
      dot.append(svg("title", {}, `pass ${q[0]} · ${cell} · RMS ${q[1].toFixed(4)} mm`));
      s.append(dot);
    }
    s.append(svg("text", { x: W - R - 4, y: T + 12 * k, "font-size": 10, "text-anchor": "end", fill: color }, cell));
  }
  if (tol && tol < hi) s.append(svg("line", { x1: L, x2: W - R, y1: y(tol), y2: y(tol), stroke: "#c2255c", "stroke-dasharray": "4 3" }));
}

async function loadReports() {
  const ul = $("reports");
  let doc;
  try {
    const r = await api("/v1/reports?limit=20");
    if (!r.ok) { ul.replaceChildren(el("li", "reports: " + (await problemText(r)), "muted none")); return; }
    doc = await r.json();
  } catch (_) { return; }
  ul.replaceChildren();
  if (!doc.reports.length) { ul.append(el("li", "none", "muted none")); return; }
  for (const rep of doc.reports) {
    const li = el("li");
    li.dataset.report = rep.id;
    if (rep.status === "ready") {
      const a = el("a", rep.id);
      a.href = "/v1/reports/" + encodeURIComponent(rep.id) + ".html";
      a.addEventListener("click", (ev) => { ev.preventDefault(); openReport(rep.id); });
      li.append(a, document.createTextNode(" · " + rep.created.slice(0, 19).replace("T", " ")));
    } else {
      li.textContent = `${rep.id} · ${rep.status} ${Math.round(100 * rep.progress)} %`;
    }
    ul.append(li);
  }
}

// a report link needs the key too: fetched with the header, shown from a blob URL
async function openReport(id) {
  const win = window.open("", "_blank");
  const r = await api("/v1/reports/" + encodeURIComponent(id) + ".html");
  if (!r.ok) { if (win) win.close(); status("report " + id + ": " + (await problemText(r))); return; }
  const blob = new Blob([await r.text()], { type: "text/html" });
  const url = URL.createObjectURL(blob);
  if (win) win.location = url; else location.href = url;
}

$("login").addEventListener("submit", onLogin);
$("logout").addEventListener("click", () => logout(""));
if (key()) start();
