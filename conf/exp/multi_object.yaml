# @package _global_
# Paper III-B: four objects at distinct places, eight grasps, 20 demos each.
defaults:
  - override /scene: multi_object
