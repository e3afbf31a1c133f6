"""Model capacity of a torch policy: parameters, MACs/FLOPs per action, and latency.

This reproduces the paper's Table III columns with one fixed convention (see docs/reference.md
§5): FLOPs are counted by ``torch.utils.flop_counter.FlopCounterMode``, which counts
2 FLOPs per multiply-accumulate, and MACs are reported as ``flops // 2`` beside them. The
paper's own table mixes the two conventions, so always print both.

Caveats that apply to every number produced here:

* ``FlopCounterMode`` only counts the ops it has formulas for (matmul/addmm/bmm, convolution,
  attention, ...). Scatter, ``index_add`` and gather-style ops (the message passing of a graph
  network) and all elementwise ops (bias adds, activations, norms) count zero, so graph
  networks are under-counted.
* On CPU the fused ``scaled_dot_product_attention`` kernel (also used by
  ``nn.MultiheadAttention`` when ``need_weights=False``) counts zero unless it is forced onto the
  MATH backend; :func:`count_flops` does that.
* Latency on these shared, noisy machines is only meaningful as a ratio between policies
  measured in the same run (same machine, same thread count); never gate on milliseconds.

torch is an optional dependency: it is imported inside the functions, never at module import,
so that ``benchmark.report.summary`` can use :class:`Capacity` without torch installed.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, Callable

from policies.shared.hardware import cpu_model

if TYPE_CHECKING:  # only for type checkers; keeps torch (and the simulator) out of the import path
    import torch

    from tasks.env import TaskSpec
    from tasks.instructions import Instruction


@dataclass
class Capacity:
    """Capacity of one policy, per action (one forward pass on one observation)."""

    params_total: int
    params_trainable: int
    params_frozen: int
    macs: int  # flops // 2
    flops: int  # FlopCounterMode convention: 2 FLOPs per MAC
    flops_by_op: dict[str, int]  # top-level breakdown, by aten op name
    latency_ms_median: float
    latency_ms_p95: float
    latency_calls: int
    warmup_calls: int
    threads: int
    compiled: bool  # True when the latency is for the torch.compile'd forward
    device: str

    def to_dict(self) -> dict:
        """Plain-JSON form, as stored under ``capacity`` in a run's summary.json."""
        return asdict(self)


@dataclass(frozen=True)
class FlopCount:
    """Result of :func:`count_flops`."""

    flops: int
    macs: int
    by_op: dict[str, int]


def count_parameters(module: "torch.nn.Module") -> tuple[int, int, int]:
    """Return ``(total, trainable, frozen)`` element counts of ``module``'s parameters.

    A parameter shared by several submodules (tied weights) is counted once, because
    ``Module.parameters()`` de-duplicates by identity.
    """
    total = trainable = 0
    for param in module.parameters():
        count = param.numel()
        total += count
        if param.requires_grad:
            trainable += count
    return total, trainable, total - trainable


