"""``ycable offboard``: the cooperative position loop on a companion computer, one part per job: the
autopilot link, the controller, its ground-station hooks, the recorder and the runner.
"""
