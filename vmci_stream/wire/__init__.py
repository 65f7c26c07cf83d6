"""What travels between the programs: the Zenoh key layout, the default endpoint, the ``VMF1`` frame codec,
the JSON message models, rejection kinds and the JSON Schema files generated from the models.

Free of numpy and of the model, so that a sender or a reader of the wire imports little.
"""
