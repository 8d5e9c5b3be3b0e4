"""ycable.outputs."""
