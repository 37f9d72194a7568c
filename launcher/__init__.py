"""``stlfleet run``: start a whole fleet as separate processes on Zenoh and record the run."""
