"""Measurements: per-sample time and state memory of the segmenter, the frame encodings, the synthetic
multi-rig load of the stream benchmark, and the soak run's stream and verdict (the Zenoh sides are in the services)."""
