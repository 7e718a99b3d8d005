"""The bfloat16 update's machinery in trainer/nets.py and trainer/perf.py: weight copies refreshed after every
optimiser step (checked by hand, and at every forward of real updates against the parameters' own cast), the batched
bfloat16 ensemble by hand and against the module under autocast, the whole update against the path that casts in
every forward, and the update's element-wise work and small products on one thread, its large products on all."""

import pytest
import torch

import trainer.nets
from trainer.nets import EnsembleMLP, WeightCopies, ensemble_relu_mlp, layer_copies, onednn_available
from trainer.perf import in_parallel, products_in_parallel
from trainer.sac import SAC, SACConfig

from .test_sac import tiny_batch

needs_onednn_bf16 = pytest.mark.skipif(
    not onednn_available(torch.bfloat16), reason="oneDNN runs no bfloat16 products on this CPU"
)


def _threads(n: int):
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def one_thread():
    yield from _threads(1)


@pytest.fixture
def two_threads():
    yield from _threads(2)


# ---- WeightCopies


def test_weight_copies_follow_invalidation_and_in_place_edits():
    # bfloat16 keeps 8 significant bits: near 1 its spacing is 2^-7, so 1 + 2^-9 rounds to 1 (near 2: 2^-6, so
    # 2 + 2^-9 rounds to 2); 3, -0.5, 2.5 and -0.75 are exact.
    w = torch.nn.Parameter(torch.tensor([1.0 + 2**-9, 3.0, -0.5]))
    opt = torch.optim.Adam([w], lr=0.5, fused=True)
    copies = WeightCopies([w], torch.bfloat16)
    (c,) = copies.get()
    assert c.dtype == torch.bfloat16 and c.tolist() == [1.0, 3.0, -0.5]
    assert copies.get()[0] is c and copies.refreshes == 1  # no change, no new copy
    w.grad = torch.tensor([-1.0, 0.5, 0.25])
    opt.step()  # Adam's first step moves each weight by lr against its gradient's sign: [1.5 + 2^-9, 2.5, -1]
    assert copies.get()[0].tolist() == [1.0, 3.0, -0.5]  # fused Adam moved no version counter: stale...
    copies.invalidate()  # ...until the stepper says so
    assert copies.get()[0].tolist() == [1.5, 2.5, -1.0] and copies.refreshes == 2
    with torch.no_grad():
        w.copy_(torch.tensor([2.0 + 2**-9, 5.0, 6.0]))  # an edit outside any optimiser (load_state_dict does this)
    assert copies.get()[0].tolist() == [2.0, 5.0, 6.0] and copies.refreshes == 3
    assert copies.get()[0] is c  # refreshed in place: the same tensors throughout


@needs_onednn_bf16
def test_every_forward_of_the_bfloat16_update_reads_copies_equal_to_the_parameters_cast(monkeypatch):
    """At every call of the oneDNN actor and the batched critics during real updates (both optimiser steps, the
    target's EMA, a critic reset in between), the copies handed in equal the parameters' bfloat16 cast at that moment.
    A refresh missed after any step would hand in the weights before it."""
    seen: list[str] = []

    def checking(real, name: str, copies_at: int):
        def call(*args):
            copies, params = args[copies_at], args[copies_at + 1 :]
            assert copies is not None and len(copies) == len(params)
            for c, p in zip(copies, params, strict=True):
                assert torch.equal(c, p.detach().to(torch.bfloat16))
            seen.append(name)
            return real(*args)

        return call

    monkeypatch.setattr(trainer.nets._ReluMLP, "apply", checking(trainer.nets._ReluMLP.apply, "actor", 3))
    monkeypatch.setattr(
        trainer.nets._BatchedReluMLP, "apply", checking(trainer.nets._BatchedReluMLP.apply, "critic", 1)
    )
    torch.manual_seed(0)
    agent = SAC(5, 2, SACConfig(hidden=16, depth=2, precision="bfloat16", lr=3e-2))
    assert agent._copies
    for step in range(5):
        if step == 3:
            agent.reset_critic()
        agent.update(tiny_batch())
    assert seen == ["actor", "critic", "critic", "actor", "critic"] * 5


