"""Model-predictive control: the cross-entropy method over action sequences, scored by a model.

Each control step, CEM samples `samples` action sequences for the steps left, scores every one by
the pixel MSE between the frame it is predicted to end on and the goal frame (both blurred first,
where `blur` is set: `frame_cost`), refits its sampling distribution to the `elites` best and
repeats `iterations` times; the first action of the best sequence seen is executed, and the next step plans
again (receding horizon). Discrete worlds sample from a categorical per step, continuous ones from
a Gaussian per step clipped to [-1, 1] (data/control.py's ActionSpace). The same planner scores
with a trained model (`model_costs`) or with the world's simulator itself (`simulator_costs`, the
oracle); the random floor skips planning.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor, nn

from data.control import ActionSpace, Simulator

Costs = Callable[[Tensor], Tensor]  # action sequences [N, h, A] -> cost per sequence [N]


def frame_cost(goal: Tensor, blur: float = 0.0) -> Callable[[Tensor], Tensor]:
    """The cost of a candidate's frames [N, h, C, H, W]: the last frame's MSE to the goal [C, H, W]
    (the goal is due when the step budget ends), both blurred by a Gaussian of `blur` pixels first
    (0: none). Unblurred, an object that misses its goal place costs the same wherever it is, and
    more than if it were out of view; blurred, one within about the blur's width of its goal place
    costs less than out of view, and nearer costs less."""
    if blur <= 0:
        return lambda frames: ((frames[:, -1] - goal) ** 2).flatten(1).mean(-1)
    radius = max(1, round(3 * blur))
    kernel = torch.exp(-0.5 * (torch.arange(-radius, radius + 1, dtype=goal.dtype) / blur) ** 2)
    kernel = kernel / kernel.sum()
    channels = goal.shape[0]

    def smooth(images: Tensor) -> Tensor:  # [N, C, H, W], separable, edges replicated (the table goes on)
        images = nn.functional.pad(images, (radius, radius, radius, radius), mode="replicate")
        images = nn.functional.conv2d(images, kernel.view(1, 1, 1, -1).expand(channels, 1, 1, -1), groups=channels)
        return nn.functional.conv2d(images, kernel.view(1, 1, -1, 1).expand(channels, 1, -1, 1), groups=channels)

    target = smooth(goal[None])
    return lambda frames: ((smooth(frames[:, -1]) - target) ** 2).flatten(1).mean(-1)


def model_costs(model: nn.Module, frames: Tensor, actions: Tensor, cost: Callable[[Tensor], Tensor]) -> Costs:
    """Costs from the model's closed loop: the true frames so far [c, C, H, W] and the actions
    between them [c - 1, A], then each candidate's actions with the model fed its own predictions."""

    @torch.no_grad()
    def costs(candidates: Tensor) -> Tensor:
        count, steps = candidates.shape[:2]
        context = len(frames)
        window = torch.cat([frames, frames.new_zeros(steps, *frames.shape[1:])]).expand(count, -1, -1, -1, -1)
        past = actions.expand(count, -1, -1)
        # a_{c-1} .. a_{c+h-2} make x_c .. x_{c+h-1}; the window's last action makes no frame in it
        moves = torch.cat([past, candidates, candidates.new_zeros(count, 1, candidates.shape[-1])], dim=1)
        predicted = model(window, moves, extrap_start=context)[:, context:]
        return cost(predicted)

    return costs


def simulator_costs(simulator: Simulator, cost: Callable[[Tensor], Tensor]) -> Costs:
    """Costs from the world itself: each candidate played in the simulator, which is then restored."""

    def costs(candidates: Tensor) -> Tensor:
        result = []
        for sequence in candidates:
            saved = simulator.save()
            seen = []
            for action in sequence:
                simulator.act(action)
                seen.append(simulator.observe())
            simulator.restore(saved)
            result.append(cost(torch.stack(seen)[None])[0])
        return torch.stack(result)

    return costs


class CEM:
    """`plan` returns the best sequence; `tied` says whether its last call scored every candidate of
    every iteration the same (a model that ignores the action): the plan is then its first draw."""

    def __init__(self, samples: int, iterations: int, elites: int, smoothing: float = 0.1):
        if not 1 <= elites <= samples:
            raise ValueError(f"plan.elites={elites}: use 1 to plan.samples={samples}")
        self.samples, self.iterations, self.elites, self.smoothing = samples, iterations, elites, smoothing
        self.tied = False

    def plan(self, costs: Costs, space: ActionSpace, steps: int, generator: np.random.Generator) -> Tensor:
        """The best sequence found, [steps, A]."""
        if space.kind == "discrete":
            probs = np.full((steps, space.dim), 1.0 / space.dim)
        else:
            mean, std = np.zeros((steps, space.dim)), np.full((steps, space.dim), 0.5)
        best, best_cost, self.tied = None, float("inf"), True
        for _ in range(self.iterations):
            if space.kind == "discrete":
                draws = (probs.cumsum(-1)[None] > generator.random((self.samples, steps, 1))).argmax(-1)
                candidates = torch.from_numpy(np.eye(space.dim, dtype=np.float32)[draws])
            else:
                candidates = torch.from_numpy(np.clip(generator.normal(mean, std, (self.samples, steps, space.dim)), -1, 1).astype(np.float32))
            scores = costs(candidates)
            self.tied = self.tied and bool((scores == scores[0]).all())
            order = torch.argsort(scores, stable=True)[: self.elites]
            if scores[order[0]] < best_cost:
                best, best_cost = candidates[order[0]], float(scores[order[0]])
            elite = candidates[order].numpy()
            if space.kind == "discrete":  # smoothing keeps every action possible in the next round
                probs = (1 - self.smoothing) * elite.mean(0) + self.smoothing / space.dim
            else:
                mean, std = elite.mean(0), np.maximum(elite.std(0), 0.05)
        return best
