# Held-out benchmark (docs/bench.md, "Scene families"): six randomised scene families on the
# real assets in ../shared/data, one train and one held-out seed each, x the two reference rows
# (naive, oracle) and the default and best pipelines. Tune on --split train; report --split
# heldout. 960x720 (the printed page 1280x960), 40 frames, 32 spp: a full-size render takes about
# 3.5-5 minutes on the 2-core development VM, and `--split heldout --workers 1` (6 renders, 30
# runs, best.yaml 21-123 s each) took 43 minutes there; more seeds (add them to each family's
# lists) are for a bigger machine. The quick version is heldout-small.yaml.
difftex_suite: 1
name: heldout
description: six randomised scene families (train seed 1, held-out seed 101) x naive, oracle, default, best
scenes:
  - scene: ../scenes/families/glazed_tiles.yaml
    vary:
      material.specular.roughness: {uniform: [0.06, 0.2]}
      material.specular.strength: {uniform: [0.7, 1.2]}
      environment.rotation_deg: {uniform: [0, 360]}
      camera.jpeg_quality: {choice: [null, 85, 90, 95]}
      camera.read_noise: {log_uniform: [0.001, 0.004]}
      imu.noise_deg: {uniform: [0.8, 1.6]}
      imu.yaw_bias_deg: {uniform: [-4, 4]}
    seeds: {train: [1], heldout: [101]}
  - scene: ../scenes/families/varnished_wood_sun.yaml
    vary:
      material.specular.roughness: {uniform: [0.04, 0.1]}
      material.specular.strength: {uniform: [0.8, 1.2]}
      environment.rotation_deg: {uniform: [0, 360]}
      environment.sun_elevation_deg: {uniform: [77, 85]}
      camera.jpeg_quality: {choice: [null, 85, 90, 95]}
      camera.read_noise: {log_uniform: [0.001, 0.004]}
      imu.noise_deg: {uniform: [0.8, 1.6]}
      imu.yaw_bias_deg: {uniform: [-4, 4]}
    seeds: {train: [1], heldout: [101]}
  - scene: ../scenes/families/printed_page_office.yaml
    set: {camera.width: 1280, camera.height: 960}
    vary:
      material.specular.roughness: {uniform: [0.2, 0.4]}
      material.specular.strength: {uniform: [0.4, 0.9]}
      environment.rotation_deg: {uniform: [0, 360]}
      camera.jpeg_quality: {choice: [80, 85, 90]}
      camera.read_noise: {uniform: [0.004, 0.01]}
      imu.noise_deg: {uniform: [0.8, 1.6]}
      imu.yaw_bias_deg: {uniform: [-4, 4]}
    seeds: {train: [1], heldout: [101]}
  - scene: ../scenes/families/dark_glossy_stone.yaml
    vary:
      material.specular.roughness: {uniform: [0.05, 0.15]}
      material.specular.strength: {uniform: [0.8, 1.2]}
      environment.rotation_deg: {uniform: [0, 360]}
      camera.jpeg_quality: {choice: [null, 85, 90, 95]}
      camera.read_noise: {log_uniform: [0.001, 0.004]}
      imu.noise_deg: {uniform: [0.8, 1.6]}
      imu.yaw_bias_deg: {uniform: [-4, 4]}
    seeds: {train: [1], heldout: [101]}
  - scene: ../scenes/families/worn_wood_forest.yaml
    vary:
      material.specular.roughness_range: {choice: [[0.06, 0.35], [0.08, 0.45], [0.1, 0.6]]}
      material.specular.strength: {uniform: [0.7, 1.2]}
      environment.rotation_deg: {uniform: [0, 360]}
      camera.jpeg_quality: {choice: [null, 85, 90, 95]}
      camera.read_noise: {log_uniform: [0.001, 0.004]}
      imu.noise_deg: {uniform: [0.8, 1.6]}
      imu.yaw_bias_deg: {uniform: [-4, 4]}
    seeds: {train: [1], heldout: [101]}
  - scene: ../scenes/families/concrete_tiles_sky.yaml
    vary:
      material.specular.roughness: {uniform: [0.15, 0.35]}
      material.specular.strength: {uniform: [0.6, 1.0]}
      environment.rotation_deg: {uniform: [0, 360]}
      environment.sun_elevation_deg: {uniform: [30, 50]}
      camera.jpeg_quality: {choice: [null, 85, 90, 95]}
      camera.read_noise: {log_uniform: [0.001, 0.004]}
      imu.noise_deg: {uniform: [0.8, 1.6]}
      imu.yaw_bias_deg: {uniform: [-4, 4]}
    seeds: {train: [1], heldout: [101]}
pipelines:
  - ../pipelines/naive.yaml        # reference row: the naive OpenCV script
  - ../pipelines/oracle.yaml       # reference row: the true-homography minimum
  - pipeline: ../pipelines/oracle.yaml   # ... over every selected frame (the minimum's noise bias)
    name: oracle-all
    set: {score.fraction: 1.0, score.threshold: -1.0}
  - ../pipelines/default.yaml
  - ../pipelines/best.yaml
cache: true
