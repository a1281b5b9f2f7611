"""A small training loop shared by the models: CPU or CUDA, DDP under torchrun, resumable checkpoints.

Under ``torchrun --nproc_per_node N`` each rank draws its own minibatches (a rank-seeded generator),
DDP averages the gradients and only rank 0 writes checkpoints and logs. Checkpoints are written
atomically; in one process a resumed run goes on exactly as an uninterrupted one would (under DDP
each rank reseeds its draws from the step). Metrics go to a torchrl logger (CSV by default).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from tensordict import TensorDictBase
from torch.nn.parallel import DistributedDataParallel
from torchrl.record.loggers import CSVLogger
from tqdm import tqdm

from .. import keys


@dataclass
class TrainConfig:
    """Settings of :func:`fit`."""

    steps: int = 2000
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip: float = 10.0
    log_every: int = 50
    checkpoint_every: int = 500
    seed: int = 0
    device: str = "auto"
    amp: bool = False  # bfloat16 autocast on CUDA
    progress: bool = True


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        if "LOCAL_RANK" in os.environ and torch.cuda.is_available():
            return torch.device("cuda", int(os.environ["LOCAL_RANK"]))
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def distributed() -> tuple[int, int]:
    """``(rank, world_size)``; initialises the process group when launched by torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def save_checkpoint(path: str | os.PathLike, state: dict) -> None:
    """Write ``state`` to ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    torch.save(state, tmp)
    os.replace(tmp, path)


def checkpoint_step(path: str | os.PathLike | None) -> int:
    """The step a :func:`fit` checkpoint at ``path`` was written at (0 when there is none)."""
    if path is None or not Path(path).exists():
        return 0
    return int(torch.load(path, map_location="cpu", weights_only=False).get("step", 0))


def replace_checkpoint_model(path: str | os.PathLike, model: torch.nn.Module) -> None:
    """Put ``model``'s weights into the checkpoint at ``path`` (a model changed between two :func:`fit` phases),
    keeping its step, optimiser and generator state."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    state["model"] = model.state_dict()
    save_checkpoint(path, state)


def make_logger(log_dir: str | os.PathLike | None, name: str):
    """A torchrl CSV logger under ``log_dir`` (None: no logging)."""
    if log_dir is None:
        return None
    return CSVLogger(exp_name=name, log_dir=str(log_dir))


class _AsDict(torch.nn.Module):
    """Return the loss TensorDict as a plain dict, so that DDP finds the tensors that need gradients."""

    def __init__(self, loss_module: torch.nn.Module):
        super().__init__()
        self.loss_module = loss_module

    def forward(self, batch):
        return dict(self.loss_module(batch).items())


