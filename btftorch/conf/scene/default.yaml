# The scene stage: a sphere, a cylinder and a plane carrying the recovered material, pictured
# by the cheaper path and set beside the geometric reference (the true relief ray cast on
# synthetic data, the recovered one on captures) with the difference.
defaults:
  - scene_schema
  - _self_

shapes: [sphere, cylinder, plane]
size: [192, 192]
# btf: a BTF made for the configurations the pictures need (btfsynth's method and settings),
# looked up; cast: the recovered height, albedo and lobe ray cast directly; auto: both priced
# first (a few BTF images timed, one shape cast) and the cheaper for one picture taken. A BTF
# pays over many frames: the log and metrics.json give after how many.
path: auto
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
