# The training objective. Closed-loop fine-tuning, as Lotter et al. fine-tuned PredNet to
# extrapolate: from epoch `extrap_from_epoch` on, each training sequence is predicted with the
# model's own predictions fed back from step `extrap_start` (eval.closed_loop says how), and the
# loss is the pixel error of every prediction t >= 1. The validation loss (which picks best.ckpt) is
# then the closed-loop objective in every epoch. null trains one step ahead only.
extrap_start: null
extrap_from_epoch: 0   # epochs of one-step training before the closed-loop epochs
# Early stopping on val/loss (Lightning's EarlyStopping, bench.run.callbacks.PlateauStopping): training
# stops after `patience` validations in a row none of which is `min_delta` (relative: 0.002 = 0.2%)
# below the best so far. The trainer's step or epoch budget stays the ceiling. Every run is tagged
# with how it ended (stopping_reason plateau, budget or max_time; converged true for a plateau).
# null turns it off. 30 validations without a 0.2% improvement: under 10, PredRNN-V2 given the
# action stopped on a shelf (it had not yet learned the wrap-around), and trained on, its test/mse
# fell 30-fold (0.00112 to 3.76e-05, on a plateau at epoch 276). The longest stretch without an
# improvement that a run later broke was 15 validations (that run), and 8-9 (of the 10 allowed) in
# afa, concat, prednet and predrnn (docs/results.md, "A plateau that holds").
patience: 30
min_delta: 0.002
