// stream-filter operator page. No framework, no build step, nothing fetched from elsewhere.
//
// Theory of operation
// - /ws/control carries every command (the service's one command model) and answers each by id; the page
//   polls {"op": "list"} twice a second for performers, counters and current parameter values.
// - Two subscriptions per selected performer, binary frames: stream=raw (the input) and stream=styled
//   (the output). Frames carry the source's sequence number, so raw and stylised samples of the same
//   moment line up on the plot; the raw curve runs ahead of the stylised one by the look-ahead.
// - Frames only write into fixed-size typed arrays (ring buffers, the latest pose); drawing happens in
//   requestAnimationFrame and only when something new arrived. A 120 Hz stream therefore costs one
//   decode per frame and at most one draw per display refresh, and memory stays flat.
"use strict";

const $ = (id) => document.getElementById(id);
const RING = 2048;              // plot samples kept per stream (17 s at 120 fps)
const WINDOW_S = 5;             // seconds shown on the plot
const SEND_EVERY_MS = 40;       // slider moves are sent at most this often (latest value wins)
const POLL_MS = 500;
const HISTORY = 512;            // raw poses kept so the skeleton view shows raw and stylised of the same moment

const state = {
  token: sessionStorage.getItem("stream-filter-token") || "",
  control: null, nextId: 1, pending: new Map(), pollTimer: 0,
  describe: null, performers: [], selected: null, globalBypass: false,
  streams: { raw: null, styled: null }, streamsFor: null,
  skeleton: null,                 // {names, parents, offsets, positions, unity, order, restScale}
  latest: { raw: null, styled: null },
  history: null,                  // {seq: Int32Array, poses: Float32Array[]}: recent raw poses by seq
  rings: { raw: makeRing(), styled: makeRing() },
  fps: 60, lookaheadFrames: 0, joint: 0, channel: "rx",
  dirty: false, editing: new Map(), sendTimer: 0, outbox: {},
  stats: { messages: { raw: 0, styled: 0 }, draws: 0, hellos: 0, errors: 0, lastSeq: { raw: -1, styled: -1 } },
};
window.sfStats = state.stats;       // read by the browser tests (counts only, no data)

function makeRing() {
  return { seq: new Int32Array(RING).fill(-1), val: new Float32Array(RING), head: 0, n: 0, maxSeq: -1 };
}

// -- access -------------------------------------------------------------------------------------------
function wsUrl(path, params = {}) {
  const q = new URLSearchParams(params);
  if (state.token) q.set("token", state.token);
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const qs = q.toString();
  return `${scheme}://${location.host}${path}${qs ? "?" + qs : ""}`;
}

async function checkSession() {
  const headers = state.token ? { Authorization: "Bearer " + state.token } : {};
  const r = await fetch("/api/session", { headers, cache: "no-store" });
  return r.json();
}

async function start() {
  let session;
  try {
    session = await checkSession();
  } catch (e) {
    setStatus("cannot reach the service: " + e, true);
    setTimeout(start, 2000);
    return;
  }
  if (session.token_required && !session.ok) {
    $("app").hidden = true;
    $("auth").hidden = false;
    $("auth-error").textContent = state.token ? "that token was refused" : "";
    $("token").focus();
    return;
  }
  $("auth").hidden = true;
  $("app").hidden = false;
  connectControl();
}

$("auth-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  state.token = $("token").value.trim();
  sessionStorage.setItem("stream-filter-token", state.token);
  $("token").value = "";
  start();
});

// -- control ------------------------------------------------------------------------------------------
function connectControl() {
  const ws = new WebSocket(wsUrl("/ws/control"));
  state.control = ws;
  setConn("connecting…", "warn");
  ws.onopen = async () => {
    setConn("live", "ok");
    state.describe = await request({ op: "describe" }).catch(() => null);
    fillPresets();
    poll();
    clearInterval(state.pollTimer);
    state.pollTimer = setInterval(poll, POLL_MS);
  };
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    const p = state.pending.get(msg.id);
    if (!p) return;
    state.pending.delete(msg.id);
    if (msg.ok) p.resolve(msg.result); else p.reject(new Error(msg.error));
  };
  ws.onclose = () => {
    clearInterval(state.pollTimer);
    for (const p of state.pending.values()) p.reject(new Error("disconnected"));
    state.pending.clear();
    setConn("disconnected — retrying", "bad");
    setTimeout(start, 1500);   // start() re-checks the token first
  };
}

