# `h2g-points demo --quick`: one to two minutes on 2 cores (67 s measured; what CI runs).
base: demo
colour:
  iterations: 400
  densify_from: 100
  densify_until: 300
  densify_every: 50
  max_splats: 30000
grouping:
  iterations: 400
  warmup: 50
  rays_per_iter: 2048
  checkpoint_every: 200
