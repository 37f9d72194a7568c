"""Robot drivers: what turns an agent's ``CmdVel`` into what a robot understands (``stlfleet
driver``), the ROS 2 message encoding they use, and the per-robot deployment file."""
