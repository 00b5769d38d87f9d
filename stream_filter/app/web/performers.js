// The performers table and the selection: the latest {"op": "list"} answer (performers, counters,
// global bypass), one row per performer updated in place, and which performer is selected (the first
// one until the operator clicks a row).
import { $ } from "./shared.js";
import { command, poll } from "./connection.js";

const COLS = ["id", "state", "fps", "lookahead_ms", "latency", "frames_in", "frames_out", "dropped", "malformed",
  "late", "bypass"];
const rows = new Map();
let performers = [], selected = null, bypassAll = false, recording = null, showNote = "";
let onSelect = () => {};

export const selectedId = () => selected;
export const globalBypass = () => bypassAll;
export const selectedPerformer = () => performers.find((p) => p.id === selected) || null;

// onSelect(id): the operator clicked a row
export function init(handlers) { onSelect = handlers.onSelect; }

// a poll's answer: keep it, keep the selection valid, redraw the table
export function update(list) {
  performers = list.performers;
  bypassAll = list.bypass;
  recording = list.recording || null;
  if (!selected || !performers.some((p) => p.id === selected)) {
    selected = performers.length ? performers[0].id : null;
  }
  render();
}

function cellText(p, key) {
  if (key === "fps") return p.fps ? p.fps.toFixed(1) : "–";
  if (key === "lookahead_ms") return p.lookahead_ms.toFixed(0) + " ms";
  if (key === "latency") return p.latency_ms ? `${p.latency_ms.p50.toFixed(2)} / ${p.latency_ms.p99.toFixed(2)} ms` : "–";
  if (key === "bypass") return p.bypass ? "raw" : "stylised";
  return String(p[key]);
}

function render() {
  const body = document.querySelector("#performers tbody");
  const seen = new Set();
  for (const p of performers) {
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
      const rec = document.createElement("button");
      rec.className = "rec";
      rec.dataset.id = p.id;
      rec.addEventListener("click", (ev) => { ev.stopPropagation(); toggleRecord(p.id); });
      const td = document.createElement("td");
      td.className = "take";
      td.appendChild(rec);
      tr.appendChild(td);
      tr.addEventListener("click", () => { selected = p.id; render(); onSelect(p.id); });
      body.appendChild(tr);
      rows.set(p.id, tr);
    }
    COLS.forEach((key, i) => {
      const text = cellText(p, key);
      const td = tr.children[i];
      if (td.textContent !== text) td.textContent = text;
    });
    const take = recording && recording.takes ? recording.takes[p.id] : null;
    const btn = tr.querySelector("button.rec");
    const label = take ? `■ stop ${clock(take.seconds)}` : "● rec";
    if (btn.textContent !== label) btn.textContent = label;
    btn.classList.toggle("on", !!take);
    btn.title = take ? `recording into ${take.folder}` : "record a take of this performer (raw and stylised BVH)";
    tr.children[1].className = "state " + (p.state === "streaming" ? "ok" : p.state === "stale" ? "bad" : "warn");
    tr.classList.toggle("selected", p.id === selected);
  }
  for (const [id, tr] of rows) if (!seen.has(id)) { tr.remove(); rows.delete(id); }
  $("no-performers").hidden = performers.length > 0;
  const notes = showNote ? [showNote] : [];
  for (const [id, t] of Object.entries((recording && recording.last) || {})) {
    notes.push(`take of ${id}: ${t.complete ? "complete" : "INCOMPLETE"}, ${t.raw} frames${t.reason && t.reason !== "stopped" ? " — " + t.reason : ""} (${t.folder})`);
  }
  const text = notes.join("; ");
  if ($("take-status").textContent !== text) $("take-status").textContent = text;
  $("take-status").classList.toggle("error", notes.some((n) => n.includes("INCOMPLETE")));
}

function clock(s) {
  const m = Math.floor(s / 60), r = Math.floor(s % 60);
  return `${m}:${String(r).padStart(2, "0")}`;
}

function toggleRecord(id) {
  const on = !(recording && recording.takes && recording.takes[id]);
  command({ op: "record", performer: id, on }, on ? `recording ${id}` : `take of ${id} stopped`)
    .then(() => poll()).catch(() => {});
}

export function saveShow() {
  command({ op: "save" }, "").then((r) => {
    showNote = `show saved: ${r.saved} (stream-filter run --config it)`;
    render();
  }).catch(() => {});
}
