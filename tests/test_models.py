"""Models: time alignment, AFA-PredNet against the authors' bugs, PredNet equivalence, bad input."""

from __future__ import annotations

import pytest
import torch

from models.afa_prednet import AFAPredNet
from models.concat_prednet import ConcatPredNet
from models.convlstm import ConvLSTMPredictor
from models.copylast import CopyLast
from models.predrnn import PredRNNv2, sampling_probabilities
from models.prednet import PredNet
from models.simvp import SimVP
from bench.run.figures import unit_outputs
from bench.run.task import PredictionTask, objective

B, T, C, H, W, A = 3, 6, 1, 8, 12, 2


def film_on(model: SimVP) -> SimVP:
    """simvp_action with its FiLM weights drawn at random: they start at zero (the model starts as
    SimVP), so a freshly built one would ignore the action until trained."""
    for linear in model.film:
        torch.nn.init.normal_(linear.weight, std=0.5)
    return model


def make(name: str, **kwargs):
    """A small model of each kind, in eval mode: SimVP's BatchNorm pools the batch in training
    (as the reference's does), which no test of time alignment can hold a model to."""
    sizes = {"stack_sizes": [C, 4], "r_stack_sizes": [4, 4], "height": H, "width": W}
    recurrent = {"channels": C, "hidden_sizes": [4, 4], "kernel_size": 3, "height": H, "width": W}
    simvp = {"channels": C, "window": 3, "hid_S": 4, "hid_T": 8, "N_T": 2, "height": H, "width": W}
    return {
        "prednet": lambda: PredNet(**sizes, **kwargs),
        "afa": lambda: AFAPredNet(num_gu=3, action_dim=A, **sizes, **kwargs),
        "concat": lambda: ConcatPredNet(action_dim=A, **sizes, **kwargs),
        "convlstm": lambda: ConvLSTMPredictor(channels=C, hidden_sizes=[4, 4], height=H, width=W, **kwargs),
        "convlstm_concat": lambda: ConvLSTMPredictor(channels=C, hidden_sizes=[4, 4], action="concat", action_dim=A, height=H, width=W),
        "predrnn": lambda: PredRNNv2(**recurrent, **kwargs),
        "predrnn_action": lambda: PredRNNv2(**recurrent, action="multiply", action_dim=A, **kwargs),
        "simvp": lambda: SimVP(**simvp, **kwargs),
        "simvp_action": lambda: film_on(SimVP(**simvp, action="film", action_dim=A, **kwargs)),
        "copylast": lambda: CopyLast(),
    }[name]().eval()


