"""Features: the planner's typed input built from logs (training) or simulator state (closed loop)."""
