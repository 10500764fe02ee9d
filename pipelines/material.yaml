# The default pipeline plus a rough roughness estimate (roughness.png, and material.gltf's
# roughnessFactor from its median): how widely the highlight spreads across the views. A
# heuristic, not a measured BRDF (docs/plugins.md, "estimator.roughness"), hence not in default.
difftex_pipeline: 1
name: material
description: default stages plus a roughness estimate; hemisphere selection, SIFT + RANSAC, NCC filter, per-pixel minimum, flood fill, annealed rectangle
seed: 0
stages:
  - id: select
    use: selector.hemisphere
    with: {count: 30}
  - id: align
    use: matcher.sift
  - id: score
    use: scorer.ncc
    with: {fraction: 0.2, threshold: 0.75}
  - id: composite
    use: compositor.min_opencl
  - id: segment
    use: segmenter.floodfill
  - id: fit
    use: fitter.annealing_opencl
    with: {restarts: 7, iterations: 200}
  - id: reproject
    use: reprojector.opencl
  - id: roughness
    use: estimator.roughness
