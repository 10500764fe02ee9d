# Family start: dark polished stone (the stone generator in dark colours, albedo about 5-20 %)
# in an empty warehouse (Poly Haven empty_warehouse_01): the coat's reflection is a large share
# of every pixel. (Image textures take no contrast or gain, so the concrete photo cannot be
# darkened; the generator stands in for it.)
difftex_scene: 1
name: dark_glossy_stone
seed: 1
material:
  size_m: [0.18, 0.18]
  albedo:
    generator: stone
    colors: [[0.22, 0.21, 0.21], [0.07, 0.07, 0.08], [0.15, 0.14, 0.14]]
  specular: {type: dielectric, roughness: 0.08, strength: 1.0, ior: 1.5}
base:
  albedo: [0.55, 0.53, 0.5]
  specular: {roughness: 0.5, strength: 0.3}
environment:
  type: hdr
  file: ../../../shared/data/hdri/warehouse.hdr
camera: {width: 960, height: 720, fov_deg: 66, exposure_target: 0.06}
trajectory: {frames: 39}
imu: {noise_deg: 1.2, yaw_bias_deg: 2.0}
render: {spp: 32}
