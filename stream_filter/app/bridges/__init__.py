"""Bridges: the service wiring between the protocol adapters in ``protocols/`` and the hub."""
