# Beyond the paper's fidelity (docs/best.md): the default pipeline with SIFT + RANSAC checked
# against the IMU-predicted homography (correlation fallback), sub-pixel ECC alignment on the sample, every frame that passes the NCC threshold, and the noise- and glare-aware
# lower envelope in linear radiance (with a confidence map) instead of the plain minimum; the
# texture is reprojected from the vignetting-free diffuse image.
difftex_pipeline: 1
name: best
description: IMU-guided SIFT + RANSAC refined by pyramid ECC on the sample, all frames above NCC 0.75, noise- and glare-aware robust minimum with confidence
seed: 0
stages:
  - id: select
    use: selector.hemisphere
    with: {count: 30}
  - id: align
    use: matcher.guided
  - id: refine
    use: aligner.refine_ecc
  - id: score
    use: scorer.ncc
    with: {fraction: 1.0, threshold: 0.75}
  - id: composite
    # compositor.robust_min with its envelope on OpenCL (same result); glare scale from 8 px and
    # 2 px bands, the smaller per pixel; lean_sigma_px 6: only the smooth part of the glare lean
    # (docs/best.md); region sample: the envelope on the sample's box only, the plain minimum
    # on the background (the texture and the metrics see only the sample)
    use: compositor.robust_min_opencl
    with: {region: sample}
  - id: segment
    use: segmenter.floodfill
  - id: fit
    use: fitter.annealing_opencl
    # edges refined on the reference frame itself (no resampled, softened outline) by
    # linear-radiance coverage; an edge the search could not place is searched again twice
    # as far (a rectangle turned by the IMU's error lies 5-7 px inside at one end: at
    # 960x720-1280x960 train seeds and 5 MP, corners 1.2-3.0 -> 0.05-0.08 px; docs/best.md)
    with: {restarts: 7, iterations: 200, refine_image: reference, refine_method: coverage,
           refine_retry_factor: 2}
  - id: reproject
    use: reprojector.opencl
    inputs: {diffuse: composite.diffuse_flat}   # the texture is flat (no vignetting)