def count_flops(fn: Callable[[], Any], *, inference: bool = True) -> FlopCount:
    """Count the FLOPs of calling ``fn()`` once.

    ``fn`` runs under ``FlopCounterMode`` and under ``sdpa_kernel(SDPBackend.MATH)``: on CPU the
    counter sees zero FLOPs for the fused attention kernels otherwise. With ``inference`` (the
    default) ``fn`` also runs under ``torch.inference_mode()``, as at deployment.

    Scatter / ``index_add`` and elementwise ops are not counted by ``FlopCounterMode``; see the
    module docstring.
    """
    import torch
    from torch.nn.attention import SDPBackend, sdpa_kernel
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    grad_context = torch.inference_mode() if inference else torch.enable_grad()
    with grad_context, sdpa_kernel(SDPBackend.MATH), counter:
        fn()
    # "Global" holds the whole-call totals; the other keys are per-module and would double count.
    global_counts = counter.get_flop_counts().get("Global", {})
    by_op = {str(op): int(n) for op, n in sorted(global_counts.items(), key=lambda kv: -kv[1])}
    flops = int(counter.get_total_flops())
    return FlopCount(flops=flops, macs=flops // 2, by_op=by_op)


def _cuda_sync_if_active() -> None:
    """Wait for queued GPU work so that wall-clock timing covers it (no-op on CPU-only runs)."""
    import torch

    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


def _percentile(sorted_values: list[float], q: float) -> float:
    """Linear-interpolation percentile (numpy's default method) of already sorted values."""
    if len(sorted_values) == 1:
        return sorted_values[0]
    position = (len(sorted_values) - 1) * q / 100.0
    lower = int(position)
    upper = min(lower + 1, len(sorted_values) - 1)
    fraction = position - lower
    return sorted_values[lower] + (sorted_values[upper] - sorted_values[lower]) * fraction


def measure_latency(
    fn: Callable[[], Any], *, calls: int = 50, warmup: int = 5, threads: int | None = None
) -> dict:
    """Time ``fn()`` and return median and p95 latency in milliseconds.

    ``threads`` fixes ``torch.set_num_threads`` for the measurement (``None`` keeps the current
    value); the previous value is restored afterwards. Every call runs under
    ``torch.inference_mode()`` and is timed with ``time.perf_counter``; ``warmup`` untimed calls
    come first (allocator, caches, lazy initialisation, compilation).

    Returned keys: ``latency_ms_median``, ``latency_ms_p95``, ``latency_ms_min``,
    ``latency_ms_mean``, ``latency_calls``, ``warmup_calls``, ``threads``, ``samples_ms``.

    On these noisy machines compare latencies only as ratios measured in the same run.
    """
    import torch

    if isinstance(calls, bool) or not isinstance(calls, int) or calls < 1:
        raise ValueError(f"calls must be an integer >= 1, got {calls!r}")
    if isinstance(warmup, bool) or not isinstance(warmup, int) or warmup < 0:
        raise ValueError(f"warmup must be an integer >= 0, got {warmup!r}")
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ValueError(f"threads must be None or an integer >= 1, got {threads!r}")

    previous_threads = torch.get_num_threads()
    samples_ms: list[float] = []
    try:
        if threads is not None:
            torch.set_num_threads(threads)
        used_threads = torch.get_num_threads()
        with torch.inference_mode():
            for _ in range(warmup):
                fn()
            _cuda_sync_if_active()
            for _ in range(calls):
                start = time.perf_counter()
                fn()
                _cuda_sync_if_active()
                samples_ms.append((time.perf_counter() - start) * 1000.0)
    finally:
        torch.set_num_threads(previous_threads)

    ordered = sorted(samples_ms)
    return {
        "latency_ms_median": _percentile(ordered, 50.0),
        "latency_ms_p95": _percentile(ordered, 95.0),
        "latency_ms_min": ordered[0],
        "latency_ms_mean": sum(ordered) / len(ordered),
        "latency_calls": calls,
        "warmup_calls": warmup,
        "threads": used_threads,
        "samples_ms": samples_ms,
    }


def _describe_device(module: "torch.nn.Module") -> str:
    """Human-readable device of the module's parameters, for the latency column."""
    import torch

    first = next(iter(module.parameters()), None)
    device = first.device if first is not None else torch.device("cpu")
    if device.type == "cuda":
        return f"cuda: {torch.cuda.get_device_name(device)}"
    if device.type == "cpu":
        model = cpu_model()
        return f"cpu: {model}" if model else "cpu"
    return str(device)


def _uncompile(module: "torch.nn.Module") -> None:
    """Undo ``Module.compile()`` so the caller's module is left as it was handed in.

    ``Module.compile()`` stores the compiled call in the private ``_compiled_call_impl``;
    there is no public way to undo it, so reset that attribute when it exists.
    """
    if getattr(module, "_compiled_call_impl", None) is not None:
        module._compiled_call_impl = None


def measure_capacity(
    module: "torch.nn.Module",
    forward: Callable[[], Any],
    *,
    calls: int = 50,
    warmup: int = 5,
    threads: int | None = None,
    try_compile: bool = False,
) -> Capacity:
    """Parameters, FLOPs and latency of one action of ``module``.

    ``forward`` is a zero-argument callable that runs ``module`` once on one prepared
    observation (e.g. ``lambda: policy(obs)``). FLOPs are always counted on the eager module.

    With ``try_compile``, the module is compiled in place with ``Module.compile()`` (so that
    ``forward``, which calls ``module``, picks it up) and the latency is for the compiled
    forward. Compilation happens lazily on the first call; if it fails for any reason (no C
    compiler, unsupported op, ...) the eager latency is recorded with ``compiled=False``
    instead of raising. The module is un-compiled again before returning.

    Counting excludes scatter / ``index_add`` ops, and latency should be compared as ratios
    within one run; see the module docstring.
    """
    import torch

    total, trainable, frozen = count_parameters(module)
    # One call first, so that what a policy caches across actions (a text encoder's embedding of the
    # instruction) is not counted as the cost of every action.
    with torch.inference_mode():
        forward()
    flop_count = count_flops(forward)

    compiled = False
    if try_compile:
        try:
            module.compile()
            # Trigger compilation now, under the same grad mode as the timed calls, so a
            # failure surfaces here and the guard does not force a recompile later.
            with torch.inference_mode():
                forward()
            compiled = True
        except Exception:  # noqa: BLE001 - any compile failure means "measure eager instead"
            _uncompile(module)
            torch._dynamo.reset()
    try:
        latency = measure_latency(forward, calls=calls, warmup=warmup, threads=threads)
    finally:
        if compiled:
            _uncompile(module)

    return Capacity(
        params_total=total,
        params_trainable=trainable,
        params_frozen=frozen,
        macs=flop_count.macs,
        flops=flop_count.flops,
        flops_by_op=flop_count.by_op,
        latency_ms_median=latency["latency_ms_median"],
        latency_ms_p95=latency["latency_ms_p95"],
        latency_calls=latency["latency_calls"],
        warmup_calls=latency["warmup_calls"],
        threads=latency["threads"],
        compiled=compiled,
        device=_describe_device(module),
    )


def measure_policy_capacity(policy: Any, spec: TaskSpec, custom: tuple[Instruction, ...] | None = None,
                            threads: int | None = None) -> Capacity:
    """measure_capacity on one `policy.act` call, on the observation after reset of `spec`, captioned
    with the instruction of the first move the policy would execute."""
    from tasks.env import FoldingEnv

    env = FoldingEnv(spec, custom_instructions=custom)
    try:
        observation = env.reset().observation
        instruction = next((p.instruction for p in env.plan if p.actor == "policy"), observation.instruction)
        observation = observation._replace(instruction=instruction)
        privileged_env = env if policy.privileged else None
        return measure_capacity(policy.torch_module(), lambda: policy.act(observation, privileged_env),
                                threads=threads)
    finally:
        env.close()
