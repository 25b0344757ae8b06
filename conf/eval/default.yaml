# Closed-loop rollout: `context` true frames, then `horizon` steps on the model's own predictions.
# rollout/mse_h at h = 1 is still one step ahead from true frames; rollout/mse_closed averages h >= 2.
context: 2
horizon: 8
# How the PredNet family is fed its own predictions (models/prednet.py, PredNet.run); every run of
# it is scored in both, this one is its rollout/ (and its closed-loop training, train.extrap_start):
#   zero_error: x̂_t is treated as x_t, so the layer-0 error is zero in closed loop (time-aligned,
#               as ConvLSTM's x̂_{t-1} stands in for its x_{t-1}; the default, docs/evaluation.md: Closed loop)
#   lotter:     the previous prediction x̂_{t-1} is treated as the actual x_t (coxlab/prednet)
# ConvLSTM has one closed loop; copy-last repeats x_{context-1}.
closed_loop: zero_error
