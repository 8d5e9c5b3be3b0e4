"""ycable.harness."""
