"""Naming building blocks as they end: features of a segment, distances, a gallery of labelled examples, 1-NN.

Few-shot, as in Gutzeit et al. (2021): the segments vMCI cuts out have a simple
structure, so a nearest-neighbour classifier over a handful of labelled
examples per class names them. Nothing here imports scipy or matplotlib: it runs
in ``vmci serve``. Building a gallery from demonstration files
(:mod:`vmci_stream.labelling.examples`) is the one part that reads files.
"""
