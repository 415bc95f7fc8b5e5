# @package _global_
# Paper III-A: one object of non-uniform hardness, three interactions, 20 demos each.
defaults:
  - override /scene: hardness
