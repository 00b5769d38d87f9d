// The MQTT link in the header: /healthz says its state, its broker and its last error whatever else
// streams (a show on several nodes lives on its broker), so the pill is polled from there every 2 s and
// shown only when the service has MQTT at all. The pill's title holds the broker and the last error.
import { $ } from "./shared.js";

const CLASS = { online: "ok", partial: "warn", offline: "bad" };

async function poll() {
  let body;
  try {
    const res = await fetch("/healthz", { cache: "no-store" });
    body = await res.json();
  } catch { return; }
  const el = $("mqtt");
  const link = body && body.mqtt;
  el.hidden = !link;
  if (!link) return;
  const text = `MQTT ${link.state}`;
  const title = `broker ${link.broker}` + (link.last_error ? ` — last error: ${link.last_error}` : "");
  if (el.textContent !== text) el.textContent = text;
  if (el.title !== title) el.title = title;
  el.className = "pill " + (CLASS[link.state] || "warn");
}

export function init() {
  poll();
  setInterval(poll, 2000);
}
