"""ycable.launcher."""
