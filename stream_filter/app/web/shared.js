// What every module of the page shares: the element lookup, the status line, the canvas label, the
// "something new arrived, draw again" flag, and the counters the browser tests read (window.sfStats).

export const $ = (id) => document.getElementById(id);

// counts only, no data: the one global the page has, read by tests/test_page.py
export const stats = { messages: { raw: 0, styled: 0 }, draws: 0, ticks: 0, hellos: 0, errors: 0, lastSeq: { raw: -1, styled: -1 } };
window.sfStats = stats;

let dirty = false;
export function invalidate() { dirty = true; }
export function takeDirty() { const was = dirty; dirty = false; return was; }

export function setStatus(text, bad = false) {
  const el = $("status");
  el.textContent = text;
  el.className = bad ? "error" : "muted";
}

export function label(g, text, x, y) {
  g.fillStyle = "#8b93a1"; g.font = "11px system-ui, sans-serif"; g.fillText(text, x, y);
}
