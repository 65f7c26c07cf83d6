"""Labelled synthetic demonstrations (minimum-jerk reaches, pauses, noise, occlusions), and the recipe of
the embedded default recording."""
