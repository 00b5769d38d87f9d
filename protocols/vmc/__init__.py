"""VMC (Virtual Motion Capture) over OSC/UDP: the OSC codec, VMC frames, and the asyncio adapter."""
