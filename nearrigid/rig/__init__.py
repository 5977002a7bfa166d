"""Rigs from parts: skeleton (joints, hierarchy) and skinning (rigid, smooth)."""
