# PredNet (Lotter et al. 2016), action-blind. Layer 0 of stack_sizes is the frame's channel count.
_target_: models.prednet.PredNet
stack_sizes: ["${oc.select:data.channels,1}", 16]   # layer 0 is the frame: 1 grey channel, 3 on data=push
r_stack_sizes: [24, 24]   # 95.8k parameters on 8 x 12, about as many as afa with 2 units of 16 (97.5k)
layer_loss_weights: [1.0, 0.0]   # L_0; [1.0, 0.1] is L_all
error_power: 2                   # loss = mean of E^p; 1 is Lotter et al.'s. Chosen on val: afa on the minimal
                                 # world, default run, seeds 0-2, val/mse at best.ckpt 0.00107, 0.00110, 0.00099 with
                                 # 1 against 0.00048, 0.00032, 0.00028 with 2 (2.3-3.5x lower on every seed)
kernel_size: 3
pixel_max: 1.0
closed_loop: ${eval.closed_loop}   # lotter | zero_error, see conf/eval/default.yaml
height: ${data.height}
width: ${data.width}
