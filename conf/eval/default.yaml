loocv:
  enabled: true
  max_components: 20        # candidates 1..max_components
  tolerance: 0.02           # auto rule: the smallest n within 2% of the best LOOCV score
  rule: relative            # relative: within tolerance of the best; one_se: within one standard error of it
  method: exact             # exact: true leave-one-out (each fold fit on its N-1 demos only);
                            # warm | update: faster approximations that reuse the full-data fit
  n_init: 5                 # EM restarts per fold (at most model.n_init): the folds are N fits per candidate
  workers: ${data.workers}  # LOOCV batches fitted at once, in threads (the same numbers whatever the count)
  score: grasp              # what the auto rule compares: grasp (the error of the predicted robot state at
                            # the step conditioned on: where the touch is) | trajectory (the paper's RMSE
                            # over every step, the default until 2026-12-17; README, "The number of components")
workers: ${data.workers}    # execution processes (every execution is seeded: the same numbers whatever the count)
transit_guard: false        # check the executed transit against the objects before the rollout and lift
                            # it clear where it hits one (sim.executor.execute(guard=...)); every row alike
guard_static: false         # with transit_guard: also keep the robot out of the table and the objects' stands
                            # (penetration), as the demonstrator's own transit check (execute(guard_static=...))
guard_bridges: true         # with transit_guard: where a start faded in from another IK branch hits, joint
                            # bridges from the start onto the track are tried first (execute(guard_bridges=...);
                            # the default since session #16: docs/results.md, *Bridges from the start*)
guard_grasp: true           # with transit_guard: also keep the arm's own links (not the hand) out of the
                            # objects over the approach and grasp; where one is in an object there, the IK
                            # ends near the demos' other grasp postures (other IK branches) instead, else the
                            # motion is turned about the grasped object's vertical axis by +-6/12 deg (the
                            # demos' approach yaw range); the first that clears (execute(guard_grasp=...);
                            # the default since session #18: docs/results.md, *Other grasp postures where
                            # the arm meets an object*)
guard_late_bridges: true    # with transit_guard: a start bridge that joins the track only after the transit's
                            # end (bridge shares 0.4-0.5) must also keep the whole robot, hand included, out
                            # of every object from the transit's end to its join, where the transit check no
                            # longer looks (execute(guard_late_bridges=...); the default since session #19:
                            # docs/results.md, *Late bridges*)
max_joint_speed: 6.0        # rad/s: never command the arm faster on any joint, the motion slowed along its own
                            # path where it would be (sim.executor.retime); null: as inferred; every row alike.
                            # 6: the 99.9th percentile of the training demos' own joint speeds (6.3-6.9 rad/s)
max_joint_accel: 25.0       # rad/s^2: nor accelerate a joint faster (sim.executor.retime_accel: the joint path
                            # made C2 by a spline and timed along it, slowing where it turns sharply); null: no
                            # limit (the default until 2026-12-22 #14); every row alike. 25: above the 99th
                            # percentile of the training demos' own joint accelerations (9-22 rad/s^2)
                            # (docs/results.md, "An acceleration limit in the executor")
posture_prior: true         # the IK of every execution ends near the demonstrated grasp posture of the chosen
                            # component's interaction (the medoid of its training demos' final arm joints; ProMPs:
                            # of all demos; sim.executor.execute(posture=...)); false (the default until
                            # 2026-12-22 #14): near the rest posture, or on the start's own branch; every row
                            # alike (docs/results.md, "The IK's posture")
start_connect: fade         # from the robot's start state into the motion (rows with the start, moved scenes):
                            # fade: the joint difference fades out (the flange leaves the poses meanwhile);
                            # nullspace: the poses tracked from the start posture, which migrates onto the
                            # path's own IK track in the arm's null space (sim.executor.connect_track)
start_chooses: false        # rows with the start state: does it take part in choosing the component (eq. 10)?
                            # false: no, the touch chooses (the start is drawn regardless of the interaction)
                            # and the start only conditions the motion; true: everything observed chooses
                            # (the tacpromp_start row before 2026-12-22; docs/results.md, "The touch chooses")
start_model: blend          # rows with the start state (tacpromp_start, tacpromp_context_start): blend: the start
                            # conditions nothing; the posterior is the row's without the start (tacpromp,
                            # tacpromp_context) and the motion is blended from the start as the executor connects
                            # every motion to where the robot stands (the offset fading out by minimum jerk over
                            # the first 40 %); condition: the start conditions the model with the touch
                            # (localised, below; the default before 2026-12-22 #12; docs/results.md, "The start by blending")
localisation: 0.3           # the rows of localised_rows condition the model's covariances localised in phase
                            # (a Gaspari-Cohn taper of this half-width over the basis centres' phase distance,
                            # TacProMPMixture.localised; a context model's context sits at the grasp's phase),
                            # so an observed start shapes the transit and no longer the grasp; the fitted
                            # model still chooses the component; null: every row as fitted (the rows before
                            # 2026-12-22 #11; docs/results.md, "Covariance localisation in the +start rows")
localised_rows: [tacpromp_start, tacpromp_context, tacpromp_context_start]   # the paper's rows: never by default
                            # (with start_model=blend a start row conditions as its row without the start)
controller: position        # position | inverse_dynamics (sim/executor.py) | touch (beyond the paper:
                            # the final closure driven by the anticipated touch)
execute: null               # run the inferred motions in simulation (else score the predictions);
                            # null: when the test demos are the scene's own (not with data.path)
figures: true
rows: null                  # rows of the results table to run, e.g. [tacpromp_context, tacpromp_context_start]
                            # (null: every row the models allow: promp, tacpromp, tacpromp_start, and
                            # with a context model tacpromp_context, tacpromp_context_start)
