"""The fixed-point controller: Q formats and ranges, float32 conversion, and the C generated from them."""
