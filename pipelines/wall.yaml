# A surface larger than the view: a wall, a floor, any sample that fills every photo. The default
# pipeline with two stages swapped: the whole covered frame is the sample (no flood fill, which
# would cut a blob of unusual colour out of the surface), and the texture is the largest
# axis-aligned rectangle of the reference image inside it (the whole image when every pixel is
# covered), the reference view taken as square-on.
difftex_pipeline: 1
name: wall
description: default stages, the whole covered frame as the sample, its largest axis-aligned rectangle as the quad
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
    use: segmenter.full_frame
  - id: fit
    use: fitter.largest_rectangle
  - id: reproject
    use: reprojector.opencl
