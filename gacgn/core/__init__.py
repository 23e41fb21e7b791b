"""The core: errors, atomic files, rigid transforms, point clouds, grippers. Imports nothing else of gacgn."""
