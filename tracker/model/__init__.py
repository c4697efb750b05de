"""Object models: the metric mesh and its texture, mesh I/O, shape sources, online fusion."""
