"""Zenoh plumbing the programs share: session configuration, start-up errors, queues, encodings."""
