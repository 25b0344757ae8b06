# SimVP (Gao et al., CVPR 2022) with the gSTA translator of SimVP v2 (Tan et al. 2022), action-blind:
# x̂_t from the `window` frames before it. Widths scaled to the harness's parameter budget (afa: 97.5k).
_target_: models.simvp.SimVP
channels: ${oc.select:data.channels,1}   # the frame's channels: 1 grey, 3 on data=push
window: 4          # context frames per prediction (blank before x_0)
hid_S: 8           # encoder/decoder width (OpenSTL's Moving MNIST gSTA: 64)
hid_T: 30          # translator width (512)
N_S: 2             # encoder layers, every second one halving the map (4)
N_T: 4             # gSTA blocks (8)
mlp_ratio: 8.0     # the reference's
kernel_size: 3     # the encoder's and decoder's (the reference's)
action: none       # none | film (this project's design, model=simvp_action)
pixel_max: 1.0
height: ${data.height}
width: ${data.width}
