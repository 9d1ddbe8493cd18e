"""nodes stage."""
