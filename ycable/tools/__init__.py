"""Tools for people: the live/replay inspector, the linear analysis of Remark 3, argument types."""
