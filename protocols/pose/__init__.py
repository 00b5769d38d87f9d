"""The pose schema v1 (hello, frames; JSON and binary): a pure codec, carried by WebSocket and MQTT."""