def _plain(config: dict) -> dict:
    """A model or loss config with its tuples as lists (a checkpoint may hold either)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in config.items()}


class ResumeRefused(ValueError):
    """A checkpoint cannot be resumed under the options given: it was trained under others (the message names
    them). A ValueError, so that callers that catch those keep working."""


def check_resumed(checkpoint, what: str, saved: dict, given: dict) -> None:
    """:class:`ResumeRefused` naming each field whose value differs between the checkpoint's ``saved`` and
    ``given`` (``what``: which of its configs, e.g. ``"model config"``); a field only one of them holds
    differs too."""
    saved, given = _plain(saved), _plain(given)
    differ = sorted(k for k in set(saved) | set(given) if k not in saved or k not in given or saved[k] != given[k])

    def value(config: dict, k: str) -> str:
        return repr(config[k]) if k in config else "unset"

    if differ:
        raise ResumeRefused(f"{checkpoint}: the checkpoint was trained with another {what} "
                            f"({'; '.join(f'{k}={value(saved, k)}, not {value(given, k)}' for k in differ)}); "
                            "resume it with its own options, or delete it to train anew")


def fit(model: torch.nn.Module, loss_module: torch.nn.Module, data: TensorDictBase, *, config: TrainConfig,
        checkpoint: str | os.PathLike | None = None, logger=None, on_step: Callable[[int], None] | None = None,
        model_config: dict | None = None, transform: Callable | None = None,
        loss_config: dict | None = None) -> list[dict]:
    """Minimise the sum of the ``loss_*`` entries of ``loss_module(batch)`` over minibatches of ``data``.

    Args:
        model: the module whose parameters are trained (and checkpointed).
        loss_module: returns a TensorDict whose ``loss_*`` entries are summed.
        data: a TensorDict ``[N]`` of training samples (kept on its device; batches move). With a
            ``sample_weight`` entry ``[N]``, minibatches draw sample i with probability proportional to
            its weight (with replacement); without, uniformly.
        config: a :class:`TrainConfig`. Extending a finished run (more ``steps``) goes on from its last
            weights.
        checkpoint: path of the checkpoint; an existing one is resumed from.
        logger: a torchrl logger (``log_scalar``), or None.
        on_step: called with the step number before each step (schedules).
        model_config: stored in the checkpoint so that the model can be rebuilt.
        loss_config: the loss's options (plain values: numbers, strings, lists), stored in the checkpoint.
            Resuming a checkpoint whose ``model_config`` or ``loss_config`` differs from the one given here
            is a :class:`ResumeRefused` (a ValueError) naming each field that differs.
        transform: applied to each minibatch before the loss (e.g.
            :class:`~actaim2.envs.transforms.RandomViewShift`); a ``torch.nn.Module``'s ``state_dict`` is
            saved with the checkpoint and restored on resume.

    Returns:
        The logged history: one dict of floats every ``log_every`` steps.
    """
    rank, world = distributed()
    device = resolve_device(config.device)
    model.to(device)
    loss_module.to(device)
    params = [p for p in loss_module.parameters() if p.requires_grad]
    optim = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    step = 0
    history: list[dict] = []
    saved_draws = None  # the checkpoint's minibatch generator state
    if checkpoint is not None and Path(checkpoint).exists():
        state = torch.load(checkpoint, map_location=device, weights_only=False)
        if missing := [k for k in ("config", "loss_config", "model", "optim", "step", "history", "generator")
                       if not isinstance(state, dict) or k not in state]:
            raise ValueError(f"{checkpoint}: not a checkpoint fit() wrote (no {', '.join(missing)}): "
                             "remove it or give another path")
        for what, entry, given in (("model config", "config", model_config), ("loss config", "loss_config", loss_config)):
            check_resumed(checkpoint, what, state[entry], given or {})
        if "loss" in state:  # the loss's own state (a temperature schedule); the model's entries next, which win
            loss_module.load_state_dict(state["loss"])
        model.load_state_dict(state["model"])
        optim.load_state_dict(state["optim"])
        step = int(state["step"])
        history = list(state["history"])
        if isinstance(transform, torch.nn.Module) and "transform" in state:
            transform.load_state_dict(state["transform"])
        saved_draws = state["generator"]
        del state
    train_module = _AsDict(loss_module)
    if world > 1:
        # find_unused_parameters: phases such as the mode selector's warm-up leave some parameters out
        train_module = DistributedDataParallel(train_module,
                                               device_ids=[device.index] if device.type == "cuda" else None,
                                               find_unused_parameters=True)
    gen = torch.Generator().manual_seed(config.seed * 1000 + rank * 7919 + step)
    if world == 1 and saved_draws is not None:  # one process: resume its draws exactly
        gen.set_state(saved_draws)
    n = data.shape[0]
    if n == 0:
        raise ValueError("fit: the training data is empty")
    weights = data.get(keys.SAMPLE_WEIGHT, None)
    if weights is not None:
        weights = weights.detach().double().cpu().reshape(-1)
        if len(weights) != n or not torch.isfinite(weights).all() or (weights < 0).any() or weights.sum() <= 0:
            raise ValueError(f"fit: {keys.SAMPLE_WEIGHT!r} must be {n} finite, non-negative weights with a positive sum")
    bar = tqdm(total=config.steps, initial=step, desc=type(model).__name__, disable=not config.progress or rank != 0,
               unit="step")

    def _save():
        if checkpoint is not None and rank == 0:
            save_checkpoint(checkpoint, {"model": model.state_dict(), "loss": loss_module.state_dict(),
                                         "optim": optim.state_dict(), "step": step,
                                         "history": history, "config": model_config or {},
                                         "loss_config": _plain(loss_config or {}),
                                         "generator": gen.get_state(),
                                         **({"transform": transform.state_dict()}
                                            if isinstance(transform, torch.nn.Module) else {})})

    while step < config.steps:
        if on_step is not None:
            on_step(step)
        if weights is None:
            idx = torch.randint(0, n, (min(config.batch_size, n),), generator=gen)
        else:
            idx = torch.multinomial(weights, min(config.batch_size, n), replacement=True, generator=gen)
        batch = data[idx].to(device)
        if transform is not None:
            batch = transform(batch)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=config.amp and device.type == "cuda"):
            losses = train_module(batch)
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        if not torch.isfinite(total):
            raise FloatingPointError(f"non-finite loss at step {step}: "
                                     f"{ {k: float(v) for k, v in losses.items()} }")
        optim.zero_grad(set_to_none=True)
        total.backward()
        if config.grad_clip:
            torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
        optim.step()
        step += 1
        bar.update(1)
        if step % config.log_every == 0 or step == config.steps:
            row = {"step": step, "loss": float(total.detach()), **{k: float(v.detach()) for k, v in losses.items()}}
            history.append(row)
            bar.set_postfix(loss=f"{row['loss']:.3f}")
            if logger is not None and rank == 0:
                for k, v in row.items():
                    if k != "step":
                        logger.log_scalar(k, v, step=step)
        if step % config.checkpoint_every == 0 and step < config.steps:
            _save()
    _save()
    bar.close()
    return history
