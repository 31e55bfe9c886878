"""The plant side of the rig: the two-kiln model and the emulator daemon."""
