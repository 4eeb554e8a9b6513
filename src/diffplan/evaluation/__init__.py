"""Closed-loop evaluation: planners by name, runs over many scenarios (optionally on Ray),
readable reports, and the hard split."""
