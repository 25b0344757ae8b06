# PredRNN-V2 (Wang et al., TPAMI 2022), action-blind: ST-LSTM cells with the zigzag memory, memory
# decoupling and reverse scheduled sampling. Widths scaled to the harness's parameter budget (afa: 97.5k).
_target_: models.predrnn.PredRNNv2
channels: ${oc.select:data.channels,1}   # the frame's channels: 1 grey, 3 on data=push
hidden_sizes: [8, 8, 8, 8]   # one width for every layer (the memory M passes through all); the authors': 4 x 128
kernel_size: 5               # the authors'
action: none                 # none | multiply (the authors' action-conditioned cell, model=predrnn_action)
decouple_beta: 0.1           # weight of the decoupling loss (the authors')
sampling: [500, 1000, 50]    # reverse scheduled sampling: start, end, time constant, in training iterations
                             # (the authors': 25000, 50000, 2500 of 80000), scaled to the harness's budget
forget_bias: 1.0
pixel_max: 1.0
height: ${data.height}
width: ${data.width}
