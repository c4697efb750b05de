"""any6d tracker: registration, rendering, refinement, tracking and outputs."""
__version__ = "0.1.0"