@needs_onednn_bf16
def test_a_deep_copy_of_the_agent_keeps_its_own_weight_copies():
    """The copies hold the parameters themselves, so a deep copy's copies follow the deep copy's weights: two agents
    from one state, updated alike, stay equal however their updates interleave."""
    import copy

    torch.manual_seed(0)
    a = SAC(5, 2, SACConfig(hidden=16, depth=2, precision="bfloat16", lr=3e-2))
    a.update(tiny_batch())
    b = copy.deepcopy(a)
    assert b._critic_w is not None and b._critic_w.params[0] is b.critic.hidden[0].weight
    for step in range(3):
        torch.manual_seed(step)
        got_a = a.update(tiny_batch())
        torch.manual_seed(step)
        assert b.update(tiny_batch()) == got_a


# ---- the batched bfloat16 ensemble


@needs_onednn_bf16
def test_batched_ensemble_by_hand():
    # Member 1: x = [1, -1]; z = W0 x + b0 = [1 - 2 + 0.5, 3 - 1 - 1] = [-0.5, 1]; h = relu(z) = [0, 1];
    # q = W1 h + b1 = -3 + 0.25 = -2.75 (member 0: the negative head, 2.75). Every number is exact in bfloat16.
    # Backward of q_1: dW1 = h, db1 = 1, dh = W1 = [2, -3], dz = dh * (z > 0) = [0, -3], dW0 = x dz^T (as [in, out]),
    # db0 = dz, dx = W0^T dz = [-9, -3].
    net = EnsembleMLP(2, 2, 1, hidden=2, depth=1)
    with torch.no_grad():
        net.hidden[0].weight.copy_(torch.tensor([[1.0, 3.0], [2.0, 1.0]]).expand(2, 2, 2))  # [in, out]
        net.hidden[0].bias.copy_(torch.tensor([[0.5, -1.0]]).expand(2, 1, 2))
        net.head.weight.copy_(torch.tensor([[[-2.0], [3.0]], [[2.0], [-3.0]]]))
        net.head.bias.copy_(torch.tensor([[[-0.25]], [[0.25]]]))
    copies = layer_copies([*net.hidden, net.head], torch.bfloat16)
    x = torch.tensor([[1.0, -1.0]], requires_grad=True)
    q = ensemble_relu_mlp(x, net, copies)
    assert q.dtype == torch.bfloat16 and q.tolist() == [[[2.75]], [[-2.75]]]
    q[1].float().sum().backward()
    assert net.hidden[0].weight.grad.tolist() == [[[0.0, 0.0], [0.0, 0.0]], [[0.0, -3.0], [0.0, 3.0]]]
    assert net.hidden[0].bias.grad.tolist() == [[[0.0, 0.0]], [[0.0, -3.0]]]
    assert net.head.weight.grad.tolist() == [[[0.0], [0.0]], [[0.0], [1.0]]]
    assert net.head.bias.grad.tolist() == [[[0.0]], [[1.0]]]
    assert all(p.grad.dtype == torch.float32 for p in net.parameters())
    assert x.grad.tolist() == [[-9.0, -3.0]]


@needs_onednn_bf16
@pytest.mark.parametrize("shared", [True, False])
def test_batched_ensemble_equals_the_module_under_autocast(shared, one_thread):
    """The same products, sums and masks as autocast's forward and autograd's backward, so the same numbers to the
    last bit; on one thread (as the tests of the whole update) the kernels are the same too."""
    torch.manual_seed(0)
    net = EnsembleMLP(2, 9, 1, hidden=24, depth=3)
    x = (torch.randn(40, 9) if shared else torch.randn(2, 40, 9)).requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ref = net(x)[0]
    ref.float().square().sum().backward()
    want = [x.grad.clone(), *(p.grad.clone() for p in net.parameters())]
    net.zero_grad(set_to_none=True)
    x.grad = None
    out = ensemble_relu_mlp(x, net, layer_copies([*net.hidden, net.head], torch.bfloat16))
    out.float().square().sum().backward()
    assert out.dtype == ref.dtype == torch.bfloat16
    assert torch.equal(out, ref)
    for got, exp in zip([x.grad, *(p.grad for p in net.parameters())], want, strict=True):
        assert got.dtype == exp.dtype
        assert torch.equal(got, exp)
    assert torch.equal(ensemble_relu_mlp(x, net, layer_copies([*net.hidden, net.head], torch.bfloat16)), out)


