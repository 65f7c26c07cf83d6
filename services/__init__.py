"""Thin asyncio programs over Eclipse Zenoh: bridge, replayer, segmenter, evaluator, recorder.

No maths here: every computation is a call into :mod:`vmci_stream`.
"""
