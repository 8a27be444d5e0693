"""ellipsafe's planner: the method of Tsai (2014) as pure numerics (no viser, no app)."""
