"""Closed-loop simulation: ego controller, reactive agents, the stateless step."""
