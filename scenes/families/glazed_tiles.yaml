# Family start: glazed white floor tiles (Poly Haven floor_long_white_tiles) under studio
# softboxes. suites/heldout*.yaml vary the coat, the environment's rotation, noise, JPEG and IMU.
difftex_scene: 1
name: glazed_tiles
seed: 1
material:
  size_m: [0.20, 0.15]
  albedo: {image: ../../../shared/data/textures/floor_long_white_tiles_diff_1k.jpg}
  specular: {type: dielectric, roughness: 0.1, strength: 1.0, ior: 1.5}
base:
  albedo: [0.3, 0.29, 0.28]
  specular: {roughness: 0.4, strength: 0.4}
environment:
  type: studio
camera: {width: 960, height: 720, fov_deg: 66}
trajectory: {frames: 39}
imu: {noise_deg: 1.2, yaw_bias_deg: 2.0}
render: {spp: 32}
