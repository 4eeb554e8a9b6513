"""Pictures: BEV renders of scenarios and rollout animations."""
