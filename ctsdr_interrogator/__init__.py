"""ctsdr_interrogator."""
