"""The robot simulator: emulates the fleet's hardware (eq. 37) and the tracked human."""
