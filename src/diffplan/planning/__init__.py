"""Planners: the planner interface, rule-based baselines and the learned planner."""
