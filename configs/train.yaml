# relight train: inverse rendering (relight/inverse/train.py, TrainConfig; the objective and the
# solvers are in relight/inverse/solve.py). Use:
#   relight train CAPTURE --out RUN --config configs/train.yaml [--set key=value ...]
# Values below are the defaults. The run directory keeps the resolved config (RUN/config.yaml).

data:
  # Images and cameras are resized by this factor before training (0.5: a quarter of the pixels).
  image_scale: 1.0
  # Atlas resolution for a mesh given with UVs or made here by xatlas (a scene folder keeps its own).
  texture_resolution: 256
  # Mask erosion in pixels: silhouette pixels mix object and background.
  erode: 1
  # Use only the first N views (0: all), after the held-out views below are taken away.
  max_views: 0
  # Views left out of training, to score the run on photos it never saw: image stems (names
  # without folder or suffix, e.g. ["000010", "000020"]) and/or every k-th view (0: none; k ≥ 2:
  # the views 0, k, 2k, … of the cameras sorted by image name — 10 on DTU's 49 views holds out
  # 000000, 000010, …, 000040 and trains on 44). A stem with no camera, or nothing left to
  # train on, is an error naming the key. The run records them: run.json "held_out" (image
  # names) and RUN/held_out/sparse (their cameras at the training scale, for `relight relight`).
  hold_out: []
  hold_out_every: 0
  # ε of the data term's pixel weights ω = 1/(lum + ε)², as a fraction of the mean luminance
  # (relight/inverse/solve.py pixel_weights). 0.05: each residual relative to its pixel, so a
  # highlight does not outweigh the rest; large (e.g. 1e3): plain least squares. With
  # observations that disagree (real photos on an approximate mesh) the relative weights favour
  # the darkest: experiments/results/inverse_dtu_notes.md.
  weight_eps: 0.05
  # Per-view exposure / white balance of the photos (auto-exposure, auto-WB), recovered with the
  # light and materials: "off"; "gain": one positive scale per view; "rgb": one per view and
  # channel. The prediction of view v is g_v × render; the views' geometric mean is the reference
  # 1 (the light holds the scale); gains are clamped to 1/64..64 of it and a view at the clamp is
  # left out. Solved once per round (closed form, then a Gauss–Newton step with the materials
  # eliminated); they converge more slowly than the light: on the tests' capture with gains in
  # 0.5..2, 6 rounds left 4.9 % gain error, 12 rounds 0.7 %. The gains go to RUN/run.json
  # ("exposure") and report.md; `relight relight` renders with the neutral gain 1 (the object,
  # not a camera's exposure). relight/inverse/exposure.py.
  exposure: "off"
  # Robust data term: from round 1 on, each pixel's weight is multiplied by the Cauchy factor
  # 1 / (1 + (r / (c σ))²) of its residual r relative to its brightness (σ = 1.4826 × the
  # median r, c = this value: 2.385 is Cauchy's 95 % efficiency under Gaussian noise; 0: plain
  # least squares). The model shades a pixel's centre, so a pixel whose footprint mixes two
  # albedos or two surfaces (patch borders, occlusion edges) is one it cannot explain; least
  # squares lets such pixels bias their texels. On the
  # three Mitsuba captures (experiments/results/inverse_gap.md) it raised the held-out relit
  # PSNR-H by 0.3–1.5 dB (mean 0.9) and the albedo PSNR by 1.2–2.7 dB (mean 1.8).
  robust: 2.385
light:
  # HEALPix levels 0..levels-1 of the SRBF basis (fit-light's grid: 4 levels = 1020 lobes).
  levels: 4
  # Initial light (level 0 only): the intrinsic light prior's mean shape, or constant; its level
  # is set from the images' brightness at albedo 0.5. It is also the ridge's target.
  init: prior
  # Ridge towards the initial light, relative to the data's mean curvature. 0 by default: with
  # the reduced solver the scale gauge is held by the damping and albedo_max, and a ridge
  # measured at 0.01 kept the light far from the truth (experiments/results/inverse_diagnosis.md).
  ridge: 0.0
  # White-balance prior: each lobe's colour towards grey, relative to the data (0: off).
  chroma: 0.0
  # Round i of the alternation recovers levels 0..i only.
  coarse_to_fine: true
  # Training pixels subsampled for each light step's normal equations.
  rows: 65536
  # FISTA iterations of each light step's non-negative least squares.
  nnls_iterations: 300
  # A light.json or HDR map to keep fixed instead of recovering the light (a known light).
  fixed: null
  # Compact sources to look for after round 2: level-5 lobes around the brightest lobe.
  peaks: 1
  # From round 1 on: "reduced" — after the alternation's light and material steps, one
  # Gauss–Newton step of the light with the materials' response eliminated per texel (moves
  # light and albedo together along their ambiguity; Levenberg–Marquardt damped), then the
  # materials again; "alternate" — the alternation alone (stalls far from the truth).
  solver: reduced
  # srbf: the SRBF basis above; haar: piecewise constant on a haar_size × haar_size lat-long
  # grid (the span of that many coarsest Haar wavelets; the thesis's wavelet baseline), all
  # cells from round 0, no peaks (relight/inverse/haar.py).
  basis: srbf
  haar_size: 32
  # Quadrature directions per cell side (the transfer and the shadow rays).
  haar_quadrature: 2
material:
  # GGX alpha of the basis specular lobes; each texel has a non-negative weight per lobe.
  alphas: [0.08, 0.2, 0.5]
  # Upper bounds of the albedo and of each specular weight.
  albedo_max: 1.0
  weight_max: 4.0
  # Priors: each texel pulled towards its coarser 3-D group's value (albedo, weights), relative
  # to a typical texel's data (solve.material_step).
  prior_albedo: 0.01
  prior_weights: 0.01
  # Levels of 3-D groups, coarse to fine (cells of 2^levels … 2 texel spacings).
  levels: 4
refine:
  # Joint Adam steps after the alternation (0: off); log μ, albedo and weights together. Off by
  # default: on the bench captures 100 steps raised the training PSNR and lowered the held-out
  # relit and albedo PSNR (experiments/results/inverse.md).
  steps: 0
  # Adam step: absolute for albedo and weights, relative for the light (log space).
  lr: 0.01
# Alternation rounds (light step + materials step).
iterations: 6
# Visibility per texel × lobe: auto = left out when nothing occludes, else shared rays.
visibility: auto
# Renderer tolerances (relight.render.shading.PRESETS).
quality: default
# Checkpoint every N steps (and at the end).
checkpoint_every: 25
seed: 0
threads: 1
