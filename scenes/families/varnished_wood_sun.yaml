# Family start: varnished rosewood veneer outdoors under a high sun, so that the reference
# frame (looking nearly straight down) sees the sun's clipped glint on the sample.
difftex_scene: 1
name: varnished_wood_sun
seed: 1
material:
  size_m: [0.20, 0.20]
  albedo: {image: ../../../shared/data/textures/rosewood_veneer1_diff_1k.jpg, blur_texels: 0.7}
  specular: {type: dielectric, roughness: 0.07, strength: 1.0, ior: 1.5}
base:
  albedo: [0.45, 0.43, 0.4]
  specular: {roughness: 0.5, strength: 0.3}
environment:
  type: sun
  sun_azimuth_deg: 200
  sun_elevation_deg: 80
  sun_radius_deg: 0.6
  sun_irradiance: [14.0, 13.0, 12.0]
  resolution: 2048
camera: {width: 960, height: 720, fov_deg: 66}
trajectory: {frames: 39, elevation_deg: [35, 75]}
imu: {noise_deg: 1.2, yaw_bias_deg: 2.0}
render: {spp: 32}
