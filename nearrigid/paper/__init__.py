"""The paper's steps (Lee, Wang & Chen 2006, Sec. 2-4): gradients, dual graph, features, clustering, boundaries, segment."""
