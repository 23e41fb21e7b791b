"""Training data: the object library and user meshes, grasp labels, simulated scenes, the dataset writer and reader, synthetic test scenes. Imports only gacgn.core."""
