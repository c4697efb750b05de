"""The render-and-compare stage: Embree rendering, crops, the ONNX refiner, the polish, the score."""
