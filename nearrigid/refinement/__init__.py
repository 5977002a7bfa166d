"""Beyond the paper: parts that move rigidly (rigid energy, alpha-expansion, split/merge, part counts)."""