function request(cmd) {
  const ws = state.control;
  if (!ws || ws.readyState !== WebSocket.OPEN) return Promise.reject(new Error("not connected"));
  const id = state.nextId++;
  return new Promise((resolve, reject) => {
    state.pending.set(id, { resolve, reject });
    ws.send(JSON.stringify({ id, ...cmd }));
  });
}

function command(cmd, what) {
  return request(cmd).then((r) => { setStatus(what ? what + " ✓" : ""); return r; })
    .catch((e) => { setStatus(e.message, true); throw e; });
}

function scope() {
  return $("scope-all").checked || !state.selected ? "*" : state.selected;
}

async function poll() {
  let res;
  try { res = await request({ op: "list" }); } catch { return; }
  state.performers = res.performers;
  state.globalBypass = res.bypass;
  if (!state.selected || !res.performers.some((p) => p.id === state.selected)) {
    state.selected = res.performers.length ? res.performers[0].id : null;
  }
  renderPerformers();
  renderControls();
  if (state.selected !== state.streamsFor) connectStreams(state.selected);
}

// -- performers table -------------------------------------------------------------------------------------
const rows = new Map();
const COLS = ["id", "state", "fps", "lookahead_ms", "latency", "frames_in", "frames_out", "dropped", "malformed",
  "late", "bypass"];

function cellText(p, key) {
  if (key === "fps") return p.fps ? p.fps.toFixed(1) : "–";
  if (key === "lookahead_ms") return p.lookahead_ms.toFixed(0) + " ms";
  if (key === "latency") return p.latency_ms ? `${p.latency_ms.p50.toFixed(2)} / ${p.latency_ms.p99.toFixed(2)} ms` : "–";
  if (key === "bypass") return p.bypass ? "raw" : "stylised";
  return String(p[key]);
}

function renderPerformers() {
  const body = document.querySelector("#performers tbody");
  const seen = new Set();
  for (const p of state.performers) {
    seen.add(p.id);
    let tr = rows.get(p.id);
    if (!tr) {
      tr = document.createElement("tr");
      tr.dataset.id = p.id;
      for (const key of COLS) {
        const td = document.createElement("td");
        td.className = key;
        tr.appendChild(td);
      }
      tr.addEventListener("click", () => { state.selected = p.id; renderPerformers(); renderControls(true); connectStreams(p.id); });
      body.appendChild(tr);
      rows.set(p.id, tr);
    }
    COLS.forEach((key, i) => {
      const text = cellText(p, key);
      const td = tr.children[i];
      if (td.textContent !== text) td.textContent = text;
    });
    tr.children[1].className = "state " + (p.state === "streaming" ? "ok" : p.state === "stale" ? "bad" : "warn");
    tr.classList.toggle("selected", p.id === state.selected);
  }
  for (const [id, tr] of rows) if (!seen.has(id)) { tr.remove(); rows.delete(id); }
  $("no-performers").hidden = state.performers.length > 0;
}

// -- style controls ---------------------------------------------------------------------------------------
let builtFor = "";

function selectedPerformer() {
  return state.performers.find((p) => p.id === state.selected) || null;
}

function fillPresets() {
  const sel = $("preset");
  sel.replaceChildren();
  for (const name of (state.describe && state.describe.presets) || []) {
    const o = document.createElement("option");
    o.value = o.textContent = name;
    sel.appendChild(o);
  }
}

function fmt(v, spec) {
  if (typeof v === "number") return (spec.kind === "int" ? String(v) : v.toFixed(Math.abs(v) >= 100 ? 0 : 2)) + (spec.unit ? " " + spec.unit : "");
  return typeof v === "string" ? v : JSON.stringify(v);
}

