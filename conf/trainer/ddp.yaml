# The EM fit in several processes (trainer=ddp): each runs the E-step on its shard of the demos,
# the sufficient statistics are summed across processes (tacpromp_torch/lightning.py).
defaults:
  - default

strategy:
  _target_: tacpromp_torch.lightning.EMDDPStrategy
devices: 2
