"""The paper's method, alone: streams, the transformer, the GATS layer, composition and streaming
sessions, the dense reference, cached decoding of one stream, MaskGIT and the checkpoint format.

Imports nothing of ``gats_mm`` outside this package (``tests/test_layers.py``); every other part
of the package builds on it. ``example`` is a runnable tour of it on toy components.
"""
