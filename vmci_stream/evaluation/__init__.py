"""Scoring with the paper's protocol: labelled demonstrations segmented from their files, segment events
scored as they arrive (live), event-sequence checks, and the figures."""
