"""scant core."""