@needs_onednn_bf16
def test_batched_ensemble_with_detached_parameters_gives_the_weights_no_gradient():
    """The actor's step reads the critics with detach_params: the input gets its gradient, no weight or bias does."""
    torch.manual_seed(0)
    net = EnsembleMLP(2, 5, 1, hidden=8, depth=2)
    x = torch.randn(6, 5, requires_grad=True)
    out = ensemble_relu_mlp(x, net, layer_copies([*net.hidden, net.head], torch.bfloat16), detach_params=True)
    out.float().sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    assert all(p.grad is None for p in net.parameters())


@needs_onednn_bf16
def test_bfloat16_update_equals_the_path_that_casts_in_every_forward():
    """Weight copies and the batched critics change no number: updates with them against the previous path (the
    actor's weights cast in each relu_mlp call, the critics as modules under autocast), on one thread so both run the
    same kernels; losses and every parameter bit-identical after several updates, target EMA included."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        fast = SAC(5, 2, SACConfig(hidden=16, depth=2, precision="bfloat16", lr=3e-2))
        torch.manual_seed(0)
        ref = SAC(5, 2, SACConfig(hidden=16, depth=2, precision="bfloat16", lr=3e-2))
        ref._copies, ref._actor_w, ref._critic_w, ref._target_w = False, None, None, None
        for step in range(4):
            torch.manual_seed(10 + step)
            got = fast.update(tiny_batch())
            torch.manual_seed(10 + step)
            want = ref.update(tiny_batch())
            assert got == want
    finally:
        torch.set_num_threads(before)
    for name in ("actor", "critic", "critic_target"):
        for p, q in zip(getattr(fast, name).parameters(), getattr(ref, name).parameters(), strict=True):
            assert torch.equal(p, q)
    assert fast._critic_w is not None and fast._critic_w.refreshes == 1 + 4  # the first use, then once a step


# ---- one thread for element-wise work, all threads for products


def test_products_in_parallel_gives_products_the_threads_and_everything_else_one(two_threads):
    seen: list[int] = []

    def product() -> int:
        seen.append(torch.get_num_threads())
        return 7

    with products_in_parallel():
        assert torch.get_num_threads() == 1
        assert in_parallel(product) == 7
        assert torch.get_num_threads() == 1
        with products_in_parallel():  # nested: no change
            assert torch.get_num_threads() == 1 and in_parallel(product) == 7
    assert torch.get_num_threads() == 2
    assert in_parallel(product) == 7  # outside: a plain call
    assert seen == [2, 2, 2]
    with pytest.raises(ZeroDivisionError), products_in_parallel():
        in_parallel(lambda: 1 / 0)
    assert torch.get_num_threads() == 2  # restored after an error
    torch.set_num_threads(1)
    with products_in_parallel():  # one thread already: nothing to split
        assert in_parallel(product) == 7
    assert seen == [2, 2, 2, 1] and torch.get_num_threads() == 1


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_the_update_runs_its_large_products_on_all_threads_and_the_rest_on_one(two_threads, monkeypatch, precision):
    """On the oneDNN path, in both precisions: products of sizes all >= PARALLEL_MIN_SIZE on both threads, smaller
    ones (input layer, heads) and everything else (here: the policy's sampling around the actor's net) on one; the
    thread count is back after the update."""
    import trainer.sac

    dtype = torch.bfloat16 if precision == "bfloat16" else torch.float32
    if not onednn_available(dtype):
        pytest.skip(f"oneDNN runs no {precision} products on this CPU")

    products: dict[bool, set[int]] = {True: set(), False: set()}  # large? -> thread counts the products ran with
    real_product = trainer.nets._product

    def product(m, k, n, fn, *args):
        def run(*a):
            products[min(m, k, n) >= trainer.nets.PARALLEL_MIN_SIZE].add(torch.get_num_threads())
            return fn(*a)

        return real_product(m, k, n, run, *args)

    rest: list[int] = []
    real_sample = trainer.sac.Actor.sample

    def sample(self, *args):
        rest.append(torch.get_num_threads())
        return real_sample(self, *args)

    monkeypatch.setattr(trainer.nets, "_product", product)
    monkeypatch.setattr(trainer.sac.Actor, "sample", sample)
    size = trainer.nets.PARALLEL_MIN_SIZE
    agent = SAC(5, 2, SACConfig(hidden=size, depth=2, precision=precision))
    agent.update(tiny_batch(n=size))
    assert products == {True: {2}, False: {1}}
    assert rest == [1, 1] and torch.get_num_threads() == 2
