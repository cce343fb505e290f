"""ctsdr_shape."""