function renderControls(force = false) {
  const p = selectedPerformer();
  const bypassed = $("scope-all").checked ? state.globalBypass : !!(p && p.bypass);
  const ab = $("bypass");
  ab.textContent = bypassed ? "raw (bypass)" : "stylised";
  ab.classList.toggle("bypassed", bypassed);
  $("selected-name").textContent = p ? "· " + p.id : "";
  if (!p || !state.describe) { $("filters").replaceChildren(); builtFor = ""; return; }
  $("chain-info").textContent = `${p.chain.join(" → ")} · look-ahead ${p.lookahead_ms.toFixed(0)} ms · ramp ${p.ramp_ms} ms`
    + (p.preset ? ` · preset ${p.preset}` : "");
  if (p.preset && document.activeElement !== $("preset")) $("preset").value = p.preset;
  const key = p.id + "|" + p.chain.join(",");
  if (force || key !== builtFor) { buildFilters(p); builtFor = key; }
  // reflect current values, except on controls the operator is moving right now
  const now = performance.now();
  for (const input of document.querySelectorAll("#filters [data-param]")) {
    const [f, k] = input.dataset.param.split(".");
    const v = p.params[f] && p.params[f][k];
    const touched = state.editing.get(input.dataset.param);
    if (v === undefined || (touched !== undefined && touched > now - 1000)) continue;
    setInput(input, v);
  }
  for (const [f, ms] of Object.entries(p.lookahead_by_filter_ms)) {
    const el = document.querySelector(`#filters fieldset[data-filter="${f}"] legend .muted`);
    if (el) el.textContent = `look-ahead ${ms.toFixed(0)} ms`;
  }
}

function setInput(input, v) {
  const spec = input._spec;
  if (input.type === "checkbox") input.checked = !!v;
  else if (input.tagName === "SELECT") input.value = v;
  else if (input.type === "range") input.value = v;
  else { input.textContent = fmt(v, spec); return; }
  const out = input.parentElement.querySelector("output");
  if (out) out.textContent = fmt(v, spec);
}

function buildFilters(p) {
  const box = $("filters");
  box.replaceChildren();
  for (const fname of p.chain) {
    const specs = state.describe.filters[fname] || [];
    const fs = document.createElement("fieldset");
    fs.dataset.filter = fname;
    const lg = document.createElement("legend");
    lg.textContent = fname;
    const la = document.createElement("span");
    la.className = "muted";
    lg.appendChild(la);
    fs.appendChild(lg);
    for (const spec of specs) {
      if (spec.offline_only) continue;
      fs.appendChild(paramRow(fname, spec));
    }
    box.appendChild(fs);
  }
}

function paramRow(fname, spec) {
  const row = document.createElement("div");
  row.className = "param";
  const id = `p-${fname}-${spec.name}`;
  const label = document.createElement("label");
  label.htmlFor = id;
  label.textContent = spec.name;
  label.title = (spec.doc || "") + (spec.live ? "" : " (structural: switch preset or edit the config to change it)");
  row.appendChild(label);
  let input;
  const numeric = spec.kind === "float" || spec.kind === "int";
  if (spec.live && numeric && spec.min !== undefined && spec.max !== undefined) {
    input = document.createElement("input");
    input.type = "range";
    input.min = spec.min; input.max = spec.max;
    input.step = spec.kind === "int" ? 1 : (spec.max - spec.min) / 500;
  } else if (spec.live && spec.kind === "bool") {
    input = document.createElement("input");
    input.type = "checkbox";
  } else if (spec.live && spec.kind === "choice") {
    input = document.createElement("select");
    for (const c of spec.choices) {
      const o = document.createElement("option");
      o.value = o.textContent = c;
      input.appendChild(o);
    }
  } else {
    input = document.createElement("span");
    input.className = "fixed";
    input.title = spec.live ? "edit in the config or over /ws/control" : "structural";
  }
  input.id = id;
  input.dataset.param = `${fname}.${spec.name}`;
  input._spec = spec;
  row.appendChild(input);
  const out = document.createElement("output");
  out.htmlFor = id;
  row.appendChild(out);
  if (input.tagName !== "SPAN") {
    input.addEventListener("input", () => {
      const v = input.type === "checkbox" ? input.checked
        : input.type === "range" ? (spec.kind === "int" ? parseInt(input.value, 10) : parseFloat(input.value))
        : input.value;
      out.textContent = fmt(v, spec);
      state.editing.set(input.dataset.param, performance.now());
      queueSet(fname, spec.name, v);
    });
  }
  return row;
}

