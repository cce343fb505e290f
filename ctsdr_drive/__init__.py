"""ctsdr_drive."""
