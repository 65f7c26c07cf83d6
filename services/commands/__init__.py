"""The ``vmci`` sub-commands that are not Zenoh services: simulate, evaluate, bench, import."""
