"""ycable.tools."""
