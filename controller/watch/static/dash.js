// hammer dash: the page. Its own small canvas charts (no library, no request beyond this
// origin); the server pushes a "tick" at 25 Hz with what is new of the chosen bench.
"use strict";

const MAX_POINTS = 20000;
const state = {
  bench: null, allow: false, impacts: [], faults: [], samples: [], loops: [],
  view: null, lastTick: 0, latencies: [], connected: false,
};
window.__hammer = state; // for tests and the latency benchmark

const $ = (id) => document.getElementById(id);

function fmt(x, digits) {
  return (typeof x === "number" && isFinite(x)) ? x.toFixed(digits) : "—";
}

// --- charts ---------------------------------------------------------------------------------

function chart(canvas, series, opts) {
  // series: [{x: [...], y: [...], color, dash, marks}] ; opts: {refs: [{y, color, dash}]}
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== w * dpr || canvas.height !== h * dpr) {
    canvas.width = w * dpr; canvas.height = h * dpr;
  }
  const g = canvas.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.clearRect(0, 0, w, h);
  let xs = [], ys = [];
  for (const s of series) {
    for (let i = 0; i < s.x.length; i++) {
      if (isFinite(s.x[i]) && isFinite(s.y[i])) { xs.push(s.x[i]); ys.push(s.y[i]); }
    }
  }
  for (const r of (opts.refs || [])) if (isFinite(r.y)) ys.push(r.y);
  if (!xs.length) {
    g.fillStyle = "#999"; g.fillText("no data yet", w / 2 - 25, h / 2); return;
  }
  let x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  if (opts.yZero) y0 = Math.min(0, y0);
  if (opts.logY) { y0 = Math.max(y0, 0.1); }
  if (x1 === x0) x1 = x0 + 1;
  if (y1 === y0) { y1 = y0 + 1; }
  const pad = { l: 52, r: 8, t: 6, b: 18 };
  const ty = opts.logY ? (v) => Math.log10(Math.max(v, 0.1)) : (v) => v;
  const Y0 = ty(y0), Y1 = ty(y1) + (ty(y1) - ty(y0)) * 0.05;
  const px = (v) => pad.l + (v - x0) / (x1 - x0) * (w - pad.l - pad.r);
  const py = (v) => h - pad.b - (ty(v) - Y0) / (Y1 - Y0) * (h - pad.t - pad.b);
  g.strokeStyle = "#ccc"; g.lineWidth = 1; g.fillStyle = "#666"; g.font = "10px sans-serif";
  for (let k = 0; k <= 4; k++) {
    const Yv = Y0 + (Y1 - Y0) * k / 4, yv = opts.logY ? Math.pow(10, Yv) : Yv;
    const yy = h - pad.b - k / 4 * (h - pad.t - pad.b);
    g.beginPath(); g.moveTo(pad.l, yy); g.lineTo(w - pad.r, yy); g.stroke();
    g.fillText(Math.abs(yv) >= 100 ? yv.toFixed(0) : yv.toPrecision(3), 2, yy + 3);
  }
  g.fillText(String(Math.round(x0)), pad.l, h - 4);
  g.fillText(String(Math.round(x1)), w - pad.r - 30, h - 4);
  for (const r of (opts.refs || [])) {
    if (!isFinite(r.y)) continue;
    g.strokeStyle = r.color; g.setLineDash(r.dash); g.beginPath();
    g.moveTo(pad.l, py(r.y)); g.lineTo(w - pad.r, py(r.y)); g.stroke(); g.setLineDash([]);
  }
  for (const s of series) {
    g.strokeStyle = s.color; g.fillStyle = s.color; g.lineWidth = 1.2; g.setLineDash(s.dash || []);
    g.beginPath();
    let started = false;
    for (let i = 0; i < s.x.length; i++) {
      if (!isFinite(s.y[i]) || !isFinite(s.x[i])) { started = false; continue; }
      const X = px(s.x[i]), Yp = py(s.y[i]);
      if (s.marks) { mark(g, X, Yp, s.marks[i]); continue; }
      if (started) g.lineTo(X, Yp); else { g.moveTo(X, Yp); started = true; }
    }
    if (!s.marks) g.stroke();
    g.setLineDash([]);
  }
}

function mark(g, x, y, kind) {
  g.beginPath();
  if (kind === "high") { g.moveTo(x, y - 3); g.lineTo(x - 3, y + 2); g.lineTo(x + 3, y + 2); }
  else if (kind === "low") { g.moveTo(x, y + 3); g.lineTo(x - 3, y - 2); g.lineTo(x + 3, y - 2); }
  else { g.arc(x, y, 1.6, 0, 2 * Math.PI); }
  g.fill();
}

