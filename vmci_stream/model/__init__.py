"""The segmentation model: evidence, the online vMCI segmenter, the locMin baseline, the published reference mode.

Works on segmentation-rate samples; knows nothing of source frames, files or the wire.
"""
