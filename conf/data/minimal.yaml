# The paper's minimal world (Sec. IV-A): one bright pixel on 8 x 12, moved right or down.
_target_: data.minimal.MinimalDataModule
height: 8
width: 12
seq_len: 10
batch_size: 32
policy: random          # random | sticky | constant
actions: right_down     # right_down (paper) | four
switch_prob: 0.1        # sticky policy only
num_sequences: {train: 2048, val: 256, test: 512}
                        # no sequence is in two splits, at any size: a seeded hash of the start cell and actions
                        # puts 80% of sequence space in train, 10% in val, 10% in test, and each split draws from its own
seed: ${seed}
loader_workers: 0
