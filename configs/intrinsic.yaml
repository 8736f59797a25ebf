# relight intrinsic: single-image decomposition (relight/intrinsic/optimise.py, IntrinsicConfig).
# Use: relight intrinsic IMAGE --mask MASK --out DIR --config configs/intrinsic.yaml [--set key=value ...]
# Values below are the defaults (tuned on both training sets, see experiments/results/intrinsic.md).

# Working resolution: the mask's bounding box is downscaled so its longer side is at most this
# many pixels (never upscaled); outputs are always at the input size. 96 scored best on both
# training sets (64 and 128 worse, relight/intrinsic/optimise.py notes), at about twice 64's time.
max_size: 96
# Working pixels of margin kept around the mask's bounding box (room for the contour).
margin: 2
# Height pyramid levels (level 0 = working resolution, each next one half the size).
levels: 4
# L-BFGS iterations per coarse-to-fine stage (stage 0: light alone; stage s: + s coarsest levels).
iterations: 50
# L-BFGS history size.
history: 20
# Cauchy scale of neighbour log-reflectance differences (reflectance smoothness prior).
smoothness_sigma: 0.1
# Weight of a chromaticity change against a brightness change in the reflectance priors.
chroma_weight: 4.0
# Kernel width (log-reflectance units) of the parsimony (quadratic entropy) prior.
parsimony_sigma: 0.1
# Object pixels sampled (seeded) for the parsimony prior's pairwise sum.
parsimony_samples: 512
# Typical reflectance of the absolute-reflectance prior (fixes the light's scale).
typical_reflectance: 0.5
# Cauchy scale of neighbour mean-curvature differences (shape smoothness), 1/working pixels.
curvature_sigma: 0.01
# Image values are floored at this fraction of the object's brightest gray value before logs.
image_floor: 1.0e-4
# Initial height: this times the balloon inflated from the mask (0: a flat start; 1: a sphere's
# height over a disc; the MIT objects are flatter).
balloon: 0.25
# Hand the image's colourless fine detail from reflectance to shading (Retinex-style split
# of the residual against the rendered shading); false: the rendered shading alone.
refine: true
# Refinement: a residual log-gray step above this is a reflectance edge (1e9: never).
refine_gray: 1.0e+9
# Refinement: a chromaticity step above this is a reflectance edge.
refine_color: 0.02
# Seed of every random choice (parsimony samples); runs are deterministic.
seed: 0
# auto (CUDA when available), cpu or cuda.
device: auto
# torch CPU threads (0: leave torch's default); the problem is small, one thread is not slower.
threads: 1
# Weights of the priors in the energy.
weights:
  # Heavy-tailed smoothness of log-reflectance.
  reflectance_smoothness: 1.0
  # Few distinct reflectances (quadratic entropy).
  parsimony: 1.0
  # Log-reflectance near typical_reflectance, and not above 1.
  absolute: 0.05
  # Smoothness of mean curvature (weak: true MIT shapes are more curved than the balloon,
  # relight/intrinsic/optimise.py notes).
  curvature: 0.1
  # Fronto-parallel surfaces are likelier (−log n_z).
  flatness: 0.05
  # Normals perpendicular to the view, pointing out, on the occluding contour.
  contour: 1.0
  # Gaussian prior over the light's centred log-amplitudes (relight/intrinsic/light_prior.json).
  light: 0.1
