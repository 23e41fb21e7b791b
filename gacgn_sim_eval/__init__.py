"""PyBullet pick-and-place benchmark (package gacgn_sim_eval): a Panda arm with generated hands, driven through the gRPC client."""
