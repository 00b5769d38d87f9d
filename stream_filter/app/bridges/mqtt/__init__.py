"""The MQTT bridge (docs/MQTT.md): :mod:`.bridge` wires it; :mod:`.nodes` is the membership connection's
side, :mod:`.inputs` what comes in for performers, :mod:`.subscriptions` the raw-topic subscriptions."""

from .bridge import MqttBridge, default_node_id

__all__ = ["MqttBridge", "default_node_id"]
