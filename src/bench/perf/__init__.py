"""`python -m bench.perf`: what one training step and the harness cost on this machine.

Prints a table and writes `reports/perf/perf.json` and `reports/perf/perf.md`. Sections:

0. `port` (with `--port DIR`, a checkout of zcrwind/PredNet_pytorch with the CPU patches of docs/performance.md):
   PredNet at the port's config against the port, a step of each in turn in this process;
1. `steps`: training-step throughput (forward + backward + Adam step, sequences/s) of every
   trainable model at four sizes (workloads.SIZES: the port's minimal config, the harness
   default, 64 x 64 with 3 layers, PredNet's KITTI configuration), in fp32 and bf16-mixed side
   by side, with achieved GFLOP/s (FlopCounterMode over one step, divided by the median step
   time) as a share of the matmul peak in the same dtype, measured between the timed steps;
2. `num_gu`, `seq_len`: AFA-PredNet's step against num_gu and PredNet's against seq_len, with
   their GFLOP/s as a share of the peak;
3. `memory`: peak RSS of KITTI-size training, each in a subprocess of its own;
4. `generation`: world generation frames/s (line tracer, push) with 1 worker and with all cores;
5. `harness`, `sweep`: where the wall time of a short default run goes (MLflow, data,
   evaluation, training), and a 4-job joblib sweep with n_jobs=1 and n_jobs=2.

Every model is composed from conf/ (`model=NAME data=minimal` and the size's overrides) and
trained with the harness's objective (bench.run.task.objective) and optimizer (conf/optim/). Every
timing is the median of `repeats` individually timed steps after `warmup` steps (the first
warm-up step is the one whose FLOPs are counted), with fixed seeds. The machine may be shared:
the 1-minute load average is recorded at the start and end of every row, and the CPU time of
each step next to its wall time. `--quick` runs a tiny subset that proves the benchmark works;
`--profile SIZE:MODEL[:PRECISION]` writes torch.profiler's table of one step.
"""