function draw() {
  const imp = state.impacts;
  const seq = imp.map((d) => d.seq);
  const refs = (state.view && state.view.refs) || {};
  chart($("c-speed"), [{ x: seq, y: imp.map((d) => d.v_pre ?? NaN), color: "#1f77b4" }], {
    refs: [{ y: refs.v_res, color: "#d62728", dash: [6, 4] }, { y: refs.v_best, color: "#2ca02c", dash: [2, 3] }],
  });
  chart($("c-ts"), [{ x: seq, y: imp.map((d) => (d.t_s ?? NaN) * 1e3), color: "#ff7f0e" }], {
    refs: [{ y: (refs.t_s_best ?? NaN) * 1e3, color: "#2ca02c", dash: [2, 3] }],
  });
  chart($("c-freq"), [{ x: seq, y: imp.map((d) => (d.dt ? 1 / d.dt : NaN)), color: "#9467bd" }], {});
  chart($("c-v0"), [{ x: seq, y: imp.map((d) => d.v0_est ?? NaN), color: "#8c564b", marks: imp.map((d) => d.branch) }], {});
  const s = state.samples, t = s.map((r) => r[0] / 1e9);
  const now = t.length ? t[t.length - 1] : 0;
  const recent = (arr) => arr.filter((_, i) => t[i] >= now - 2);
  const tt = recent(t), cmd = state.view && state.view.state ? state.view.state.i_cmd_A : NaN;
  chart($("c-current"), [
    { x: tt, y: recent(s.map((r) => r[1])), color: "#1f77b4" },
    { x: tt, y: recent(s.map((r) => r[2])), color: "#ff7f0e" },
  ], { refs: [{ y: cmd, color: "#555", dash: [5, 4] }], yZero: true });
  const L = state.loops, k = L.map((_, i) => i + 1);
  chart($("c-loop"), ["p50", "p99", "max"].map((key, j) => ({
    x: k, y: L.map((d) => d.lateness_us ? d.lateness_us[key] : NaN), color: ["#2ca02c", "#ff7f0e", "#d62728"][j],
  })), { logY: true });
}

// --- numbers and tables ---------------------------------------------------------------------

function pill(el, text, cls) { el.textContent = text; el.className = "pill " + (cls || ""); }

function show() {
  const v = state.view, last = state.impacts[state.impacts.length - 1];
  $("impacts").textContent = String(last ? last.seq : 0);
  $("v-last").textContent = fmt(last && last.v_pre, 4);
  $("t-s-now").textContent = fmt(v && v.state ? v.state.t_s * 1e3 : NaN, 3);
  $("freq").textContent = fmt(last && last.dt ? 1 / last.dt : NaN, 2);
  $("v0").textContent = fmt(last && last.v0_est, 4);
  $("branch").textContent = last && last.branch ? "(" + last.branch + ")" : "";
  const st = v && v.state;
  $("strategy").textContent = st ? st.mode : "—";
  const loop = v && v.loop;
  $("lateness").textContent = loop ? [loop.lateness_us.p50, loop.lateness_us.p99, loop.lateness_us.max].map((x) => fmt(x, 0)).join(" / ") : "—";
  $("overruns").textContent = loop ? String(loop.overruns) : "—";
  $("cpu").textContent = fmt(loop && loop.cpu_percent, 1);
  const alive = v && v.alive;
  pill($("daemon"), "daemon: " + (alive ? "alive" : (v ? "gone" : "none")), alive ? "ok" : "bad");
  const status = v && v.status;
  const dev = status && status.device;
  pill($("device"), "device: " + (dev ? dev.name + " v" + dev.protocol_version : "—"), dev && alive ? "ok" : "warn");
  if (st) {
    const reason = st.stopped_reason;
    const text = reason === "estop" ? "E-STOP latched" : reason ? "stopped: " + reason : st.driving ? "driving" : "stopped (coils off)";
    pill($("safety"), text, reason ? "bad" : st.driving ? "ok" : "warn");
  }
  const body = $("faults").querySelector("tbody");
  body.textContent = "";
  for (const f of state.faults.slice(-20).reverse()) {
    const tr = document.createElement("tr");
    for (const c of [fmt(f.t, 3), f.code, f.detail]) {
      const td = document.createElement("td"); td.textContent = c; tr.appendChild(td);
    }
    body.appendChild(tr);
  }
  const link = $("link").querySelector("tbody");
  link.textContent = "";
  const counters = (status && status.link) || {};
  if (status && !Object.keys(counters).length) {
    const tr = document.createElement("tr"), td = document.createElement("td");
    td.textContent = "in process: no link"; tr.appendChild(td); link.appendChild(tr);
  }
  for (const [key, value] of Object.entries(counters)) {
    const tr = document.createElement("tr");
    const a = document.createElement("td"), b = document.createElement("td");
    a.textContent = key; b.textContent = String(value); tr.append(a, b); link.appendChild(tr);
  }
  const refs = (v && v.refs) || {};
  $("footer").textContent = "v_res " + fmt(refs.v_res, 4) + " m/s, best fixed t_s " +
    fmt(refs.t_s_best ? refs.t_s_best * 1e3 : NaN, 3) + " ms → " + fmt(refs.v_best, 4) +
    " m/s; malformed payloads dropped: " + (state.malformed || 0);
}