def inputs(seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(B, T, C, H, W, generator=generator), torch.rand(B, T, A, generator=generator)


MODELS = ["prednet", "afa", "concat", "convlstm", "convlstm_concat", "predrnn", "predrnn_action", "simvp", "simvp_action", "copylast"]


@pytest.mark.parametrize("name", MODELS)
def test_shape_and_range(name):
    frames, actions = inputs()
    predictions = make(name)(frames, actions)
    assert predictions.shape == frames.shape
    assert predictions.min() >= 0 and predictions.max() <= 1


@pytest.mark.parametrize("name", MODELS)
def test_the_units_figure_is_drawn_for_the_prednet_family_only(name):
    """frames/units.png (every run logs it) shows generative units: a figure for the PredNet
    family, None for a model without units, and never a crash on a model whose `run` differs."""
    frames, actions = inputs()
    figure = unit_outputs(make(name), {"frames": frames[0], "actions": actions[0]}, step=3)
    assert (figure is not None) == (name in ("prednet", "afa", "concat"))


@pytest.mark.parametrize("name", MODELS)
def test_prediction_never_sees_its_own_frame(name):
    """x̂_t may use x_0..x_{t-1} and a_0..a_{t-1}, never x_t or a_t (SPEC time alignment)."""
    torch.manual_seed(0)
    model = make(name)
    frames, actions = inputs()
    reference = model(frames, actions)
    t = 3
    changed_frames, changed_actions = frames.clone(), actions.clone()
    changed_frames[:, t:] = torch.rand_like(frames[:, t:])
    changed_actions[:, t:] = torch.rand_like(actions[:, t:])
    changed = model(changed_frames, changed_actions)
    torch.testing.assert_close(changed[:, : t + 1], reference[:, : t + 1], rtol=0, atol=0)
    assert not torch.equal(changed[:, t + 1 :], reference[:, t + 1 :])


@pytest.mark.parametrize("name", ["afa", "concat", "convlstm_concat", "predrnn_action", "simvp_action"])
def test_action_conditioned_models_use_the_previous_action(name):
    torch.manual_seed(0)
    model = make(name)
    frames, actions = inputs()
    reference = model(frames, actions)
    changed_actions = actions.clone()
    changed_actions[:, 2] += 1.0  # a_2 acts on x̂_3 first
    changed = model(frames, changed_actions)
    torch.testing.assert_close(changed[:, :3], reference[:, :3], rtol=0, atol=0)
    assert (changed[:, 3] - reference[:, 3]).abs().max() > 0


# Every closed loop a model has: the PredNet family's two modes, the others' one.
CLOSED_LOOP_CASES = [("prednet", "lotter"), ("prednet", "zero_error"), ("afa", "lotter"), ("afa", "zero_error"), ("concat", "lotter"), ("convlstm", None),
                    ("predrnn", None), ("predrnn_action", None), ("simvp", None), ("simvp_action", None), ("copylast", None)]


def closed_loop_case(name, mode):
    """(model, frames, actions, context, its closed-loop predictions) for one case."""
    torch.manual_seed(0)
    model = make(name, **({"closed_loop": mode} if mode else {}))
    frames, actions = inputs()
    return model, frames, actions, 2, model(frames, actions, extrap_start=2)


@pytest.mark.parametrize("name, mode", CLOSED_LOOP_CASES)
def test_closed_loop_ignores_frames_after_the_context(name, mode):
    model, frames, actions, context, reference = closed_loop_case(name, mode)
    changed = frames.clone()
    changed[:, context:] = torch.rand_like(frames[:, context:])
    torch.testing.assert_close(model(changed, actions, extrap_start=context), reference, rtol=0, atol=0)


@pytest.mark.parametrize("name, mode", CLOSED_LOOP_CASES)
def test_closed_loop_uses_the_last_context_frame(name, mode):
    """The other side of the test above: x_{context-1} is a true frame the closed loop is given, so
    changing it changes every prediction from x̂_context on (a loop that starts a step early, and
    so never reads x_{context-1}, fails here), and none before it (x̂_t never sees x_t)."""
    model, frames, actions, context, reference = closed_loop_case(name, mode)
    changed = frames.clone()
    changed[:, context - 1] = 1.0 - frames[:, context - 1]
    predictions = model(changed, actions, extrap_start=context)
    torch.testing.assert_close(predictions[:, :context], reference[:, :context], rtol=0, atol=0)
    unchanged = [t for t in range(context, T) if torch.equal(predictions[:, t], reference[:, t])]
    assert not unchanged, f"x_{context - 1} was changed, yet the closed-loop predictions at t = {unchanged} are not"


@pytest.mark.parametrize("mode, fed", [("lotter", -1), ("zero_error", 0)])
def test_closed_loop_modes_feed_the_prediction_they_name(mode, fed):
    """lotter (coxlab/prednet): x̂_{t-1} is treated as the actual x_t; zero_error: x̂_t is. Feeding
    those frames in open loop must give the same predictions, and only zero_error zeroes E_0."""
    torch.manual_seed(0)
    model = make("afa")
    frames, actions = inputs()
    context = 2
    closed, errors, _ = model.run(frames, actions, extrap_start=context, closed_loop=mode)
    fed_frames = frames.clone()
    for t in range(context, T):
        fed_frames[:, t] = closed[:, t + fed].detach()
    open_loop, _, _ = model.run(fed_frames, actions)
    torch.testing.assert_close(open_loop, closed, rtol=0, atol=1e-6)
    layer0 = errors[:, context:, 0]
    assert (layer0 == 0).all() if mode == "zero_error" else (layer0 > 0).all()
    assert model.closed_loop == "zero_error"  # the default (docs/evaluation.md: Closed loop)


@pytest.mark.parametrize("name", ["convlstm", "predrnn", "predrnn_action", "simvp", "simvp_action"])
def test_the_closed_loop_is_the_open_loop_fed_its_own_predictions(name):
    """Models with one closed loop: from extrap_start on, x̂_t stands in for x_t. Feeding those
    predictions as frames in open loop gives the same predictions (SimVP predicts the open steps in
    one batched pass and the closed ones one at a time: both paths must agree)."""
    model, frames, actions, context, closed = closed_loop_case(name, None)
    fed = frames.clone()
    fed[:, context:] = closed[:, context:].detach()
    torch.testing.assert_close(model(fed, actions), closed, rtol=0, atol=1e-6)


def test_simvp_reads_a_window_of_its_length():
    """x̂_t reads x_{t-k}..x_{t-1}: changing x_1 changes x̂_2..x̂_{1+k} and nothing after."""
    model, (frames, actions) = make("simvp"), inputs()
    k = model.window
    changed = frames.clone()
    changed[:, 1] = 1.0 - frames[:, 1]
    moved = (model(changed, actions) - model(frames, actions)).abs().amax(dim=(0, 2, 3, 4))
    assert (moved[2 : 2 + k] > 0).all() and (moved[: 2] == 0).all() and (moved[2 + k :] == 0).all(), moved


def test_predrnn_memory_zigzags():
    """M flows up the stack within a step, then from the top cell at t-1 to the bottom cell at t."""
    torch.manual_seed(0)
    model, (frames, actions) = make("predrnn"), inputs()
    seen = {layer: [] for layer in range(len(model.cells))}  # (M in, M out) per step
    for layer, cell in enumerate(model.cells):
        cell.register_forward_hook(lambda module, args, out, layer=layer: seen[layer].append((args[3], out[2])))
    model(frames, actions)
    top = len(model.cells) - 1
    for t in range(1, T):
        assert seen[0][t][0] is seen[top][t - 1][1]
        assert seen[1][t][0] is seen[0][t][1]
    assert (seen[top][T - 1][1] != 0).any()


def test_predrnn_loss_adds_the_decoupling_term():
    """decouple = mean over steps t >= 1, layers, samples and channels of |cos(adapter(ΔC), adapter(ΔM))|,
    each channel's map one vector; the loss is the pixel MSE plus decouple_beta times it."""
    torch.manual_seed(0)
    model, (frames, actions) = make("predrnn"), inputs()
    deltas = []
    for cell in model.cells:
        cell.register_forward_hook(lambda module, args, out: deltas.append(out[3:]))
    predictions, decouple = model.run(frames, actions)
    cosines = [torch.cosine_similarity(model.adapter(dc).flatten(2), model.adapter(dm).flatten(2), dim=2).abs().mean() for dc, dm in deltas[len(model.cells) :]]
    torch.testing.assert_close(decouple, torch.stack(cosines).mean())
    assert 0 < decouple < 1
    loss, _ = model.loss(frames, actions)
    torch.testing.assert_close(loss, torch.nn.functional.mse_loss(predictions[:, 1:], frames[:, 1:]) + model.decouple_beta * decouple)
    decouple.backward()
    assert model.adapter.weight.grad.abs().sum() > 0  # the adapter learns from the decoupling term only


def test_predrnn_reverse_scheduled_sampling():
    """The authors' schedule, in training only: r_eta (true context frames) rises from 0.5 to 1 and
    eta (true frames past the context) falls from 0.5 to 0; at its end, training sees what
    evaluation sees (teacher-forced, or the closed loop past extrap_start)."""
    start, end, alpha = 500, 1000, 50
    assert sampling_probabilities(0, start, end, alpha) == sampling_probabilities(start - 1, start, end, alpha) == (0.5, 0.5)
    r_eta, eta = sampling_probabilities(start + alpha, start, end, alpha)
    assert r_eta == pytest.approx(1 - 0.5 / torch.e) and eta == pytest.approx(0.5 - 0.5 * alpha / (end - start))
    assert sampling_probabilities(end, start, end, alpha) == (1.0, 0.0)

    torch.manual_seed(0)
    model, (frames, actions) = make("predrnn", sampling=[start, end, alpha]), inputs()
    evaluated = [model.loss(frames, actions, extrap)[0] for extrap in (None, 2)]
    assert int(model.iteration) == 0  # evaluation does not advance the schedule
    model.train()
    early = model.loss(frames, actions)[0]  # iteration 0: half the inputs are the model's own predictions
    assert int(model.iteration) == 1 and not torch.allclose(early, evaluated[0])
    model.iteration.fill_(end)
    for extrap, want in zip((None, 2), evaluated):
        torch.testing.assert_close(model.loss(frames, actions, extrap)[0], want)
    assert int(model.state_dict()["iteration"]) == end + 2  # saved with the checkpoint: a resumed run goes on


def test_closed_loop_training_objective():
    """train.extrap_start: from extrap_from_epoch on, training predicts with own predictions fed back,
    scored against the true frames; before it, the one-step objective."""
    torch.manual_seed(0)
    frames, actions = inputs()
    batch = {"frames": frames, "actions": actions}
    for name in ("afa", "convlstm"):
        model = make(name)
        one_step = PredictionTask(model, None, None).objective(batch)[0]
        closed = PredictionTask(model, None, None, extrap_start=2, extrap_from_epoch=0).training_step(batch, 0)  # epoch 0
        later = PredictionTask(model, None, None, extrap_start=2, extrap_from_epoch=1).training_step(batch, 0)
        predictions = model(frames, actions, extrap_start=2)
        pixel = (predictions[:, 1:] - frames[:, 1:]).pow(2).mean()
        torch.testing.assert_close(closed, 0.5 * pixel if name == "afa" else pixel)  # PredNet's loss keeps E_0's scale
        torch.testing.assert_close(later, one_step)
        assert not torch.allclose(closed, one_step)


def test_gate_blocks_are_initialised_alike_for_any_unit_count():
    """Each gate-and-unit block of the fused ConvLSTM convolution is initialised as its own Keras
    convolution: Xavier-uniform over (in + R) x k x k, whatever the number of units."""
    spreads = {}
    for units in (1, 8):
        torch.manual_seed(0)
        model = AFAPredNet(num_gu=units, action_dim=A, stack_sizes=[1, 16], r_stack_sizes=[16, 16], height=H, width=W)
        for layer, cell in enumerate(model.cells):
            out_channels, in_channels, k, _ = cell.weight.shape
            r = model.r_stack_sizes[layer]
            bound = (6 / ((in_channels + r) * k * k)) ** 0.5
            blocks = cell.weight.detach().reshape(out_channels // r, -1)
            assert blocks.shape[0] == 4 * units
            assert (blocks.abs().amax(dim=1) <= bound).all() and (blocks.abs().amax(dim=1) > 0.95 * bound).all()
            spreads[units, layer] = blocks.std(dim=1) / bound
    for layer in range(2):
        torch.testing.assert_close(spreads[8, layer].mean(), spreads[1, layer].mean(), rtol=0.03, atol=0)


def test_afa_with_one_unit_weighted_one_is_prednet():
    """num_gu = 1 and the unit weight fixed at 1: exactly PredNet with the same weights."""
    torch.manual_seed(0)
    prednet = make("prednet", layer_loss_weights=[1.0, 0.1])
    afa = AFAPredNet(num_gu=1, action_dim=A, stack_sizes=[C, 4], r_stack_sizes=[4, 4], layer_loss_weights=[1.0, 0.1], height=H, width=W)
    missing, unexpected = afa.load_state_dict(prednet.state_dict(), strict=False)
    assert not unexpected and all(key.startswith("mlps.") for key in missing)
    afa.unit_weights = lambda layer, action: action.new_ones(action.shape[0], 1)
    frames, actions = inputs()
    torch.testing.assert_close(afa(frames, actions), prednet(frames, actions), rtol=0, atol=0)
    torch.testing.assert_close(afa.loss(frames, actions)[0], prednet.loss(frames, actions)[0], rtol=0, atol=0)


def test_afa_mlp_is_trained():
    """The authors' code rebuilt the MLP in every forward call, so it never learned."""
    torch.manual_seed(0)
    model = make("afa")
    before = [p.detach().clone() for p in model.mlps.parameters()]
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    frames, actions = inputs()
    for _ in range(3):
        loss, _ = model.loss(frames, actions)
        optimizer.zero_grad()
        loss.backward()
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.mlps.parameters())
        optimizer.step()
    assert all(not torch.equal(a, b) for a, b in zip(before, model.mlps.parameters()))


def test_afa_mlp_is_built_once_and_weights_follow_the_action():
    """One MLP object serves every forward call (the authors' was rebuilt per call), and the unit
    weights it gives change with the action."""
    torch.manual_seed(0)
    model = make("afa")
    seen = []
    handles = [mlp.register_forward_hook(lambda module, args, out: seen.append(id(module))) for mlp in model.mlps]
    frames, actions = inputs()
    model(frames, actions)
    first = set(seen)
    model(frames, actions)
    assert set(seen) == first == {id(mlp) for mlp in model.mlps}  # the same modules, both calls
    for handle in handles:
        handle.remove()
    right, down = torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, 1.0]])
    assert not torch.allclose(model.unit_weights(0, right), model.unit_weights(0, down))


