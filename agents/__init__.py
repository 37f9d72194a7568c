"""Robot agents: the per-robot node (the same object in the in-process simulator and in the
Zenoh agent process) that runs the two-step exchange and the NMPC of ``planner``."""
