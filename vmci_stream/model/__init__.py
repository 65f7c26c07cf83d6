"""The segmentation model: evidence, the online vMCI segmenter, the locMin baseline, the published reference mode
(the offline batch baselines are :mod:`vmci_stream.batch_baselines`).

Works on segmentation-rate samples; knows nothing of source frames, files or the wire.
"""
