"""Capture folders, reconstruction, meshes, UV atlases, cameras, rays and G-buffers.

Submodules are imported on use (`relight.geometry.rays` loads embree, `relight.geometry.sfm`
loads pycolmap), so importing the package costs nothing.
"""
