"""The I/O edge: the service that wires sources, the hub and sinks under one asyncio TaskGroup, the bridges
between protocol adapters and the hub, the command line, access checks, ``/metrics``, the operator page
and BVH replay. Nothing in the core imports from here."""
