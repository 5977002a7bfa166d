"""Test fixtures: synthetic articulated animations with known parts, label comparison."""
