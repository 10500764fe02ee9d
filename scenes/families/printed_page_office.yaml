# Family start: a printed page (the page generator: fine text lines, high frequency) in an
# office lobby (Poly Haven st_fagans_interior), JPEG frames with extra sensor noise.
difftex_scene: 1
name: printed_page_office
seed: 1
material:
  size_m: [0.21, 0.148]
  albedo: {generator: page}
  specular: {type: dielectric, roughness: 0.3, strength: 0.6, ior: 1.5}
base:
  albedo: [0.4, 0.3, 0.22]
  specular: {roughness: 0.3, strength: 0.6}
environment:
  type: hdr
  file: ../../../shared/data/hdri/lobby.hdr
camera: {width: 960, height: 720, fov_deg: 66, read_noise: 0.006, shot_noise: 0.001,
         jpeg_quality: 90}
trajectory: {frames: 39}
imu: {noise_deg: 1.2, yaw_bias_deg: 2.0}
render: {spp: 32}
