"""The Zenoh programs: each a thin asyncio program with ``add_arguments`` and ``main``."""
