"""Training the ONNX refiner (needs the `train` extra: torch, onnx). Imports the runtime, never the reverse."""
