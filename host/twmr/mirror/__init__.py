"""The firmware mirrored in Python: the bit-exact twin (scalar, batch), the firmware model (the oracle), constants."""
