# Family start: worn rosewood (a patchy roughness map: the finish rubbed off in places) under
# a forest sky (Poly Haven forest_slope).
difftex_scene: 1
name: worn_wood_forest
seed: 1
material:
  size_m: [0.20, 0.20]
  albedo: {image: ../../../shared/data/textures/rosewood_veneer1_diff_1k.jpg, blur_texels: 0.7}
  specular:
    type: dielectric
    roughness: 0.2
    strength: 1.0
    ior: 1.5
    roughness_map: {generator: noise, scale_m: 0.02}
    roughness_range: [0.08, 0.45]
base:
  albedo: [0.3, 0.3, 0.28]
  specular: {roughness: 0.5, strength: 0.3}
environment:
  type: hdr
  file: ../../../shared/data/hdri/forest.hdr
camera: {width: 960, height: 720, fov_deg: 66}
trajectory: {frames: 39}
imu: {noise_deg: 1.2, yaw_bias_deg: 2.0}
render: {spp: 32}
