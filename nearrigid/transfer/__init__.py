"""Deformation transfer between characters (Sumner-Popovic, the paper's Sec. 5)."""
