"""The signal path from source frames to the model: gap bridging, anti-aliasing, decimation, causal
normalisation, and :class:`~vmci_stream.stream.pipeline.StreamSegmenter` around the engine."""