function queueSet(fname, pname, value) {
  (state.outbox[fname] ||= {})[pname] = value;
  if (state.sendTimer) return;
  state.sendTimer = setTimeout(() => {
    state.sendTimer = 0;
    const params = state.outbox;
    state.outbox = {};
    command({ op: "set", performer: scope(), params }).catch(() => {});
  }, SEND_EVERY_MS);
}

function toggleBypass() {
  const p = selectedPerformer();
  const all = $("scope-all").checked;
  const on = !(all ? state.globalBypass : p && p.bypass);
  command({ op: "bypass", performer: all ? "*" : (p ? p.id : "*"), on }, on ? "bypass on: raw out" : "bypass off: stylised")
    .then(poll).catch(() => {});
}

$("bypass").addEventListener("click", toggleBypass);
document.addEventListener("keydown", (ev) => {
  if ((ev.key === "b" || ev.key === "B") && !["INPUT", "SELECT", "TEXTAREA"].includes(document.activeElement.tagName)) toggleBypass();
});
$("apply-preset").addEventListener("click", () => {
  const name = $("preset").value;
  command({ op: "preset", performer: scope(), name }, "preset " + name).then(() => { builtFor = ""; poll(); }).catch(() => {});
});
$("recalibrate").addEventListener("click", () => {
  command({ op: "recalibrate", performer: scope() }, "recalibrated").catch(() => {});
});
$("scope-all").addEventListener("change", () => renderControls());

// -- streams ----------------------------------------------------------------------------------------------
function connectStreams(pid) {
  for (const kind of ["raw", "styled"]) {
    const old = state.streams[kind];
    if (old) { old.onclose = null; old.close(); }
    state.streams[kind] = null;
  }
  state.streamsFor = pid;
  state.rings = { raw: makeRing(), styled: makeRing() };
  state.latest = { raw: null, styled: null };
  state.history = null;
  state.skeleton = null;
  state.dirty = true;
  if (!pid) return;
  for (const kind of ["raw", "styled"]) openStream(kind, pid);
}

function openStream(kind, pid) {
  const ws = new WebSocket(wsUrl("/ws/subscribe", { performers: pid, format: "binary", stream: kind }));
  ws.binaryType = "arraybuffer";
  state.streams[kind] = ws;
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") onText(kind, JSON.parse(ev.data));
    else onFrame(kind, ev.data);
  };
  ws.onclose = () => {
    if (state.streams[kind] === ws && state.streamsFor === pid) setTimeout(() => {
      if (state.streamsFor === pid && state.streams[kind] === ws) openStream(kind, pid);
    }, 1000);
  };
}

function onText(kind, msg) {
  if (msg.type === "hello") {
    state.stats.hellos++;
    if (kind === "styled" || !state.skeleton) setSkeleton(msg);
    if (msg.fps) state.fps = msg.fps;
    if (msg.lookahead_ms !== undefined && msg.fps) state.lookaheadFrames = Math.round(msg.lookahead_ms * msg.fps / 1000);
  } else if (msg.type === "error") {
    state.stats.errors++;
    setStatus(msg.reason, true);
  }
}

function setSkeleton(hello) {
  const sk = hello.skeleton;
  const n = sk.joints.length;
  const order = [...Array(n).keys()];
  const depth = (i) => { let d = 0; for (let j = sk.parents[i]; j >= 0 && d <= n; j = sk.parents[j]) d++; return d; };
  const depths = order.map(depth);
  order.sort((a, b) => depths[a] - depths[b]);   // parents before children, whatever the wire order
  const prevNames = state.skeleton ? state.skeleton.names.join(",") : "";
  state.skeleton = {
    names: sk.joints, parents: sk.parents, offsets: Float64Array.from(sk.offsets.flat()), positions: !!sk.positions,
    unity: sk.convention === "unity", order, n,
    world: { raw: new Float64Array(3 * n), styled: new Float64Array(3 * n) },
    wrot: new Float64Array(4 * n), scale: 0,
  };
  if (prevNames !== sk.joints.join(",")) fillJoints(sk.joints);
}

