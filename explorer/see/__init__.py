"""see stage."""
