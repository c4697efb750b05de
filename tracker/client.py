"""Kept for `from tracker.client import PoseClient` (the README example); the client is tracker/wire/client.py."""
from tracker.wire.client import PoseClient

__all__ = ["PoseClient"]
