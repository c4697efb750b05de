"""Tracking: the per-frame state machine and the recovery worker."""
