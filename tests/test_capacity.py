"""Hand-checked parameter / FLOP counts and latency bookkeeping of benchmark.capacity."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
nn = torch.nn

from benchmark.run.capacity import (  # noqa: E402  (after importorskip on purpose)
    Capacity,
    count_flops,
    count_parameters,
    measure_capacity,
    measure_latency,
)


def _seeded(seed: int = 0) -> "torch.Generator":
    # A local generator keeps the tests independent of torch's global random state.
    return torch.Generator().manual_seed(seed)


def test_linear_flops_exclude_bias() -> None:
    layer = nn.Linear(64, 32)
    x = torch.randn(1, 64, generator=_seeded())
    count = count_flops(lambda: layer(x))
    # FlopCounterMode counts addmm as 2*M*K*N and does not count the bias add.
    assert count.flops == 2 * 64 * 32
    assert count.macs == 64 * 32
    assert count.by_op == {"aten.addmm": 2 * 64 * 32}


def test_conv2d_flops() -> None:
    conv = nn.Conv2d(3, 8, kernel_size=3, padding=1)
    x = torch.randn(1, 3, 16, 16, generator=_seeded())
    count = count_flops(lambda: conv(x))
    # 2 * out_channels * H_out * W_out * (in_channels * kh * kw); bias not counted.
    assert count.flops == 2 * 8 * 16 * 16 * 3 * 3 * 3
    assert set(count.by_op) == {"aten.convolution"}


def _attention_flops(length: int, dim: int) -> int:
    projections = 4 * (2 * length * dim * dim)  # q, k, v in-projections and the out-projection
    scores = 2 * length * length * dim  # Q K^T summed over heads: heads * L * L * (dim / heads)
    weighted_values = 2 * length * length * dim  # A V
    return projections + scores + weighted_values


@pytest.mark.parametrize("need_weights", [False, True])
def test_multihead_attention_flops_nonzero_and_match_formula(need_weights: bool) -> None:
    length, dim, heads = 10, 32, 4
    attention = nn.MultiheadAttention(dim, heads, batch_first=True)
    x = torch.randn(1, length, dim, generator=_seeded())
    count = count_flops(lambda: attention(x, x, x, need_weights=need_weights))
    # need_weights=False takes the fused SDPA path, which counts zero on CPU unless forced
    # onto the MATH backend; the attention terms must be present either way.
    attention_terms = count.flops - 4 * (2 * length * dim * dim)
    assert attention_terms > 0
    assert count.flops == _attention_flops(length, dim)


def test_manual_sdpa_is_counted() -> None:
    batch, heads, length, head_dim = 1, 4, 10, 8
    q = torch.randn(batch, heads, length, head_dim, generator=_seeded())
    count = count_flops(lambda: nn.functional.scaled_dot_product_attention(q, q, q))
    assert count.flops == 2 * (2 * batch * heads * length * length * head_dim)


class _TiedWithFrozen(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.embed = nn.Embedding(10, 4)  # 40 parameters
        self.head = nn.Linear(4, 10, bias=False)
        self.head.weight = self.embed.weight  # tied: must be counted once
        self.frozen = nn.Linear(4, 4)  # 16 + 4 parameters, frozen below
        for param in self.frozen.parameters():
            param.requires_grad_(False)

    def forward(self, tokens: "torch.Tensor") -> "torch.Tensor":
        return self.head(self.frozen(self.embed(tokens)))


def test_parameter_counts_with_frozen_and_tied() -> None:
    assert count_parameters(_TiedWithFrozen()) == (60, 40, 20)


def test_latency_fields_and_thread_restore() -> None:
    calls_made = 0

    def work() -> None:
        nonlocal calls_made
        calls_made += 1
        torch.ones(8, 8) @ torch.ones(8, 8)

    before = torch.get_num_threads()
    result = measure_latency(work, calls=7, warmup=2, threads=1)
    assert torch.get_num_threads() == before
    assert calls_made == 9
    assert result["threads"] == 1
    assert result["latency_calls"] == 7 and result["warmup_calls"] == 2
    assert len(result["samples_ms"]) == 7
    assert 0.0 < result["latency_ms_median"] <= result["latency_ms_p95"]


def test_latency_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="calls"):
        measure_latency(lambda: None, calls=0)
    with pytest.raises(ValueError, match="threads"):
        measure_latency(lambda: None, threads=0)


def test_measure_capacity_falls_back_when_compile_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    model = _TiedWithFrozen()
    tokens = torch.tensor([[1, 2, 3]])

    def broken_compile(self: nn.Module, *args: object, **kwargs: object) -> None:
        # Mimic torch.compile failing lazily on the first call (e.g. no C compiler).
        def fail(*call_args: object, **call_kwargs: object) -> None:
            raise RuntimeError("simulated compiler failure")

        self._compiled_call_impl = fail

    monkeypatch.setattr(nn.Module, "compile", broken_compile)
    capacity = measure_capacity(model, lambda: model(tokens), calls=3, warmup=1, threads=1, try_compile=True)
    assert isinstance(capacity, Capacity)
    assert capacity.compiled is False
    assert (capacity.params_total, capacity.params_trainable, capacity.params_frozen) == (60, 40, 20)
    # embedding is a lookup (0 FLOPs); frozen linear 2*3*4*4; tied head 2*3*4*10
    assert capacity.flops == 2 * 3 * 4 * 4 + 2 * 3 * 4 * 10
    assert capacity.macs == capacity.flops // 2
    assert capacity.latency_calls == 3 and capacity.threads == 1
    assert capacity.device.startswith("cpu")
    model(tokens)  # the module must be usable (eager) again afterwards
    as_dict = capacity.to_dict()
    assert as_dict["flops_by_op"] and set(as_dict) >= {"latency_ms_median", "compiled", "device"}
