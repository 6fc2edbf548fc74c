# Body preset for trackerd (metres). Lengths are scaled so the standing height equals `height`.
# r1 = radius at the segment's start (proximal), r2 = at its end. See docs/body-model.md.
name: broad
description: broad build, 1.75 m (radii x1.15, trunk x1.1)
height: 1.75
dims:
  pelvis_below: 0.06
  pelvis_len: 0.1
  pelvis_r1: 0.1898
  pelvis_r2: 0.1771
  hip_half_width: 0.09
  torso_len: 0.45
  torso_r1: 0.1645
  torso_r2: 0.2024
  shoulder_half_width: 0.19
  shoulder_drop: 0.05
  head_len: 0.24
  head_r1: 0.069
  head_r2: 0.1092
  upper_arm_len: 0.29
  upper_arm_r1: 0.0575
  upper_arm_r2: 0.046
  lower_arm_len: 0.27
  lower_arm_r1: 0.046
  lower_arm_r2: 0.0345
  upper_leg_len: 0.43
  upper_leg_r1: 0.092
  upper_leg_r2: 0.0633
  lower_leg_len: 0.43
  lower_leg_r1: 0.0575
  lower_leg_r2: 0.046
  ankle_height: 0.07
