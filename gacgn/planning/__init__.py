"""Planning: the planner pipeline, the collision checkers (observed points, learned occupancy), the backends and their registry. Imports gacgn.core and gacgn.nets."""
