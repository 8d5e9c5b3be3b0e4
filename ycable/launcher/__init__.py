"""The launchers: start the SITL processes (``ycable sitl``, ``--offboard``), watch them, stop them all,
and collect their records into one run.
"""
