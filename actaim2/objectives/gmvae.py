"""The ELBO of the conditional GMVAE mode selector, as a torchrl LossModule."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torch.nn import functional as F

from .. import keys
from ..modules.mode_selector import ModeSelector, gaussian_log_prob, scene_labels
from .common import KeyedLoss, SelectorKeys


def balanced_plan(cost: torch.Tensor, *, epsilon: float = 0.05, iterations: int = 100) -> torch.Tensor:
    """Entropic optimal transport between the rows and columns of ``cost`` ``[K, n]``, each side uniform:
    the plan ``[K, n]`` (summing to 1) that gives every row ``1 / K`` and every column ``1 / n``.

    The cost is divided by its mean first, so ``epsilon`` is relative. Log-domain Sinkhorn iterations.

    Examples:
        >>> plan = balanced_plan(torch.tensor([[0.0, 1.0], [1.0, 0.0], [0.1, 1.0], [1.0, 0.1]]))
        >>> plan.sum(1), plan.sum(0)
        (tensor([0.2500, 0.2500, 0.2500, 0.2500]), tensor([0.5000, 0.5000]))
        >>> (plan > 0.2).int()  # each column gets two rows, its two nearest
        tensor([[1, 0],
                [0, 1],
                [1, 0],
                [0, 1]], dtype=torch.int32)
    """
    K, n = cost.shape
    logk = -cost / (cost.mean().clamp_min(1e-12) * epsilon)
    a, b = torch.full((K,), -math.log(K), device=cost.device), torch.full((n,), -math.log(n), device=cost.device)
    u, v = torch.zeros_like(a), torch.zeros_like(b)
    for _ in range(iterations):
        u = a - torch.logsumexp(logk + v[None, :], 1)
        v = b - torch.logsumexp(logk + u[:, None], 0)
    return (logk + u[:, None] + v[None, :]).exp()


def gaussian_kl(loc_q, scale_q, loc_p, scale_p) -> torch.Tensor:
    """KL(N(loc_q, scale_q^2) || N(loc_p, scale_p^2)), elementwise."""
    return (torch.log(scale_p / scale_q) + (scale_q**2 + (loc_q - loc_p) ** 2) / (2 * scale_p**2) - 0.5)


class ModeSelectorLoss(KeyedLoss):
    """Negative ELBO of :class:`~actaim2.modules.mode_selector.ModeSelector`, one key per term.

    Returns a TensorDict with ``loss_reconstruction`` (Gaussian NLL of the task
    embedding, standardised as the networks see it), ``loss_kl_x`` (KL of q(x | eps, O) to the prior of the
    Gumbel-softmax-sampled cluster), ``loss_kl_y`` (KL of q(y | eps, O) to
    N(0, I)), ``loss_kl_c`` (KL of q(c | x, y, O) to pi), each averaged over
    the batch, ``loss_cluster_balance`` (``log K - H(mean_b q(c | x, y, O))``, which keeps the batch from
    collapsing onto one cluster), ``loss_coverage`` (see
    ``coverage_weight``), plus ``temperature`` and ``cluster_entropy`` (diagnostics, not losses: their names
    do not start with ``loss_``, so a trainer that sums the ``loss_*`` entries leaves them out).

    ``loss_coverage`` ties every cluster's generation to the data, scene by scene: the samples of a batch
    whose observations coincide (``scene_tolerance``) form a scene; the cost of cluster c for sample j is
    -log p(x_j | c, O) under the generation's prior (y at its mean), with x_j the posterior mean of the
    sample's latent (a target: only the prior learns from it, the encoder and decoder do not). The
    clusters and the scene's samples are matched by entropic optimal transport with uniform marginals
    (:func:`balanced_plan`), so that every cluster generates one of the scene's modes and the modes share
    the clusters out evenly. A scene of one sample (or of one sample drawn several times) is left out
    (why: docs/experiments/mode-selector.md).

    Reads ``tensor_keys.obs_features`` and ``tensor_keys.task_embedding`` (:meth:`set_keys` changes them).

    The loss owns the Gumbel-softmax temperature schedule: each training forward (training mode, gradients
    on, not in warm-up) uses ``tau(anneal_step)`` and advances the buffer :attr:`anneal_step`, which
    :meth:`state_dict` saves, so a resumed training carries on; :meth:`set_step` moves it by hand.

    Args:
        model: the mode selector.

    Keyword Args:
        temperature: initial Gumbel-softmax temperature.
        min_temperature: floor of the schedule.
        anneal_rate: ``tau(step) = max(min, tau0 * exp(-rate * step))``.
        coverage_weight: weight of ``loss_coverage`` (0 disables it).
        scene_tolerance: two observations are one scene when their standardised features lie
            closer than this share of their typical norm (renders of one scene differ by noise).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from actaim2.modules.mode_selector import ModeSelector, ModeSelectorConfig
        >>> model = ModeSelector(ModeSelectorConfig(num_views=2, obs_dim=8, embedding_dim=8, hidden=32, decoder_layers=1))
        >>> loss = ModeSelectorLoss(model, anneal_rate=0.1)
        >>> loss.set_keys(task_embedding=("custom", "z"))
        >>> loss.in_keys
        ['obs_features', ('custom', 'z')]
        >>> td = TensorDict({"obs_features": torch.randn(4, 2, 8), ("custom", "z"): torch.randn(4, 2, 8)}, [4])
        >>> out = loss(td)
        >>> [k for k in loss.out_keys if k.startswith("loss_")] == [k for k in out.keys() if k.startswith("loss_")]
        True
        >>> float(out["temperature"]), int(loss.anneal_step)  # the forward used tau(0), then advanced
        (1.0, 1)
        >>> _ = loss(td)
        >>> int(loss.anneal_step), round(float(loss.temperature), 4)  # tau(2) = exp(-0.2)
        (2, 0.8187)
        >>> with torch.no_grad():
        ...     _ = loss.eval()(td)
        >>> int(loss.anneal_step)  # eval mode: no step
        2
    """

    _AcceptedKeys = default_keys = SelectorKeys
    tensor_keys: SelectorKeys
    model_keys = {"obs_features": keys.OBS_FEATURES, "task_embedding": keys.TASK_EMBEDDING}

    def __init__(self, model: ModeSelector, *, temperature: float = 1.0, min_temperature: float = 0.5,
                 anneal_rate: float = 1e-3, coverage_weight: float = 1.0, scene_tolerance: float = 0.01):
        super().__init__()
        if coverage_weight < 0 or scene_tolerance < 0:
            raise ValueError(f"coverage_weight and scene_tolerance must be >= 0, got {coverage_weight}, {scene_tolerance}")
        self.coverage_weight, self.scene_tolerance = float(coverage_weight), float(scene_tolerance)
        self.model = model
        self.tau0, self.min_tau, self.anneal_rate = temperature, min_temperature, anneal_rate
        self.register_buffer("anneal_step", torch.zeros((), dtype=torch.long))  # training forwards so far
        self.register_buffer("temperature", torch.tensor(self.temperature_at(0)))
        #: during warm-up the cluster terms are off and x is pulled towards N(0, I): an
        #: autoencoder whose latents then initialise the mixture prior (as VaDE does)
        self.warmup = False
        self.out_keys = ["loss_reconstruction", "loss_kl_x", "loss_kl_y", "loss_kl_c", "loss_cluster_balance",
                         "loss_coverage", "temperature", "cluster_entropy"]
        self._set_in_keys()

    def temperature_at(self, step: int) -> float:
        """The schedule: ``max(min_temperature, temperature * exp(-anneal_rate * step))``."""
        return max(self.min_tau, self.tau0 * math.exp(-self.anneal_rate * step))

    def set_step(self, step: int) -> float:
        """Move the temperature schedule to step ``step`` (the next training forward uses ``tau(step)``);
        returns that temperature. Training needs no call: each training forward advances the step itself."""
        tau = self.temperature_at(step)
        self.anneal_step.fill_(int(step))
        self.temperature.fill_(tau)
        return tau

    def scenes(self, obs: torch.Tensor) -> torch.Tensor:
        """Scene label ``[B]`` of standardised observations ``[B, ...]`` (:func:`~actaim2.modules.mode_selector.scene_labels`
        at ``scene_tolerance``)."""
        return scene_labels(obs, tolerance=self.scene_tolerance)

    def _coverage(self, td: TensorDictBase) -> torch.Tensor:
        MS = keys.MODE_SELECTOR
        obs = td.get((MS, "obs_standardised"))
        label = self.scenes(obs)
        x = td.get((MS, "x_loc")).detach().flatten(1)  # the posterior means: targets, not trained here
        # a scene needs two different samples: minibatches drawn with replacement repeat one
        eps = td.get(self.model_keys["task_embedding"]).flatten(1)
        ids = [i for i in torch.unique(label) if len(torch.unique(eps[label == i], dim=0)) > 1]
        if not ids:
            return torch.zeros((), device=obs.device)
        rep = torch.stack(ids)  # a scene's label is its first sample's index: one observation per scene
        y = torch.zeros(len(rep), self.model.config.y_dim, device=obs.device)  # the generation's y at its mean
        prior = self.model.prior(TensorDict({(MS, "y"): y, (MS, "obs_standardised"): obs[rep]}, [len(rep)]))
        loc, scale = (prior.get((MS, k)).flatten(2) for k in ("prior_loc", "prior_scale"))  # [S, K, V * D_x]
        total = torch.zeros((), device=obs.device)
        for s, i in enumerate(ids):
            real = x[label == i]  # [n, V * D_x]
            nll = -gaussian_log_prob(real[None], loc[s][:, None], scale[s][:, None]).sum(-1)  # [K, n]: -log p(x_j | c)
            cost = nll.detach()
            total = total + 2 * (balanced_plan(cost - cost.min()) * nll).sum()
        return total / len(ids)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        MS = keys.MODE_SELECTOR
        td = self.model(self.model_input(tensordict))
        # the likelihood of the embedding as the networks see it (standardised): sigma_eps in its std
        eps, rec = td.get((MS, "embedding_standardised")), td.get((MS, "generated_standardised"))
        sigma = self.model.config.embedding_scale
        nll = (0.5 * ((eps - rec) / sigma) ** 2 + math.log(sigma) + 0.5 * math.log(2 * math.pi)).flatten(1).sum(-1)
        logits = td.get((MS, "cluster_logits"))
        y_loc, y_scale = td.get((MS, "y_loc")), td.get((MS, "y_scale"))
        kl_y = gaussian_kl(y_loc, y_scale, torch.zeros_like(y_loc), torch.ones_like(y_scale)).sum(-1)
        tau = self.temperature.detach().clone()
        if self.warmup:
            x_loc, x_scale = td.get((MS, "x_loc")), td.get((MS, "x_scale"))
            kl_x0 = gaussian_kl(x_loc, x_scale, torch.zeros_like(x_loc), torch.ones_like(x_scale)).flatten(1).sum(-1)
            zero = torch.zeros((), device=nll.device)
            return TensorDict({"loss_reconstruction": nll.mean(), "loss_kl_x": kl_x0.mean(), "loss_kl_y": kl_y.mean(),
                               "loss_kl_c": zero, "loss_cluster_balance": zero, "loss_coverage": zero,
                               "temperature": tau, "cluster_entropy": zero}, [])
        c = F.gumbel_softmax(logits, tau=float(tau), hard=False)  # [B, K]
        if self.training and torch.is_grad_enabled():  # a training step: the schedule moves on
            self.set_step(int(self.anneal_step) + 1)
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
            "loss_kl_c": kl_c.mean(),
            "loss_cluster_balance": math.log(logits.shape[-1]) - entropy,
            "loss_coverage": self.coverage_weight * self._coverage(td) if self.coverage_weight else
            torch.zeros((), device=nll.device),
            "temperature": tau,
            "cluster_entropy": entropy.detach(),
        }, batch_size=[])
