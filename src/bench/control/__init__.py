"""Control with a run's model in the loop (`python -m bench.control`, loop.py): CEM plans with the
model, beside random actions and the world's own simulator, on the world's held-out episodes."""
