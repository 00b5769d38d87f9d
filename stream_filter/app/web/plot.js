// The plot of raw against stylised: one channel of one joint (rotation-vector component or angle in
// degrees, or the root position) per stream in a fixed-size ring, lined up by the source's sequence
// number, the shaded band being the look-ahead (raw frames not yet stylised); and its joint and channel
// pickers.
import { $, invalidate, label } from "./shared.js";

const RING = 2048;              // plot samples kept per stream (17 s at 120 fps)
const WINDOW_S = 5;             // seconds shown on the plot

let rings = { raw: makeRing(), styled: makeRing() };
let fps = 60, joint = 0, channel = "rx";
const range = { lo: -1, hi: 1 };

function makeRing() {
  return { seq: new Int32Array(RING).fill(-1), val: new Float32Array(RING), head: 0, n: 0, maxSeq: -1 };
}

export function init() {
  for (const id of ["joint", "channel"]) {
    $(id).addEventListener("change", () => {
      joint = +$("joint").value || 0;
      channel = $("channel").value;
      reset();
      invalidate();
    });
  }
}

export function reset() { rings = { raw: makeRing(), styled: makeRing() }; }

export function setFps(f) { fps = f; }

// the joint picker for a new skeleton (keeps the pick if it still exists, else an upper arm)
export function setJoints(names) {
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
  joint = +sel.value;
}

// one decoded frame {v, j, seq} of a stream ("raw" or "styled")
export function push(kind, f) {
  const ring = rings[kind];
  ring.seq[ring.head] = f.seq;
  ring.val[ring.head] = channelValue(f.v, f.j);
  ring.head = (ring.head + 1) % RING;
  ring.n = Math.min(ring.n + 1, RING);
  ring.maxSeq = Math.max(ring.maxSeq, f.seq);
}

function channelValue(v, j) {
  const ch = channel;
  if (ch[0] === "p") return v["xyz".indexOf(ch[1])];
  const i = Math.min(joint, j - 1);
  let x = v[3 + 4 * i], y = v[4 + 4 * i], z = v[5 + 4 * i], w = v[6 + 4 * i];
  if (w < 0) { x = -x; y = -y; z = -z; w = -w; }
  const s = Math.hypot(x, y, z);
  const angle = 2 * Math.atan2(s, w);
  if (ch === "angle") return angle * 180 / Math.PI;
  const k = s > 1e-9 ? angle / s : 2;
  return (ch === "rx" ? x : ch === "ry" ? y : z) * k * 180 / Math.PI;
}

export function draw() {
  const cv = $("plot"), g = cv.getContext("2d");
  const W = cv.width, H = cv.height;
  g.clearRect(0, 0, W, H);
  const raw = rings.raw, sty = rings.styled;
  const end = Math.max(raw.maxSeq, sty.maxSeq);
  if (end < 0) { label(g, "waiting for frames…", 10, 20); return; }
  const span = Math.max(10, Math.round(WINDOW_S * fps));
  const start = end - span;
  // y range: grow at once, shrink slowly (no jitter while the operator watches)
  let lo = Infinity, hi = -Infinity;
  for (const r of [raw, sty]) for (let k = 0; k < r.n; k++) {
    if (r.seq[k] >= start) { const y = r.val[k]; if (y < lo) lo = y; if (y > hi) hi = y; }
  }
  if (lo === Infinity) { lo = -1; hi = 1; }
  const pad = Math.max((hi - lo) * 0.1, 1e-3);
  range.lo = Math.min(lo - pad, range.lo * 0.98 + (lo - pad) * 0.02);
  range.hi = Math.max(hi + pad, range.hi * 0.98 + (hi + pad) * 0.02);
  const X = (s) => ((s - start) / span) * (W - 50) + 45;
  const Y = (y) => H - 18 - ((y - range.lo) / (range.hi - range.lo)) * (H - 30);
  if (sty.maxSeq >= 0 && raw.maxSeq > sty.maxSeq) {     // the look-ahead: raw frames not yet stylised
    g.fillStyle = "#2b3340";
    g.fillRect(X(sty.maxSeq), 6, X(raw.maxSeq) - X(sty.maxSeq), H - 24);
  }
  g.strokeStyle = "#2a2f38"; g.lineWidth = 1;
  g.beginPath(); g.moveTo(45, Y(0)); g.lineTo(W - 5, Y(0)); g.stroke();
  line(g, raw, start, X, Y, "#6cb6ff");
  line(g, sty, start, X, Y, "#ffa94d");
  label(g, range.hi.toFixed(1), 4, 16);
  label(g, range.lo.toFixed(1), 4, H - 20);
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
