"""Meshes from the neural field (marching cubes, culling)."""
