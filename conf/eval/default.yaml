loocv:
  enabled: true
  max_components: 20        # candidates 1..max_components
  tolerance: 0.02           # auto rule: the smallest n within 2% of the best LOOCV RMSE
  method: update            # update (fast leave-one-out update of the full fit) | refit (EM per fold)
controller: position        # position | inverse_dynamics (sim/executor.py)
execute: true               # run the inferred motions in simulation (else score the predictions)
figures: true
