"""The training loop the learned policies share: seeded batches, a resumable state file, a JSON-lines log,
a progress bar and a clean stop on Ctrl-C.

A policy's trainer supplies the model, a loss over a batch of item indices, and a validation function;
the loop owns the optimiser (AdamW, linear warm-up then cosine decay or a constant rate), the epoch
order (a permutation drawn from ``torch.Generator(seed + epoch)``, so a resumed run sees the very batches
an uninterrupted one would), and the file ``<out>.state`` it resumes from (weights, optimiser, epoch, log),
written after every epoch. Ctrl-C finishes nothing half-way: the last completed epoch stays on disk and
rerunning continues. With a constant learning rate the epoch count is no part of the schedule, so
rerunning with more epochs extends a training.
"""
from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch


@dataclass(frozen=True)
class LoopConfig:
    epochs: int = 100
    batch_size: int = 32
    lr: float = 3e-4
    weight_decay: float = 0.05           # 0: plain Adam
    warmup_steps: int = 200
    decay: bool = True                   # cosine decay after the warm-up; False: a constant learning rate
    grad_clip: float | None = 1.0        # None: no clipping
    seed: int = 0
    bf16: bool = True          # bf16 autocast; `uses_bf16` chooses it per CPU (policies/shared/hardware.py)
    validate_every: int = 5    # epochs


#: `bench train --precision`: auto (bf16 autocast where the CPU computes bf16 natively, else float32), or either.
PRECISIONS = ("auto", "bf16", "float32")


def uses_bf16(precision: str) -> bool:
    """Whether a training of `precision` (one of PRECISIONS) runs under bf16 autocast on this machine."""
    from policies.shared.hardware import native_bf16

    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; accepted: {', '.join(PRECISIONS)}")
    return native_bf16() if precision == "auto" else precision == "bf16"


class TrainingInterrupted(RuntimeError):
    """Ctrl-C during training: the state of the last completed epoch is kept, rerunning resumes."""


def _schedule(step: int, total: int, warmup: int, decay: bool) -> float:
    if step < warmup:
        return (step + 1) / warmup
    if not decay:
        return 1.0
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * progress))


def _comparable(identity: dict[str, Any]) -> dict[str, Any]:
    """What a state must match to be resumed: a loop field newer than the state took its default then,
    and without decay the epoch count is not part of the schedule."""
    loop = {**asdict(LoopConfig()), **identity.get("loop", {})}
    return {**identity, "loop": {k: v for k, v in loop.items() if k != "epochs" or loop["decay"]}}


def train(model: torch.nn.Module, items: int, loss_fn: Callable[[torch.Tensor], tuple[torch.Tensor, dict]],
          validate: Callable[[], dict[str, float]], config: LoopConfig, state_path: Path, log_path: Path,
          identity: dict[str, Any], quiet: bool = False) -> list[dict]:
    """Trains `model` on `items` training items for `config.epochs` epochs; returns the log (one dict per
    epoch). `identity` (configuration, dataset hash) is stored in the state file: a state made for another
    identity is refused rather than resumed."""
    from tqdm import tqdm

    parameters = [p for p in model.parameters() if p.requires_grad]
    optimiser = torch.optim.AdamW(parameters, lr=config.lr, weight_decay=config.weight_decay)
    steps_per_epoch = math.ceil(items / config.batch_size)
    total = steps_per_epoch * config.epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda s: _schedule(s, total, config.warmup_steps, config.decay))
    identity = {**identity, "loop": asdict(config)}
    log: list[dict] = []
    start_epoch = 0
    if state_path.exists():
        try:
            state = torch.load(state_path, map_location="cpu", weights_only=False)
        except Exception as error:
            raise ValueError(f"{state_path}: unreadable training state ({type(error).__name__}): "
                             "remove it to start afresh") from None
        ours, theirs = _comparable(identity), _comparable(state.get("identity") or {})
        if ours != theirs:
            differing = sorted(k for k in set(ours) | set(theirs) if ours.get(k) != theirs.get(k))
            raise ValueError(f"{state_path} belongs to another training ({', '.join(differing)} differ): "
                             "remove it or choose another --out")
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        scheduler.load_state_dict(state["scheduler"])
        start_epoch, log = state["epoch"], state["log"]
    elif log_path.exists():
        log_path.unlink()           # a fresh start: the log of an abandoned run would mislead
    bar = tqdm(total=config.epochs, initial=start_epoch, desc="epochs", unit="epoch", disable=quiet)
    try:
        for epoch in range(start_epoch, config.epochs):
            started = time.perf_counter()
            model.train()
            order = torch.randperm(items, generator=torch.Generator().manual_seed(config.seed * 100003 + epoch))
            sums: dict[str, float] = {}
            for first in range(0, items, config.batch_size):
                batch = order[first:first + config.batch_size]
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=config.bf16):
                    loss, parts = loss_fn(batch)
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                if config.grad_clip is not None:
                    torch.nn.utils.clip_grad_norm_(parameters, config.grad_clip)
                optimiser.step()
                scheduler.step()
                for key, value in {"loss": loss.item(), **parts}.items():
                    sums[key] = sums.get(key, 0.0) + float(value) * len(batch)
            entry = {"epoch": epoch + 1, "seconds": round(time.perf_counter() - started, 2),
                     "lr": scheduler.get_last_lr()[0], **{k: v / items for k, v in sums.items()}}
            if (epoch + 1) % config.validate_every == 0 or epoch + 1 == config.epochs:
                model.eval()
                entry["validation"] = validate()
            log.append(entry)
            with log_path.open("a") as handle:
                handle.write(json.dumps(entry) + "\n")
            temporary = state_path.with_suffix(".tmp")
            torch.save({"identity": identity, "model": model.state_dict(), "optimiser": optimiser.state_dict(),
                        "scheduler": scheduler.state_dict(), "epoch": epoch + 1, "log": log}, temporary)
            temporary.replace(state_path)
            bar.set_postfix_str(f"loss {entry['loss']:.3f}", refresh=False)
            bar.update(1)
    except KeyboardInterrupt:
        raise TrainingInterrupted(f"interrupted: {len(log)} of {config.epochs} epochs are saved in {state_path}; "
                                  "rerun the same command to resume") from None
    finally:
        bar.close()
    return log


def plot_log(log: list[dict], path: Path, title: str) -> None:
    """Training losses per epoch, and the validation metrics: rates (0-1) and errors (mm), in one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (losses, rates, errors) = plt.subplots(1, 3, figsize=(13, 3.5))
    epochs = [e["epoch"] for e in log]
    for key in sorted(k for k in log[0] if k not in ("epoch", "seconds", "lr", "validation")):
        losses.plot(epochs, [e[key] for e in log], label=key)
    losses.set_xlabel("epoch"), losses.set_ylabel("training loss"), losses.set_yscale("log"), losses.legend(fontsize=7)
    validated = [e for e in log if "validation" in e]
    numbers = sorted(k for k, v in validated[0]["validation"].items() if isinstance(v, float)) if validated else []
    for key in numbers:
        axis = errors if "_mm" in key or "loss" in key else rates
        axis.plot([e["epoch"] for e in validated], [e["validation"][key] for e in validated], label=key, marker=".")
    rates.set_xlabel("epoch"), rates.set_title("validation: rates"), rates.set_ylim(0, 1.02), rates.legend(fontsize=7)
    errors.set_xlabel("epoch"), errors.set_title("validation: errors (mm) and losses"), errors.legend(fontsize=7)
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)
