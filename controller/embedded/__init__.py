"""The embedded reference controller in C (kiln-ctrl): its sources, shipped as package data.

Not Python code: :mod:`hil.rig.embedded` builds them (with the frame code cantools
generates from the DBC) and writes the parameter file the program reads.
"""
