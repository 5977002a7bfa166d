"""pipeline.io: reading and writing files: animations, meshes, results (atomic)."""
