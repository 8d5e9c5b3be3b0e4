"""``ycable campaign``: Monte Carlo robustness campaigns over seeded disturbances, on Dask or in one process."""
