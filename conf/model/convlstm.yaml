# Stacked ConvLSTM next-frame predictor (Shi et al. 2015), trained on pixel MSE.
_target_: models.convlstm.ConvLSTMPredictor
channels: ${oc.select:data.channels,1}   # the frame's channels: 1 grey, 3 on data=push
hidden_sizes: [28, 28]   # 100k parameters, comparable with prednet (95.8k) and afa (97.5k)
kernel_size: 3
action: none      # none (action-blind) | concat (tiled action on every layer's input)
readout: clip     # clip (linear, clipped to [0, 1], straight-through gradient) | sigmoid. Chosen on val:
                  # minimal world, default run, seed 0, val/mse 0.00577 (clip) against 0.01043 (sigmoid: the
                  # blank frame, 1/96 = 0.01042)
forget_bias: 1.0  # initial forget-gate bias (Jozefowicz et al. 2015); 0 is PyTorch's
pixel_max: 1.0
height: ${data.height}
width: ${data.width}
