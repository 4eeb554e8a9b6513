"""Closed-loop evaluation: planners by name, runs over many scenarios (in local worker processes, or on a Ray cluster),
readable reports, and the hard split."""
