# `h2g-points demo`: the whole pipeline on a small synthetic scene in under 10 minutes on 2 cores.
# The paper's values (default.yaml) with fewer iterations and smaller batches.
base: default
scene:
  densify_to: 0          # the synthetic scenes' sparse points already cover the surfaces
colour:
  iterations: 1500
  image_scale: 1.0
  densify_from: 200
  densify_until: 1000
  densify_every: 100
  max_splats: 60000
  checkpoint_every: 500
grouping:
  iterations: 2000
  warmup: 200
  rays_per_iter: 4096
  checkpoint_every: 500
