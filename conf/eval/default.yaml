# Closed-loop rollout: `context` true frames, then `horizon` steps on the model's own predictions.
context: 2
horizon: 8
