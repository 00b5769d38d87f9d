// The skeleton view: raw and stylised side by side, of the same moment (raw arrives a look-ahead earlier,
// so recent raw poses are kept by sequence number), posed by forward kinematics from the stream's hello
// (joints, parents, offsets) and the latest frame, front or side camera.
import { $, invalidate, label } from "./shared.js";

const HISTORY = 512;            // raw poses kept so the view shows raw and stylised of the same moment

let skeleton = null;            // {names, parents, offsets, positions, unity, order, n, world, wrot, scale, floor}
let latest = { raw: null, styled: null };
let history = null;             // {width, seq: Int32Array, poses: Float32Array[]}: recent raw poses by seq

export function init() {
  $("camera").addEventListener("change", () => { if (skeleton) skeleton.scale = 0; invalidate(); });
}

export function reset() {
  latest = { raw: null, styled: null };
  history = null;
  skeleton = null;
}

export const hasSkeleton = () => skeleton !== null;

// the skeleton of a stream's hello; true when its joints differ from the previous one's (or there was none)
export function setSkeleton(hello) {
  const sk = hello.skeleton;
  const n = sk.joints.length;
  const order = [...Array(n).keys()];
  const depth = (i) => { let d = 0; for (let j = sk.parents[i]; j >= 0 && d <= n; j = sk.parents[j]) d++; return d; };
  const depths = order.map(depth);
  order.sort((a, b) => depths[a] - depths[b]);   // parents before children, whatever the wire order
  const prevNames = skeleton ? skeleton.names.join(",") : "";
  skeleton = {
    names: sk.joints, parents: sk.parents, offsets: Float64Array.from(sk.offsets.flat()), positions: !!sk.positions,
    unity: sk.convention === "unity", order, n,
    world: { raw: new Float64Array(3 * n), styled: new Float64Array(3 * n) },
    wrot: new Float64Array(4 * n), scale: 0,
  };
  return prevNames !== sk.joints.join(",");
}

// one decoded frame {v, j, seq, positions} of a stream ("raw" or "styled")
export function push(kind, f) {
  latest[kind] = f;
  if (kind === "raw") keepRaw(f.v, f.seq);
}

function keepRaw(v, seq) {
  let h = history;
  if (!h || h.width !== v.length) {            // (re)allocated only when the frame width changes
    h = history = { width: v.length, seq: new Int32Array(HISTORY).fill(-1),
      poses: Array.from({ length: HISTORY }, () => new Float32Array(v.length)) };
  }
  const k = seq % HISTORY;
  h.poses[k].set(v);
  h.seq[k] = seq;
}

function rawAt(seq) {
  // the raw pose of the same moment as a stylised one (raw arrives a look-ahead earlier)
  const h = history, f = latest.raw;
  if (!h || !f || seq < 0) return f;
  const k = seq % HISTORY;
  return h.seq[k] === seq ? { v: h.poses[k], j: f.j, seq, positions: f.positions } : f;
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

export function draw() {
  const cv = $("skeleton"), g = cv.getContext("2d");
  const W = cv.width, H = cv.height;
  g.clearRect(0, 0, W, H);
  const sk = skeleton;
  if (!sk) { label(g, "waiting for a skeleton…", 10, 20); return; }
  const side = $("camera").value === "side";
  const mirror = sk.unity ? -1 : 1;          // facing the viewer: a Unity character's left (−X) is on our right
  const panels = [["raw", W * 0.25, "#6cb6ff"], ["styled", W * 0.75, "#ffa94d"]];
  const styled = latest.styled;
  for (const [kind, cx, color] of panels) {
    const f = kind === "raw" && styled ? rawAt(styled.seq) : latest[kind];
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
