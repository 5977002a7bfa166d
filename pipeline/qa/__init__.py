"""pipeline.qa: looking at results: contact sheets, the Open3D viewer, palettes."""