def test_afa_units_have_separate_states():
    """Each unit's cell state comes from its own weights (the authors' units were chained)."""
    torch.manual_seed(0)
    model = make("afa")
    frames, actions = inputs()
    _, _, states = model.run(frames, actions)
    r = model.r_stack_sizes[0]
    units = model.num_units
    with torch.no_grad():  # perturb only unit 0's gate weights in layer 0
        for gate in range(4):
            start = gate * units * r
            model.cells[0].weight[start : start + r] += 1.0
    _, _, perturbed = model.run(frames, actions)
    # [B, units, R, H, W] at t = 1, the first step with an input (E^0); R^0 = 0 feeds no mix yet.
    first_c, perturbed_c = states[1]["c"][0], perturbed[1]["c"][0]
    assert not torch.equal(first_c[:, 0], perturbed_c[:, 0])
    torch.testing.assert_close(first_c[:, 1:], perturbed_c[:, 1:], rtol=0, atol=0)
    assert not torch.equal(first_c[:, 1], first_c[:, 2])  # and the units differ from each other


def test_prednet_step_follows_the_equations():
    """Two steps of a one-layer PredNet (1 channel, 4 x 4 frames, R = 2, 3 x 3 kernels) with hand-set
    weights against the equations written out here with plain torch ops (coxlab/prednet):

        gates = Conv([E^{t-1}; R^{t-1}])           i, f, o = hard_sigmoid, g = tanh
        c^t = f c^{t-1} + i g,   R^t = o tanh(c^t)
        Â^t = min(ReLU(Conv(R^t)), pixel_max),     E^t = [ReLU(x_t - Â^t); ReLU(Â^t - x_t)]

    with zero initial E, R, c. Every kernel is constant over its 3 x 3 taps (one value per output
    and input channel), so a convolution is a weighted sum of 3 x 3 box sums under zero padding,
    which are 4, 6 or 9 pixels wide at a corner, an edge or inside the frame. The weights are set in
    the fused layout of `PredNet.cells`: output channel gate * R + r, gates in the order i, f, o, g;
    input channels E+, E-, R_0, R_1."""
    pixel_max = 1.0
    model = PredNet(stack_sizes=[1], r_stack_sizes=[2], height=4, width=4, pixel_max=pixel_max)
    # W[gate, r, input channel], gates i, f, o, g; inputs E+, E-, R_0, R_1
    W = torch.tensor(
        [
            [[0.3, -0.2, 0.1, 0.4], [-0.1, 0.2, 0.3, -0.3]],  # i
            [[0.2, 0.1, -0.2, 0.1], [0.1, -0.3, 0.2, 0.2]],  # f
            [[-0.2, 0.3, 0.1, -0.1], [0.2, 0.1, -0.1, 0.3]],  # o
            [[0.4, -0.4, 0.2, 0.1], [-0.3, 0.5, -0.2, 0.2]],  # g
        ]
    )
    b = torch.tensor([[1.0, 0.5], [0.5, -0.5], [1.5, 1.0], [2.0, -1.0]])  # b[gate, r]
    Wa, ba = torch.tensor([0.5, -0.2]), -1.5  # Â = Wa_0 * box(R_0) + Wa_1 * box(R_1) + ba
    with torch.no_grad():
        model.cells[0].weight.copy_(W.reshape(8, 4)[:, :, None, None].expand(8, 4, 3, 3))
        model.cells[0].bias.copy_(b.reshape(8))
        model.ahat_convs[0].weight.copy_(Wa.reshape(1, 2, 1, 1).expand(1, 2, 3, 3))
        model.ahat_convs[0].bias.fill_(ba)
    frames = torch.tensor(
        [
            [[0.0, 0.2, 0.9, 0.0], [0.5, 1.0, 0.0, 0.3], [0.0, 0.0, 0.7, 0.1], [0.4, 0.0, 0.0, 0.6]],
            [[0.1, 0.0, 0.0, 0.8], [0.0, 0.6, 1.0, 0.0], [0.3, 0.0, 0.0, 0.2], [0.0, 0.9, 0.4, 0.0]],
        ]
    )  # x_0, x_1: [T, H, W]

    def box(x):  # [H, W] -> the 3 x 3 neighbourhood sum, zero outside the frame
        padded = torch.zeros(6, 6)
        padded[1:5, 1:5] = x
        return sum(padded[i : i + 4, j : j + 4] for i in range(3) for j in range(3))

    def hard_sigmoid(x):  # Keras: clip(0.2 x + 0.5, 0, 1)
        return torch.clamp(0.2 * x + 0.5, 0.0, 1.0)

    E, R, c = [torch.zeros(4, 4)] * 2, [torch.zeros(4, 4)] * 2, [torch.zeros(4, 4)] * 2
    expected, pre_activations = [], []
    for t in range(2):
        inputs = E + R  # the cell reads E^{t-1} and R^{t-1}
        gates = [[sum(W[k, r, n] * box(inputs[n]) for n in range(4)) + b[k, r] for r in range(2)] for k in range(4)]
        i, f, o = ([hard_sigmoid(gates[k][r]) for r in range(2)] for k in range(3))
        g = [torch.tanh(gates[3][r]) for r in range(2)]
        c = [f[r] * c[r] + i[r] * g[r] for r in range(2)]
        R = [o[r] * torch.tanh(c[r]) for r in range(2)]
        pre = Wa[0] * box(R[0]) + Wa[1] * box(R[1]) + ba
        A_hat = torch.clamp(torch.relu(pre), max=pixel_max)
        E = [torch.relu(frames[t] - A_hat), torch.relu(A_hat - frames[t])]
        expected.append({"prediction": A_hat, "R": torch.stack(R), "c": torch.stack(c), "E": torch.stack(E)})
        pre_activations.append(pre)
    pre = torch.stack(pre_activations)
    assert (pre < 0).any() and (pre > pixel_max).any() and ((pre > 0) & (pre < pixel_max)).any()  # ReLU, clip and neither all met
    assert (expected[1]["E"][0] > 0).any() and (expected[1]["E"][1] > 0).any()  # both halves of E^1 are used

    state = model.initial_state(1, 4, 4, frames)
    no_action = torch.zeros(1, 0)
    for t in range(2):
        prediction, state, errors = model.step(frames[t][None, None], no_action, state)
        want = expected[t]
        torch.testing.assert_close(prediction, want["prediction"][None, None], msg=lambda m: f"x̂_{t}: {m}")
        torch.testing.assert_close(state["R"][0], want["R"][None], msg=lambda m: f"R^{t}: {m}")
        torch.testing.assert_close(state["c"][0], want["c"][None, None], msg=lambda m: f"c^{t}: {m}")
        torch.testing.assert_close(state["E"][0], want["E"][None], msg=lambda m: f"E^{t}: {m}")
        torch.testing.assert_close(errors[0], want["E"].pow(2).mean()[None], msg=lambda m: f"layer error at t={t}: {m}")
    predictions = model(frames[None, :, None], torch.zeros(1, 2, 0))  # the same through forward()
    torch.testing.assert_close(predictions[0, :, 0], torch.stack([want["prediction"] for want in expected]))


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda: AFAPredNet(num_gu=0, action_dim=A), "num_gu=0"),
        (lambda: AFAPredNet(mlp_hidden=0, action_dim=A), "mlp_hidden=0"),
        (lambda: AFAPredNet(gate="tanh", action_dim=A), "gate='tanh'"),
        (lambda: PredNet(stack_sizes=[1, 4, 8], r_stack_sizes=[4, 4, 8], height=6, width=12), "height=6"),
        (lambda: PredNet(stack_sizes=[1, 4], r_stack_sizes=[4, 4, 8]), "stack_sizes=[1, 4] and r_stack_sizes=[4, 4, 8]"),
        (lambda: ConvLSTMPredictor(action="film"), "action='film'"),
        (lambda: PredRNNv2(hidden_sizes=[8, 4]), "hidden_sizes=[8, 4]"),
        (lambda: PredRNNv2(action="multiply"), "action='multiply' needs a world with actions"),
        (lambda: PredRNNv2(sampling=[10, 5, 1]), "sampling=[10, 5, 1]"),
        (lambda: SimVP(hid_S=5), "hid_S=5"),
        (lambda: SimVP(N_S=4, height=6), "height=6"),
        (lambda: SimVP(action="concat"), "action='concat'"),
    ],
)
def test_bad_settings_name_the_key(build, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        build()


@pytest.mark.parametrize("name", MODELS)
def test_bf16_mixed_keeps_the_clip_the_mix_and_the_readout_in_fp32(name):
    """Under bf16-mixed (Lightning's torch.autocast(bfloat16)) the convolutions run in bf16, but the
    prediction is fp32 and in [0, 1] exactly (satlu in bf16 could land a pixel off the clip), and
    loss and predictions stay within bf16's rounding of fp32's; every gradient is finite."""
    torch.manual_seed(0)
    model = make(name)
    frames, actions = inputs()
    loss32, predictions32 = objective(model, frames, actions)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss16, predictions16 = objective(model, frames, actions)
    assert predictions16.dtype == torch.float32 and loss16.dtype == torch.float32
    assert predictions16.min() >= 0 and predictions16.max() <= 1
    torch.testing.assert_close(predictions16, predictions32, atol=0.03, rtol=0)
    assert abs(loss16.item() - loss32.item()) <= 0.03 * loss32.item()
    if name != "copylast":
        loss16.backward()
        assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_afa_unit_mix_is_fp32_under_bf16_mixed():
    """The weighted sum of the units (Eq. 5) is not left to autocast, which would run the einsum in bf16."""
    torch.manual_seed(0)
    model, action, units = make("afa"), torch.rand(B, A), torch.rand(B, 3, 4, H, W)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = model.mix_units(0, action, units)
    assert mixed.dtype == torch.float32
    torch.testing.assert_close(mixed, model.mix_units(0, action, units), atol=0.02, rtol=0)  # the MLP ran in bf16