function fillJoints(names) {
  const sel = $("joint");
  const keep = sel.value;
  sel.replaceChildren();
  names.forEach((name, i) => {
    const o = document.createElement("option");
    o.value = String(i);
    o.textContent = name;
    sel.appendChild(o);
  });
  const preferred = names.indexOf("RightUpperArm") >= 0 ? names.indexOf("RightUpperArm") : names.indexOf("RightArm");
  sel.value = keep && +keep < names.length ? keep : String(Math.max(preferred, 0));
  state.joint = +sel.value;
}

// binary frame v1: "SF", version, kind, flags, 3 pad, seq u32 @8, t f64 @12, J u16 @20, C u16 @22, N u8 @24,
// id, zero padding to 4, then float32: root xyz, rotations xyzw per joint, [positions], [curves]
function onFrame(kind, buf) {
  const dv = new DataView(buf);
  if (buf.byteLength < 25 || dv.getUint8(0) !== 0x53 || dv.getUint8(1) !== 0x46) return;
  const flags = dv.getUint8(4);
  const seq = dv.getUint32(8, true);
  const j = dv.getUint16(20, true);
  const c = dv.getUint16(22, true);
  let at = 25 + dv.getUint8(24);
  at += (4 - (at % 4)) % 4;
  const width = 3 + 4 * j + (flags & 1 ? 3 * j : 0) + (flags & 2 ? c : 0);
  if (buf.byteLength - at !== 4 * width) return;
  const v = new Float32Array(buf, at, width);
  state.latest[kind] = { v, j, seq, positions: !!(flags & 1) };
  if (kind === "raw") keepRaw(v, seq);
  state.stats.messages[kind]++;
  state.stats.lastSeq[kind] = seq;
  const ring = state.rings[kind];
  ring.seq[ring.head] = seq;
  ring.val[ring.head] = channelValue(v, j);
  ring.head = (ring.head + 1) % RING;
  ring.n = Math.min(ring.n + 1, RING);
  ring.maxSeq = Math.max(ring.maxSeq, seq);
  state.dirty = true;
}

function keepRaw(v, seq) {
  let h = state.history;
  if (!h || h.width !== v.length) {            // (re)allocated only when the frame width changes
    h = state.history = { width: v.length, seq: new Int32Array(HISTORY).fill(-1),
      poses: Array.from({ length: HISTORY }, () => new Float32Array(v.length)) };
  }
  const k = seq % HISTORY;
  h.poses[k].set(v);
  h.seq[k] = seq;
}

function rawAt(seq) {
  // the raw pose of the same moment as a stylised one (raw arrives a look-ahead earlier)
  const h = state.history, f = state.latest.raw;
  if (!h || !f || seq < 0) return f;
  const k = seq % HISTORY;
  return h.seq[k] === seq ? { v: h.poses[k], j: f.j, seq, positions: f.positions } : f;
}

function channelValue(v, j) {
  const ch = state.channel;
  if (ch[0] === "p") return v["xyz".indexOf(ch[1])];
  const i = Math.min(state.joint, j - 1);
  let x = v[3 + 4 * i], y = v[4 + 4 * i], z = v[5 + 4 * i], w = v[6 + 4 * i];
  if (w < 0) { x = -x; y = -y; z = -z; w = -w; }
  const s = Math.hypot(x, y, z);
  const angle = 2 * Math.atan2(s, w);
  if (ch === "angle") return angle * 180 / Math.PI;
  const k = s > 1e-9 ? angle / s : 2;
  return (ch === "rx" ? x : ch === "ry" ? y : z) * k * 180 / Math.PI;
}

