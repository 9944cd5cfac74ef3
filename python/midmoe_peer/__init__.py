"""midmoe_peer: a Python peer evaluator of the Rust runtime in the simulated world.

It runs a trained checkpoint with the PyTorch reference model (`midmoe_ref`) against the
same lockstep world (`midmoe world`), through the same interfaces (two Dynamixel Protocol
2.0 buses on ptys, the camera socket), on the same seeds and the same DDIM noise, with the
runtime's threads, latencies, chunk alignment, blend and step bound restated in Python, so
that its success rate and its first action chunk can be checked against `midmoe eval
--world`'s (docs/peer.md).
"""
