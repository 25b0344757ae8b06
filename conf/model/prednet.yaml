# PredNet (Lotter et al. 2016), action-blind. Layer 0 of stack_sizes is the frame's channel count.
_target_: models.prednet.PredNet
stack_sizes: [1, 16]
r_stack_sizes: [16, 16]
layer_loss_weights: [1.0, 0.0]   # L_0; [1.0, 0.1] is L_all
error_power: 2                   # loss = mean of E^p; 1 is Lotter et al., 2 learns sparse frames much faster
kernel_size: 3
pixel_max: 1.0
height: ${data.height}
width: ${data.width}
