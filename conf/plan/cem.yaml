# Control with the model in the loop (python -m bench.control RUN_ID plan.K=V): the cross-entropy
# method over action sequences, receding horizon (src/bench/control/planner.py). Sized for 2 CPU cores.
episodes: 50      # held-out episodes of the run's world (its `split` part), the same for the model, random and oracle
split: test       # val: choose the plan's settings on the validation part; test: the final numbers, read once
context: 2        # true frames the model sees before it plans (x_0 .. x_{c-1})
horizon: 5        # the goal is the frame the episode's own actions reach this many steps later: the step budget
samples: 64       # action sequences scored per CEM iteration
iterations: 3     # CEM refits per control step
elites: 8         # best sequences each refit keeps
blur: 0.0         # pixels: the cost's Gaussian blur of the candidate's last frame and the goal (0: plain pixel MSE)
smoothing: 0.1    # discrete actions: share of the uniform mixed into each refit, so no action dies out
seed: 0           # episodes and sampling: every planner sees the same episodes and draws
cache_dir: .cache/bench   # random and oracle results, shared by every model planned on the same world and plan
