// The performers table and the selection: the latest {"op": "list"} answer (performers, counters,
// global bypass), one row per performer updated in place, and which performer is selected (the first
// one until the operator clicks a row).
import { $ } from "./shared.js";

const COLS = ["id", "state", "fps", "lookahead_ms", "latency", "frames_in", "frames_out", "dropped", "malformed",
  "late", "bypass"];
const rows = new Map();
let performers = [], selected = null, bypassAll = false;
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
      tr.addEventListener("click", () => { selected = p.id; render(); onSelect(p.id); });
      body.appendChild(tr);
      rows.set(p.id, tr);
    }
    COLS.forEach((key, i) => {
      const text = cellText(p, key);
      const td = tr.children[i];
      if (td.textContent !== text) td.textContent = text;
    });
    tr.children[1].className = "state " + (p.state === "streaming" ? "ok" : p.state === "stale" ? "bad" : "warn");
    tr.classList.toggle("selected", p.id === selected);
  }
  for (const [id, tr] of rows) if (!seen.has(id)) { tr.remove(); rows.delete(id); }
  $("no-performers").hidden = performers.length > 0;
}
