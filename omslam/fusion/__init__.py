"""TSDF fusion of RGB-D frames along a trajectory, pictures of the mesh, and geometric accuracy."""
