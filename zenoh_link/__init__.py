"""The inter-vehicle link over Zenoh: the peer packet's wire codec and the publish/subscribe link with
liveliness that the SITL flight stacks (lockstep, lossless) and the offboard controllers (real time) use.
"""
