# Family start: sealed concrete tiles (Poly Haven interior_concrete_wall_001) outdoors under
# the procedural clear sky with a low sun (its glint stays out of the reference view).
difftex_scene: 1
name: concrete_tiles_sky
seed: 1
material:
  size_m: [0.20, 0.15]
  albedo: {image: ../../../shared/data/textures/interior_concrete_wall_001_diff_1k.jpg}
  specular: {type: dielectric, roughness: 0.25, strength: 0.8, ior: 1.5}
base:
  albedo: [0.35, 0.33, 0.3]
  specular: {roughness: 0.5, strength: 0.3}
environment:
  type: sun
  sky: [0.35, 0.5, 0.8]
  sun_azimuth_deg: 135
  sun_elevation_deg: 40
  sun_radius_deg: 0.6
  sun_irradiance: [10.0, 9.5, 9.0]
  resolution: 2048
camera: {width: 960, height: 720, fov_deg: 66}
trajectory: {frames: 39}
imu: {noise_deg: 1.2, yaw_bias_deg: 2.0}
render: {spp: 32}
