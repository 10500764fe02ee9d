# Reference row, not a method: "the true-homography minimum". The default pipeline aligned with
# the capture's ground-truth homographies (matcher.truth: simulated captures only), the paper's
# frame choice (best 20 % by NCC > 0.75) and the plain per-pixel minimum: what the paper's
# compositor reaches when alignment is perfect. A method below it on a scene beats perfect
# alignment by something else (more frames combined, a glare-aware envelope). Every frame kept
# instead (--set score.fraction=1.0 --set score.threshold=-1.0: suites name it oracle-all)
# shows the minimum's noise bias: the more frames, the lower it reads.
difftex_pipeline: 1
name: oracle
description: "reference row (not a method): the true-homography minimum - ground-truth alignment, best 20 % by NCC, per-pixel minimum, flood fill, annealed rectangle"
seed: 0
stages:
  - id: select
    use: selector.hemisphere
    with: {count: 30}
  - id: align
    use: matcher.truth
  - id: score
    use: scorer.ncc
    with: {fraction: 0.2, threshold: 0.75, min_overlap: 0.0}
  - id: composite
    use: compositor.min
  - id: segment
    use: segmenter.floodfill
  - id: fit
    use: fitter.annealing_opencl
    with: {restarts: 7, iterations: 200}
  - id: reproject
    use: reprojector.opencl
