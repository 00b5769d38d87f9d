"""Offline work on recorded takes: BVH files, the same pipeline as live over a whole clip (``apply``), the
CMU-to-humanoid retargeting used by replay, and the motion-quality measures. Sans-I/O but for reading and
writing files."""
