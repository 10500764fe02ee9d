# Quick suite: two small scenes x three pipelines at 320x240 (runs in the test suite, ~1 minute).
# Expectations are set from measured values with a margin (docs/bench.md): a broken stage
# (no compositing, a wrong fit, a failed alignment) exceeds them.
difftex_suite: 1
name: quick
description: two small simulated scenes x the default, numpy and median pipelines at 320x240
scene_set:                     # small renders, as difftex.simulator.testing makes them
  camera.width: 320
  camera.height: 240
  trajectory.frames: 12
  render.spp: 4
  render.supersample: 2
scenes:
  - ../scenes/studio.yaml
  - ../scenes/two_materials.yaml
pipelines:
  - ../pipelines/default.yaml
  - ../pipelines/numpy.yaml
  - ../pipelines/baseline-median.yaml
cache: false                   # fresh timings; renders are cached regardless
# Bounds on the metrics, from values measured at this size (Dec 2026, with the matcher's flow
# polish: studio diffuse_mse 5.5, texture_mse_aligned 4.9, texture_mse 19.1, corners 0.18 px,
# highlight_residual 1.8, texture_ssim 0.979; two_materials 7.1, 6.2, 13.0, 0.22 px, 2.6, 0.975)
# with a margin of about 1.5x (0.6 px for corners). two_materials depends on which 4 of 13 frames
# the paper's NCC rule keeps: the polished alignment ranks frame 9 above frame 3, and frame 9
# carries glare; composited with the true homographies that set scores 7.0, the one kept before
# (SIFT alone: 4.8, 3.5, 12.0, 0.64 px) 4.4. The median baseline lands at 25.8 / 56.2 diffuse_mse, so a compositor that stops
# taking the minimum fails them; so does a selector or aligner that leaves only the reference
# frame (diffuse_mse > 100), or a fitter that misses the corners by a pixel.
expect:
  - scene: studio
    pipeline: [default, numpy]
    max: {diffuse_mse: 9.5, texture_mse_aligned: 7.0, texture_mse: 27, corner_error_px: 1.0,
          highlight_residual: 2.8}
    min: {texture_ssim: 0.97}
  - scene: two_materials
    pipeline: [default, numpy]
    max: {diffuse_mse: 10.5, texture_mse_aligned: 9.5, texture_mse: 19.5, corner_error_px: 1.2,
          highlight_residual: 3.0}
    min: {texture_ssim: 0.965}
  - pipeline: baseline-median
    max: {diffuse_mse: 85, corner_error_px: 1.2}
