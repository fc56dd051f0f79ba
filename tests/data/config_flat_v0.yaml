# config.yaml as geostyle stylize wrote it before the config had sections (flat keys):
# the cpu preset with seed 3, symmetry off, local parts 1 and 2.
schedule: paper
iters: 300
coarse_iters: 300
cage_iters: 1000
views_per_iter: 4
grad_accum: 1
lambda_aux_sds: 10.0
lambda_aux_sym: 1.0
lambda_sds: 10.0
lambda_reg: 0.001
reg_reduction: entry
lambda_sym: 10.0
lambda_cage: 10.0
cage_decay: linear
lr_jacobians: 0.005
lr_cage: 0.015
cage_refit: false
per_axis_scale: true
cage_rotation: axis_angle
cage_bounds:
- 3.0
- 10.0
- 0.3
root_cage: false
lambda_attach: 0.0
aux_render: glued
render_normalized: true
frame_gradient: true
frame_softness: 0.05
cage_loss_kind: jacobian
view_sampling: references
spike_clip: 3.0
reference_view_draw: replacement
sds_blur:
- 0.1
- 0.02
lambda_sds_coarse: 0.0
symmetry_reference_iou: 0.9
aux_views_per_iter: 0
deformer: jacobians
optimizer: uniform_adam
cage_optimizer: adam
jacobian_smoothing: 10.0
guidance: auto
model: null
lora: null
lora_scale: 1.0
encoder: null
encoder_mode: approx
encoder_views: 500
prompt: A TOK style sculpture
text_condition: null
cfg_scale: 100.0
cfg_form: official
t_min: 0.4
t_max: 0.6
weighting: 1-alpha_bar
grad_clamp: 2.0
sds_reduction: mean
style: null
reference_space: pixel
reference_resolution: 64
view_window: 30.0
reference_augment: false
resolution: 64
fov: 30.0
distance: 3.5
distance_relative: false
elevation:
- 10.0
- 30.0
azimuth:
- 0.0
- 360.0
sigma: 0.5
background:
- 0.0
- 0.0
- 0.0
parts: null
num_parts: 1
aux_samples: 128
aux_radius: 0.06
aux_subdivisions: 0
symmetry: 'off'
max_symmetry_planes: 3
local_parts:
- 1
- 2
seed: 3
device: cpu
checkpoint_every: 0
preview_every: 0
turntable_frames: 12
extra:
  note: v0