for (const id of ["joint", "channel"]) {
  $(id).addEventListener("change", () => {
    state.joint = +$("joint").value || 0;
    state.channel = $("channel").value;
    state.rings = { raw: makeRing(), styled: makeRing() };
    state.dirty = true;
  });
}
$("camera").addEventListener("change", () => { if (state.skeleton) state.skeleton.scale = 0; state.dirty = true; });

// -- drawing ------------------------------------------------------------------------------------------------
const plotRange = { lo: -1, hi: 1 };

function drawPlot() {
  const cv = $("plot"), g = cv.getContext("2d");
  const W = cv.width, H = cv.height;
  g.clearRect(0, 0, W, H);
  const raw = state.rings.raw, sty = state.rings.styled;
  const end = Math.max(raw.maxSeq, sty.maxSeq);
  if (end < 0) { label(g, "waiting for frames…", 10, 20); return; }
  const span = Math.max(10, Math.round(WINDOW_S * state.fps));
  const start = end - span;
  // y range: grow at once, shrink slowly (no jitter while the operator watches)
  let lo = Infinity, hi = -Infinity;
  for (const r of [raw, sty]) for (let k = 0; k < r.n; k++) {
    if (r.seq[k] >= start) { const y = r.val[k]; if (y < lo) lo = y; if (y > hi) hi = y; }
  }
  if (lo === Infinity) { lo = -1; hi = 1; }
  const pad = Math.max((hi - lo) * 0.1, 1e-3);
  plotRange.lo = Math.min(lo - pad, plotRange.lo * 0.98 + (lo - pad) * 0.02);
  plotRange.hi = Math.max(hi + pad, plotRange.hi * 0.98 + (hi + pad) * 0.02);
  const X = (s) => ((s - start) / span) * (W - 50) + 45;
  const Y = (y) => H - 18 - ((y - plotRange.lo) / (plotRange.hi - plotRange.lo)) * (H - 30);
  if (sty.maxSeq >= 0 && raw.maxSeq > sty.maxSeq) {     // the look-ahead: raw frames not yet stylised
    g.fillStyle = "#2b3340";
    g.fillRect(X(sty.maxSeq), 6, X(raw.maxSeq) - X(sty.maxSeq), H - 24);
  }
  g.strokeStyle = "#2a2f38"; g.lineWidth = 1;
  g.beginPath(); g.moveTo(45, Y(0)); g.lineTo(W - 5, Y(0)); g.stroke();
  line(g, raw, start, X, Y, "#6cb6ff");
  line(g, sty, start, X, Y, "#ffa94d");
  label(g, plotRange.hi.toFixed(1), 4, 16);
  label(g, plotRange.lo.toFixed(1), 4, H - 20);
  label(g, `${WINDOW_S} s`, W - 40, H - 4);
}

function line(g, r, start, X, Y, color) {
  // samples are in arrival order in the ring; walk it oldest to newest
  g.strokeStyle = color; g.lineWidth = 1.6;
  g.beginPath();
  let pen = false, prev = -1;
  for (let k = 0; k < r.n; k++) {
    const i = (r.head - r.n + k + RING) % RING;
    const s = r.seq[i];
    if (s < start) continue;
    const x = X(s), y = Y(r.val[i]);
    if (pen && s === prev + 1) g.lineTo(x, y); else g.moveTo(x, y);
    pen = true; prev = s;
  }
  g.stroke();
}

function label(g, text, x, y) {
  g.fillStyle = "#8b93a1"; g.font = "11px system-ui, sans-serif"; g.fillText(text, x, y);
}

