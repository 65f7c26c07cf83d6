"""The QTM real-time (RT) protocol, little-endian, as pure synchronous code.

Layers, lowest first (as in Qualisys' own ``qtm-rt``): ``framing`` cuts a byte
stream into packets, ``packets`` builds and parses each packet type's payload,
``parameters`` builds and parses the XML settings QTM sends. Nothing here does
I/O: the emulator and the bridge (``services/``) own the sockets.
"""
