# The training objective. Closed-loop fine-tuning, as Lotter et al. fine-tuned PredNet to
# extrapolate: from epoch `extrap_from_epoch` on, each training sequence is predicted with the
# model's own predictions fed back from step `extrap_start` (eval.closed_loop says how), and the
# loss is the pixel error of every prediction t >= 1. The validation loss (which picks best.ckpt) is
# then the closed-loop objective in every epoch. null trains one step ahead only.
extrap_start: null
extrap_from_epoch: 0   # epochs of one-step training before the closed-loop epochs
