"""btftorch: training-free synthesis of Bidirectional Texture Functions from sparse samples.

Stages are plain functions on tensors, one module each: conventions and metrics at the
bottom, then io and geometry, the renderer, the stages, the pipeline, the CLI on top.
"""

__version__ = "0.1.0"
