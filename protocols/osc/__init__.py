"""OSC 1.0: a complete pure codec (``codec``) and a thin asyncio UDP listener and sender (``udp``), used by
VMC, OSC control and replay."""
