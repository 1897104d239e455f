"""The station simulator: a ray-cast three-camera station with a kinematic hand, writing SESSIONs
in the real format plus ground truth (see :mod:`recorder.sim.station`)."""
