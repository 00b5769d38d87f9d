"""MQTT 5 (aiomqtt 2.x): the topic layout and payloads (pure), and a reconnecting asyncio link."""
