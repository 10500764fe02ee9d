# Reference row, not a method: the naive OpenCV script a user would write (the naive row of
# benchmarks/bench_pipeline.py, as stages). Full-resolution SIFT, brute-force ratio test and
# plain RANSAC (no guided re-matching, no sub-pixel polish, no contrast stretch, no scale check),
# full-resolution NCC without a glare mask, the plain per-pixel minimum, then Otsu's threshold
# and cv2.minAreaRect instead of the flood fill and the projected-rectangle fit. Every method
# row of a bench table should beat it.
difftex_pipeline: 1
name: naive
description: "reference row (not a method): the naive OpenCV script - full-resolution SIFT + RANSAC, top 20 % by NCC > 0.75, per-pixel minimum, Otsu threshold, minAreaRect"
seed: 0
stages:
  - id: select
    use: selector.hemisphere
    with: {count: 30}
  - id: align
    use: matcher.sift
    with: {working_size: null, max_features: null, matcher: brute_force, estimator: ransac,
           ransac_threshold: 3.0, rematch: false, polish: none, contrast: none, max_scale: 100.0}
  - id: score
    use: scorer.ncc
    with: {fraction: 0.2, threshold: 0.75, glare_mask: false, working_size: null}
  - id: composite
    use: compositor.min
  - id: segment
    use: segmenter.otsu
  - id: fit
    use: fitter.min_area_rect
  - id: reproject
    use: reprojector.warp
