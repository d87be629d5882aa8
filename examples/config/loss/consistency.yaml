# Stage 2, Algorithm 1: guided consistency distillation.
num_scales: 40                  # N of the Karras grid (eq. 2)
guidance_scale_min: 0.0         # w ~ U[w_min, w_max]
guidance_scale_max: 1.0
solver: heun                    # teacher ODE step: heun | euler
distance: l2                    # l2 | pseudo_huber
weighting: uniform              # uniform (lambda = 1) | inverse_step (1 / (t_{n+1} - t_n), iCT)
target_ema: 0.95                # mu of the target network theta^- (SoftUpdate eps)
goal_conditioned: null          # null: as the teacher was trained
