"""Single-image intrinsic decomposition (SIRFS-style): shape, reflectance and SRBF illumination.

`model` renders (height field → normals → SG shading), `priors` holds the energies the
decomposition minimises (reusable by the multi-view optimiser), `optimise` runs it, `metrics`
scores it (Grosse's LMSE), `baselines` are the Retinex and constant-reflectance references,
`io` reads images and masks and writes the outputs. Heavy imports stay in the submodules.
"""
