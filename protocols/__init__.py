"""Wire formats at the edge: one subpackage per protocol, each a pure codec and a thin asyncio adapter."""
