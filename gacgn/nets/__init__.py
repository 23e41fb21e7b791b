"""The networks: PointNet++ parts, the GACGN grasp network, the occupancy network, and the bundled weights (weights.py). Imports only gacgn.core."""
