"""ycable.offboard.controller."""
