"""The pure method of stlfleet: STL tasks, CBFs, NMPC, priorities, tunnels, human commands.

Nothing in this package talks to a network, draws, or reads a clock: time, states and messages
come in as arguments, so the same code runs in the in-process simulator, in tests, in the agent
processes and in a centralized baseline.
"""
