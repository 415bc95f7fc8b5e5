# The mixture of Tactile ProMPs (section II). The single-primitive baseline (ProMPs) is the same
# config with n_components=1: same data, same noise, same controller.
_target_: tacpromp_torch.TacProMPMixture
n_components: auto          # an int, or auto: chosen by LOOCV (eval.loocv)
layout: {tactile: 15, hand: 5, arm: 7}
noise: {tactile: 1.0e-2, hand: 1.0e-3, arm: 1.0e-4}   # Table III, normalised units
num_basis: 50
num_steps: 200
basis_width: null
ridge: 1.0e-6
reg: 1.0e-6
covariance: shrunk          # shrunk | full | tied (tacpromp_torch/em.py)
shrinkage: 4.0
scale_range: [0.0, 1.0]      # eq. (13) maps the tactile channels to this range (paper text: [-1, 1])
orientation: auto           # the arm group's last 4 channels are a wxyz quaternion (pose data)
n_init: 20                  # EM restarts of the fitted models: n_init k-means++ starts on the weights and
                            # n_init on the final states, the most likely kept (the LOOCV's folds: eval.loocv.n_init)
max_iter: 200
tol: 1.0e-7
seed: ${seed}
# The context model (rows tacpromp_context*): the same mixture, its weights extended by the
# measured placement of the objects (dataset arrays context_<group>, sim/placement.py). null:
# no context model (the paper's experiments).
context: null               # {group: size}, e.g. {toy: 3}: the planar pose (x, y, yaw) per object
context_noise: null         # {group: variances}; null: from scene.mocap
arm_frame: world            # world | object: the grasp part of the arm motion relative to the object
frame_context: null         # arm_frame=object: the context group(s) holding the frame's (x, y, yaw)
shared_marginal: null       # context / channel groups (channels: at step 0) whose marginal the
                            # components share (a mixture of linear-Gaussian experts on them)
independent: null           # context / channel groups (channels: at step 0) left out of eq. (10):
                            # the interaction is chosen on the rest, the motion conditioned on all
