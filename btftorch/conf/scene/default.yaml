# The scene stage: a sphere, a cylinder and a plane carrying the material, pictured two ways:
# ray cast with the real relief (the reference) and with the BTF (only the configurations the
# pictures need, quantised to tolerance_deg, are synthesized), side by side with the difference.
defaults:
  - scene_schema
  - _self_

shapes: [sphere, cylinder, plane]
size: [192, 192]
# degrees between the configurations the BTF is made for: fewer images, more error
tolerance_deg: 10.0
texels_per_unit: 64.0
radius: 1.0
# distant light [theta, phi] in degrees, world frame (camera on +z, x right, y up)
light: [50.0, 30.0]
distance: 5.0
fov_deg: 30.0
orthographic: false
width: 2.4
