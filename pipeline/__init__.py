"""pipeline: everything around the algorithm - files, simplification, propagation, CLI, batch, views."""