function forwardKinematics(sk, f, out) {
  // world position of each joint: parent position + parent world rotation applied to the local offset
  const v = f.v, rot = sk.wrot, n = Math.min(sk.n, f.j);
  for (const i of sk.order) {
    if (i >= n) continue;
    const q = 3 + 4 * i;
    const lx = v[q], ly = v[q + 1], lz = v[q + 2], lw = v[q + 3];
    let ox, oy, oz;
    if (f.positions) { const pp = 3 + 4 * f.j + 3 * i; ox = v[pp]; oy = v[pp + 1]; oz = v[pp + 2]; }
    else { ox = sk.offsets[3 * i]; oy = sk.offsets[3 * i + 1]; oz = sk.offsets[3 * i + 2]; }
    const p = sk.parents[i];
    if (p < 0) {
      out[3 * i] = v[0] + ox; out[3 * i + 1] = v[1] + oy; out[3 * i + 2] = v[2] + oz;
      rot[4 * i] = lx; rot[4 * i + 1] = ly; rot[4 * i + 2] = lz; rot[4 * i + 3] = lw;
      continue;
    }
    const px = rot[4 * p], py = rot[4 * p + 1], pz = rot[4 * p + 2], pw = rot[4 * p + 3];
    // rotate the offset by the parent's world rotation: t = 2 q×v, v' = v + w t + q×t
    const tx = 2 * (py * oz - pz * oy), ty = 2 * (pz * ox - px * oz), tz = 2 * (px * oy - py * ox);
    out[3 * i] = out[3 * p] + ox + pw * tx + (py * tz - pz * ty);
    out[3 * i + 1] = out[3 * p + 1] + oy + pw * ty + (pz * tx - px * tz);
    out[3 * i + 2] = out[3 * p + 2] + oz + pw * tz + (px * ty - py * tx);
    // world rotation = parent world * local
    rot[4 * i] = pw * lx + px * lw + py * lz - pz * ly;
    rot[4 * i + 1] = pw * ly - px * lz + py * lw + pz * lx;
    rot[4 * i + 2] = pw * lz + px * ly - py * lx + pz * lw;
    rot[4 * i + 3] = pw * lw - px * lx - py * ly - pz * lz;
  }
}

function drawSkeleton() {
  const cv = $("skeleton"), g = cv.getContext("2d");
  const W = cv.width, H = cv.height;
  g.clearRect(0, 0, W, H);
  const sk = state.skeleton;
  if (!sk) { label(g, "waiting for a skeleton…", 10, 20); return; }
  const side = $("camera").value === "side";
  const mirror = sk.unity ? -1 : 1;          // facing the viewer: a Unity character's left (−X) is on our right
  const panels = [["raw", W * 0.25, "#6cb6ff"], ["styled", W * 0.75, "#ffa94d"]];
  const styled = state.latest.styled;
  for (const [kind, cx, color] of panels) {
    const f = kind === "raw" && styled ? rawAt(styled.seq) : state.latest[kind];
    if (!f) continue;
    const pts = sk.world[kind];
    forwardKinematics(sk, f, pts);
    if (!sk.scale) {                           // fit the figure's height once per skeleton and camera
      let lo = Infinity, hi = -Infinity;
      for (let i = 0; i < sk.n; i++) { lo = Math.min(lo, pts[3 * i + 1]); hi = Math.max(hi, pts[3 * i + 1]); }
      sk.scale = (H * 0.8) / Math.max(hi - lo, 1e-6);
      sk.floor = lo;
    }
    const rx = pts[0], rz = pts[2];            // follow the root: a walking performer stays in view
    const sx = (i) => cx + sk.scale * (side ? pts[3 * i + 2] - rz : mirror * (pts[3 * i] - rx));
    const sy = (i) => H - 16 - sk.scale * (pts[3 * i + 1] - sk.floor);
    g.strokeStyle = color; g.lineWidth = 2;
    g.beginPath();
    for (let i = 0; i < sk.n; i++) {
      const p = sk.parents[i];
      if (p < 0) continue;
      g.moveTo(sx(p), sy(p)); g.lineTo(sx(i), sy(i));
    }
    g.stroke();
    label(g, kind === "raw" ? "raw" : "stylised", cx - 20, 14);
  }
}

function frame() {
  if (state.dirty) {
    state.dirty = false;
    drawPlot();
    drawSkeleton();
    state.stats.draws++;
  }
  requestAnimationFrame(frame);
}

// -- status -------------------------------------------------------------------------------------------------
function setConn(text, cls) {
  const el = $("conn");
  el.textContent = text;
  el.className = "pill " + cls;
}

function setStatus(text, bad = false) {
  const el = $("status");
  el.textContent = text;
  el.className = bad ? "error" : "muted";
}

requestAnimationFrame(frame);
start();
