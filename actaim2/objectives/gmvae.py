"""The ELBO of the conditional GMVAE mode selector, as a torchrl LossModule."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torch.nn import functional as F
from torchrl.objectives import LossModule

from .. import keys
from ..modules.mode_selector import ModeSelector


def gaussian_kl(loc_q, scale_q, loc_p, scale_p) -> torch.Tensor:
    """KL(N(loc_q, scale_q^2) || N(loc_p, scale_p^2)), elementwise."""
    return (torch.log(scale_p / scale_q) + (scale_q**2 + (loc_q - loc_p) ** 2) / (2 * scale_p**2) - 0.5)


class ModeSelectorLoss(LossModule):
    """Negative ELBO of :class:`~actaim2.modules.mode_selector.ModeSelector`, one key per term.

    Returns a TensorDict with ``loss_reconstruction`` (Gaussian NLL of the task
    embedding), ``loss_kl_x`` (KL of q(x | eps, O) to the prior of the
    Gumbel-softmax-sampled cluster), ``loss_kl_y`` (KL of q(y | eps, O) to
    N(0, I)), ``loss_kl_c`` (KL of q(c | x, y, O) to pi), each averaged over
    the batch, ``loss_cluster_balance`` (see ``balance_weight``), plus ``temperature`` and ``cluster_entropy`` (diagnostics, not losses).

    Args:
        model: the mode selector.
        temperature: initial Gumbel-softmax temperature.
        min_temperature: floor of the schedule.
        anneal_rate: ``tau(step) = max(min, tau0 * exp(-rate * step))``.
        kl_c_weight: weight of the cluster KL.
        balance_weight: weight of ``loss_cluster_balance = log K - H(mean_b q(c | x, y, O))``,
            which keeps the batch from collapsing onto one cluster (0 disables it).
    """

    def __init__(self, model: ModeSelector, *, temperature: float = 1.0, min_temperature: float = 0.5,
                 anneal_rate: float = 1e-3, kl_c_weight: float = 1.0, balance_weight: float = 1.0):
        super().__init__()
        self.model = model
        self.tau0, self.min_tau, self.anneal_rate = temperature, min_temperature, anneal_rate
        self.kl_c_weight = kl_c_weight
        self.balance_weight = balance_weight
        self.register_buffer("temperature", torch.tensor(float(temperature)))
        #: during warm-up the cluster terms are off and x is pulled towards N(0, I): an
        #: autoencoder whose latents then initialise the mixture prior (as VaDE does)
        self.warmup = False

    def set_step(self, step: int) -> float:
        """Anneal the Gumbel-softmax temperature to training step ``step``; returns it."""
        tau = max(self.min_tau, self.tau0 * math.exp(-self.anneal_rate * step))
        self.temperature.fill_(tau)
        return tau

    @property
    def in_keys(self):
        return [keys.OBS_FEATURES, keys.TASK_EMBEDDING]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        missing = [k for k in self.in_keys if tensordict.get(k, None) is None]
        if missing:
            raise KeyError(f"ModeSelectorLoss needs {missing} in the tensordict")
        td = self.model(tensordict.select(*self.in_keys).clone(False))
        MS = keys.MODE_SELECTOR
        sigma = self.model.config.embedding_scale * self.model.embedding_std  # sigma_eps in the embeddings' std
        eps, rec = td.get(keys.TASK_EMBEDDING), td.get(keys.GENERATED_EMBEDDING)
        nll = (0.5 * ((eps - rec) / sigma) ** 2 + sigma.log() + 0.5 * math.log(2 * math.pi)).flatten(1).sum(-1)
        logits = td.get((MS, "cluster_logits"))
        y_loc, y_scale = td.get((MS, "y_loc")), td.get((MS, "y_scale"))
        kl_y = gaussian_kl(y_loc, y_scale, torch.zeros_like(y_loc), torch.ones_like(y_scale)).sum(-1)
        if self.warmup:
            x_loc, x_scale = td.get((MS, "x_loc")), td.get((MS, "x_scale"))
            kl_x0 = gaussian_kl(x_loc, x_scale, torch.zeros_like(x_loc), torch.ones_like(x_scale)).flatten(1).sum(-1)
            zero = torch.zeros((), device=nll.device)
            return TensorDict({"loss_reconstruction": nll.mean(), "loss_kl_x": kl_x0.mean(), "loss_kl_y": kl_y.mean(),
                               "loss_kl_c": zero, "loss_cluster_balance": zero,
                               "temperature": self.temperature.detach().clone(), "cluster_entropy": zero}, [])
        c = F.gumbel_softmax(logits, tau=float(self.temperature), hard=False)  # [B, K]
        w = c[..., None, None]
        prior_loc = (w * td.get((MS, "prior_loc"))).sum(-3)
        prior_scale = (w * td.get((MS, "prior_scale"))).sum(-3)
        kl_x = gaussian_kl(td.get((MS, "x_loc")), td.get((MS, "x_scale")), prior_loc, prior_scale).flatten(1).sum(-1)
        log_q = logits.log_softmax(-1)
        log_pi = self.model.q_c.module.log_pi
        kl_c = (log_q.exp() * (log_q - log_pi)).sum(-1)
        marginal = log_q.exp().mean(0)
        entropy = -(marginal * marginal.clamp_min(1e-12).log()).sum()
        return TensorDict({
            "loss_reconstruction": nll.mean(),
            "loss_kl_x": kl_x.mean(),
            "loss_kl_y": kl_y.mean(),
            "loss_kl_c": self.kl_c_weight * kl_c.mean(),
            "loss_cluster_balance": self.balance_weight * (math.log(logits.shape[-1]) - entropy),
            "temperature": self.temperature.detach().clone(),
            "cluster_entropy": entropy.detach(),
        }, batch_size=[])
