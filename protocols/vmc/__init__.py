"""VMC (Virtual Motion Capture) over OSC: the pure codec of VMC frames (decoding with a layout cache, frame
assembly, template encoding). The OSC codec and the UDP adapter it rides on are in ``protocols.osc``."""
