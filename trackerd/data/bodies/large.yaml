# Body preset for trackerd (metres). Lengths are scaled so the standing height equals `height`.
# r1 = radius at the segment's start (proximal), r2 = at its end. See docs/body-model.md.
name: large
description: tall adult, 1.90 m
height: 1.9
dims:
  pelvis_below: 0.06
  pelvis_len: 0.1
  pelvis_r1: 0.15
  pelvis_r2: 0.14
  hip_half_width: 0.09
  torso_len: 0.45
  torso_r1: 0.13
  torso_r2: 0.16
  shoulder_half_width: 0.19
  shoulder_drop: 0.05
  head_len: 0.24
  head_r1: 0.06
  head_r2: 0.095
  upper_arm_len: 0.29
  upper_arm_r1: 0.05
  upper_arm_r2: 0.04
  lower_arm_len: 0.27
  lower_arm_r1: 0.04
  lower_arm_r2: 0.03
  upper_leg_len: 0.43
  upper_leg_r1: 0.08
  upper_leg_r2: 0.055
  lower_leg_len: 0.43
  lower_leg_r1: 0.05
  lower_leg_r2: 0.04
  ankle_height: 0.07