function notice() {
  const v = state.view;
  let text = "";
  if (!state.connected) text = "no connection to the dashboard server: reconnecting…";
  else if (!state.benchList || !state.benchList.length) text = "no daemon seen on the network yet: waiting for one…";
  else if (v && !v.alive) text = "daemon " + v.bench + " is gone (its liveliness token was withdrawn): waiting for it to come back…";
  $("notice").textContent = text;
}

// --- the connection -------------------------------------------------------------------------

function append(list, items, max) {
  for (const x of items) list.push(x);
  if (list.length > max) list.splice(0, list.length - max);
}

function take(msg) {
  if (msg.type === "hello") {
    state.allow = msg.allow_commands;
    $("controls").hidden = !state.allow;
    return;
  }
  if (msg.type !== "tick") return;
  state.malformed = msg.malformed;
  state.benchList = msg.benches;
  const sel = $("bench");
  const ids = msg.benches.map((b) => b.id).join(",");
  if (sel.dataset.ids !== ids) {
    sel.dataset.ids = ids; sel.textContent = "";
    for (const b of msg.benches) {
      const o = document.createElement("option"); o.value = b.id; o.textContent = b.id; sel.appendChild(o);
    }
  }
  for (const o of sel.options) {
    const b = msg.benches.find((x) => x.id === o.value);
    o.textContent = o.value + (b && b.alive ? " ●" : " ○");
  }
  if (msg.selected) { sel.value = msg.selected; state.bench = msg.selected; }
  const v = msg.view;
  if (v) {
    if (v.type === "snapshot") { state.impacts = []; state.faults = []; state.samples = []; state.loops = []; }
    append(state.impacts, v.impacts, MAX_POINTS);
    append(state.faults, v.faults, 500);
    append(state.samples, v.samples, 5000);
    if (v.loop && v.loop_n !== state.loopN) {  // a new once-a-second loop record
      state.loopN = v.loop_n;
      state.loops.push(v.loop); if (state.loops.length > 600) state.loops.shift();
    }
    const received = Date.now() * 1e6;
    for (const d of v.impacts) {  // device impact → this page, ms (the benchmark reads them)
      if (d.t_host_ns) state.latencies.push((received - msg.server_wall_ns + (msg.server_mono_ns - d.t_host_ns)) / 1e6);
    }
    if (state.latencies.length > 5000) state.latencies.splice(0, state.latencies.length - 5000);
    state.view = v;
  }
  state.dirty = true;
}

function connect() {
  const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws" +
    (state.bench ? "?bench=" + encodeURIComponent(state.bench) : "");
  const ws = new WebSocket(url);
  state.ws = ws;
  ws.onopen = () => { state.connected = true; notice(); };
  ws.onmessage = (ev) => {
    try { take(JSON.parse(ev.data)); } catch (err) { state.malformed = (state.malformed || 0) + 1; }
  };
  ws.onclose = () => { state.connected = false; notice(); setTimeout(connect, 1000); };
}

async function command(name, value) {
  const reply = $("reply");
  try {
    const res = await fetch("/api/cmd/" + name, {
      method: "POST", headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ bench: state.bench, value: value }),
    });
    const doc = await res.json();
    reply.textContent = name + ": " + JSON.stringify(doc);
    reply.className = "reply" + (doc.ok ? "" : " bad");
  } catch (err) {
    reply.textContent = name + ": " + err; reply.className = "reply bad";
  }
}

$("estop").onclick = () => command("estop", null);
for (const b of document.querySelectorAll("#controls button[data-cmd]")) {
  b.onclick = () => {
    const name = b.dataset.cmd;
    if (name === "t_s") command("t_s", Number($("t_s").value) / 1e3);
    else if (name === "mode") command("mode", $("mode").value);
    else if (name === "current" || name === "freq") command(name, Number($(name).value));
    else command(name, null);
  };
}
$("bench").onchange = (ev) => {
  state.bench = ev.target.value;
  if (state.ws && state.ws.readyState === 1) state.ws.send(JSON.stringify({ select: state.bench }));
};

function frame() {
  if (state.dirty) { state.dirty = false; draw(); show(); notice(); }
  requestAnimationFrame(frame);
}
connect();
requestAnimationFrame(frame);
