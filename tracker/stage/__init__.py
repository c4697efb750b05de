"""The render-and-compare stage: Embree rendering, crops, the ONNX refiner, the polish, the score, and the
one `Stage` (stage.py) that runs refine -> polish -> score for registration, estimate, tracking and recovery."""
