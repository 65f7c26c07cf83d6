"""Benchmarks, the soak and the drill: they start the programs and measure them."""
