# The training objective. Closed-loop fine-tuning, as Lotter et al. fine-tuned PredNet to
# extrapolate: from epoch `extrap_from_epoch` on, each training sequence is predicted with the
# model's own predictions fed back from step `extrap_start` (eval.closed_loop says how), and the
# loss is the pixel error of every prediction t >= 1. The validation loss (which picks best.ckpt) is
# then the closed-loop objective in every epoch. null trains one step ahead only.
extrap_start: null
extrap_from_epoch: 0   # epochs of one-step training before the closed-loop epochs
# Early stopping on val/loss (Lightning's EarlyStopping, bench.run.callbacks.PlateauStopping): training
# stops after `patience` validations in a row none of which is `min_delta` (relative: 0.01 = 1%)
# below the best so far. The trainer's step or epoch budget stays the ceiling. Every run is tagged
# with how it ended (stopping_reason plateau, budget or max_time; converged true for a plateau).
# null turns it off.
patience: 5
min_delta: 0.01
