"""WebSocket: the thin asyncio adapter serving WebSocket routes and plain HTTP on one port. The schema it
carries is ``protocols.pose``."""
