"""Harnesses around the same law and plant: in process (``sim``) and the SITL processes
(``flightstack_process`` and its ``flightstack_main``, ``plant_main``).
"""
