"""The cost-to-go ensemble of eq. (10): weighted log-sum-exp aggregation of local models.

    J*(x) = -log Σ_m Σ_k w_k^m exp(-J_k^m(x)),      w_k^m = |D_k^m| / (|D| M).

Because every ``J_k`` is a normalised negative log-density (see :mod:`torch_eioc.cost`),
``exp(-J*)`` is a mixture density; with one member and no passive dynamics the ensemble is exactly
a Gaussian mixture model. Components are grouped by *mode* (the latent style ``s`` of section 5)
and by *member* (the random partition ``m`` that produced them); the per-mode cost ``J_s`` used by
the belief filter (eq. 13) is the same aggregation restricted to the components of mode ``s``
with weights renormalised within the mode.
"""

from __future__ import annotations

import torch
from torch import nn

from torch_eioc._validation import logsumexp, segment_logsumexp
from torch_eioc.cost import QuadraticCostToGo

__all__ = ["CostToGoEnsemble"]

_WITHIN = ("global", "member", "mode")


class CostToGoEnsemble(nn.Module):
    """Ensemble of local quadratic cost-to-go functions aggregated by eq. (10).

    Attributes:
        components: The ``K`` local models with their log-weights, mode and member indices.
    """

    def __init__(self, components: QuadraticCostToGo) -> None:
        """Wrap a set of components.

        Args:
            components: The local models; their ``mode_index`` and ``member_index`` define the
                modes and members of the ensemble.

        Raises:
            TypeError: If ``components`` is not a :class:`QuadraticCostToGo`.
        """
        super().__init__()
        if not isinstance(components, QuadraticCostToGo):
            raise TypeError(
                f"components must be a QuadraticCostToGo, got {type(components).__name__}"
            )
        self.components = components

    # ------------------------------------------------------------------ structure
    @property
    def n_components(self) -> int:
        """Number of components ``K``."""
        return self.components.n_components

    @property
    def n_modes(self) -> int:
        """Number of modes ``S``."""
        return self.components.n_modes

    @property
    def n_members(self) -> int:
        """Number of ensemble members ``M``."""
        return self.components.n_members

    @property
    def dim(self) -> int:
        """State dimension ``D``."""
        return self.components.dim

    def _groups(self, within: str) -> tuple[torch.Tensor, int]:
        if within == "global":
            return torch.zeros_like(self.components.mode_index), 1
        if within == "member":
            return self.components.member_index, self.n_members
        if within == "mode":
            return self.components.mode_index, self.n_modes
        raise ValueError(f"within must be one of {_WITHIN}, got {within!r}")

    def log_weights(self, within: str = "global") -> torch.Tensor:
        """Log-weights of shape ``(K,)``, normalised globally or within each member or mode.

        Args:
            within: ``"global"``, ``"member"`` or ``"mode"``.

        Returns:
            Log-weights of shape ``(K,)`` summing (in probability) to one within each group.
        """
        index, n_groups = self._groups(within)
        log_w = self.components.log_weights()
        norm = segment_logsumexp(log_w, index, n_groups)  # (G,)
        return log_w - norm[index]

    # ------------------------------------------------------------------ evaluation
    def component_costs(self, x: torch.Tensor) -> torch.Tensor:
        """Per-component costs ``J_k(x)`` of shape ``(..., K)`` for states ``x`` ``(..., D)``."""
        return self.components.forward(x)

    def group_costs(self, x: torch.Tensor, within: str) -> torch.Tensor:
        """Aggregated cost of every group: ``-log Σ_{k ∈ g} (w_k / W_g) e^{-J_k(x)}``.

        Args:
            x: States of shape ``(..., D)``.
            within: ``"global"`` (shape ``(..., 1)``), ``"member"`` (``(..., M)``) or
                ``"mode"`` (``(..., S)``).

        Returns:
            Costs of shape ``(..., G)``.
        """
        index, n_groups = self._groups(within)
        logits = self.log_weights(within) - self.component_costs(x)  # (..., K)
        return -segment_logsumexp(logits, index, n_groups)

    def cost(self, x: torch.Tensor) -> torch.Tensor:
        """Ensemble cost-to-go ``J*(x)`` of eq. (10).

        Args:
            x: States of shape ``(..., D)``.

        Returns:
            Costs of shape ``(...)``; ``exp(-J*)`` is a normalised density.
        """
        logits = self.components.log_weights() - self.component_costs(x)  # (..., K)
        return -logsumexp(logits, dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Alias of :meth:`cost`: ``J*(x)`` of shape ``(...)`` for ``x`` of shape ``(..., D)``."""
        return self.cost(x)

    def mode_costs(self, x: torch.Tensor) -> torch.Tensor:
        """Per-mode cost-to-go ``J_s(x)``, the observation model of the belief filter (eq. 13).

        Args:
            x: States of shape ``(..., D)``.

        Returns:
            Costs of shape ``(..., S)``.
        """
        return self.group_costs(x, "mode")

    def responsibilities(self, x: torch.Tensor, within: str = "global") -> torch.Tensor:
        """Posterior weight of every component at ``x`` (the soft-min weights of eq. 11).

        Args:
            x: States of shape ``(..., D)``.
            within: Normalise over all components (``"global"``), within each ensemble member
                (``"member"``, as eq. 12 needs) or within each mode (``"mode"``).

        Returns:
            Responsibilities of shape ``(..., K)``; they sum to one over each group.
        """
        index, n_groups = self._groups(within)
        logits = self.log_weights(within) - self.component_costs(x)  # (..., K)
        norm = segment_logsumexp(logits, index, n_groups)  # (..., G)
        return (logits - norm[..., index]).exp()

    def grad(self, x: torch.Tensor) -> torch.Tensor:
        """Analytic gradient ``∇J*(x) = Σ_k r_k(x) Λ_k (x - μ_k)`` with global responsibilities.

        Args:
            x: States of shape ``(..., D)``.

        Returns:
            Gradients of shape ``(..., D)``.
        """
        resp = self.responsibilities(x)  # (..., K)
        return (resp.unsqueeze(-1) * self.components.grad(x)).sum(-2)

    def mode_grad(self, x: torch.Tensor) -> torch.Tensor:
        """Gradient of every per-mode cost, ``∇J_s(x)``.

        Args:
            x: States of shape ``(..., D)``.

        Returns:
            Gradients of shape ``(..., S, D)``.
        """
        resp = self.responsibilities(x, within="mode")  # (..., K)
        weighted = resp.unsqueeze(-1) * self.components.grad(x)  # (..., K, D)
        out = weighted.new_zeros(*x.shape[:-1], self.n_modes, self.dim)
        return out.index_add(-2, self.components.mode_index, weighted)
