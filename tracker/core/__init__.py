"""Foundations every layer uses: poses and geometry, result and observation types, the config loader."""
