"""The programs: the ``vmci`` command and the asyncio services over Eclipse Zenoh (bridge, replayer,
segmenter, evaluator, recorder, router, demo, soak).

No maths here: every computation is a call into :mod:`vmci_stream`, which never imports this package.
"""
