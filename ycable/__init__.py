"""The applications: the ``ycable`` CLI, the harnesses that run the law (in process, as SITL processes,
offboard), the launcher, the run outputs and the tools. Nothing below imports from here.
"""
