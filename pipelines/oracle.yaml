# Reference row, not a method: "the true-homography minimum". The default pipeline aligned with
# the capture's ground-truth homographies (matcher.truth: simulated captures only), every
# selected frame kept (no NCC filter) and the plain per-pixel minimum: what the paper's
# compositor reaches when alignment is perfect and no frame is dropped. A method below it on a
# scene beats perfect alignment by something else (frame choice, a glare-aware envelope).
difftex_pipeline: 1
name: oracle
description: "reference row (not a method): the true-homography minimum - ground-truth alignment, every selected frame, per-pixel minimum, flood fill, annealed rectangle"
seed: 0
stages:
  - id: select
    use: selector.hemisphere
    with: {count: 30}
  - id: align
    use: matcher.truth
  - id: score
    use: scorer.ncc
    with: {fraction: 1.0, threshold: -1.0, min_overlap: 0.0}
  - id: composite
    use: compositor.min
  - id: segment
    use: segmenter.floodfill
  - id: fit
    use: fitter.annealing_opencl
    with: {restarts: 7, iterations: 200}
  - id: reproject
    use: reprojector.opencl
