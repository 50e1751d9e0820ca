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

from collections.abc import Callable

import torch

from torch_eioc._validation import (
    ValidatedModule,
    all_finite,
    check_overflow,
    logsumexp,
    segment_logsumexp,
)
from torch_eioc.cost import QuadraticCostToGo

__all__ = ["CostToGoEnsemble"]

_WITHIN = ("global", "member", "mode")


class CostToGoEnsemble(ValidatedModule):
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
    def _evaluate(
        self, x: object, within: str, reduce: Callable[[torch.Tensor], torch.Tensor]
    ) -> tuple[torch.Tensor, torch.dtype]:
        """``reduce(log w_k - J_k(x))`` and the result dtype of the dtype rule.

        Evaluated in the module's dtype, and again in float64 (the expansion's dtype) where that
        result is not finite: far from some components a float32 cost overflows while the
        aggregates (``J*``, responsibilities) are still well defined.

        Raises:
            ValueError: If a cost overflows even float64.
        """
        xs, out = self.components._input(x)
        wide = self.components._wide_costs(xs)  # (..., K)
        log_w = self.log_weights(within)
        result = reduce(log_w - wide.to(log_w.dtype))
        if not all_finite(result):
            check_overflow("x", wide, self.n_components)
            result = reduce(log_w.to(wide.dtype) - wide)
        return result, out

    def component_costs(self, x: torch.Tensor) -> torch.Tensor:
        """Per-component costs ``J_k(x)`` of shape ``(..., K)`` for states ``x`` ``(..., D)``.

        Same as ``components(x)``; see :meth:`cost` for the dtype rule and the errors.
        """
        return self.components.forward(x)

    def group_costs(self, x: torch.Tensor, within: str) -> torch.Tensor:
        """Aggregated cost of every group: ``-log Σ_{k ∈ g} (w_k / W_g) e^{-J_k(x)}``.

        Args:
            x: Finite states of shape ``(..., D)``.
            within: ``"global"`` (shape ``(..., 1)``), ``"member"`` (``(..., M)``) or
                ``"mode"`` (``(..., S)``).

        Returns:
            Costs of shape ``(..., G)`` (dtype rule as in :meth:`cost`).

        Raises:
            TypeError: If ``x`` is not a real tensor.
            ValueError: If ``x`` is not ``(..., D)`` or not finite, ``within`` is unknown, or
                a cost overflows the result dtype.
        """
        index, n_groups = self._groups(within)
        costs, out = self._evaluate(x, within, lambda z: -segment_logsumexp(z, index, n_groups))
        return check_overflow("x", costs.to(out), n_groups)

    def cost(self, x: torch.Tensor) -> torch.Tensor:
        """Ensemble cost-to-go ``J*(x)`` of eq. (10).

        Args:
            x: Finite states of shape ``(..., D)``. The result has ``x``'s floating dtype (an
                integer ``x`` is promoted to the ensemble's dtype); the computation runs in the
                ensemble's dtype (the aggregation in float64 where a component cost overflows
                it).

        Returns:
            Costs of shape ``(...)``; ``exp(-J*)`` is a normalised density.

        Raises:
            TypeError: If ``x`` is not a real tensor.
            ValueError: If ``x`` is not ``(..., D)``, holds NaN or infinity, or ``J*(x)``
                overflows the result dtype (``x`` too far from the components for it).
        """
        costs, out = self._evaluate(x, "global", lambda z: -logsumexp(z, dim=-1))
        return check_overflow("x", costs.to(out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Alias of :meth:`cost`: ``J*(x)`` of shape ``(...)`` for ``x`` of shape ``(..., D)``."""
        return self.cost(x)

    def mode_costs(self, x: torch.Tensor) -> torch.Tensor:
        """Per-mode cost-to-go ``J_s(x)``, the observation model of the belief filter (eq. 13).

        Args:
            x: Finite states of shape ``(..., D)`` (dtype rule as in :meth:`cost`).

        Returns:
            Costs of shape ``(..., S)``.

        Raises:
            TypeError: If ``x`` is not a real tensor.
            ValueError: See :meth:`cost`.
        """
        return self.group_costs(x, "mode")

    def responsibilities(self, x: torch.Tensor, within: str = "global") -> torch.Tensor:
        """Posterior weight of every component at ``x`` (the soft-min weights of eq. 11).

        Args:
            x: Finite states of shape ``(..., D)`` (dtype rule as in :meth:`cost`).
            within: Normalise over all components (``"global"``), within each ensemble member
                (``"member"``, as eq. 12 needs) or within each mode (``"mode"``).

        Returns:
            Responsibilities of shape ``(..., K)``; they sum to one over each group.

        Raises:
            TypeError: If ``x`` is not a real tensor.
            ValueError: See :meth:`cost`.
        """
        index, n_groups = self._groups(within)

        def posterior(logits: torch.Tensor) -> torch.Tensor:
            norm = segment_logsumexp(logits, index, n_groups)  # (..., G)
            return (logits - norm[..., index]).exp()

        resp, out = self._evaluate(x, within, posterior)
        return resp.to(out)

    def grad(self, x: torch.Tensor) -> torch.Tensor:
        """Analytic gradient ``∇J*(x) = Σ_k r_k(x) Λ_k (x - μ_k)`` with global responsibilities.

        Args:
            x: Finite states of shape ``(..., D)`` (dtype rule as in :meth:`cost`).

        Returns:
            Gradients of shape ``(..., D)``.

        Raises:
            TypeError: If ``x`` is not a real tensor.
            ValueError: See :meth:`cost`.
        """
        xs, out = self.components._input(x)
        resp = self.responsibilities(xs).to(xs.dtype)  # (..., K)
        grad = (resp.unsqueeze(-1) * self.components._grad(xs)).sum(-2).to(out)
        return check_overflow("x", grad, self.dim)

    def mode_grad(self, x: torch.Tensor) -> torch.Tensor:
        """Gradient of every per-mode cost, ``∇J_s(x)``.

        Args:
            x: Finite states of shape ``(..., D)`` (dtype rule as in :meth:`cost`).

        Returns:
            Gradients of shape ``(..., S, D)``.

        Raises:
            TypeError: If ``x`` is not a real tensor.
            ValueError: See :meth:`cost`.
        """
        xs, out = self.components._input(x)
        resp = self.responsibilities(xs, within="mode").to(xs.dtype)  # (..., K)
        weighted = resp.unsqueeze(-1) * self.components._grad(xs)  # (..., K, D)
        grads = weighted.new_zeros(*xs.shape[:-1], self.n_modes, self.dim)
        grads = grads.index_add(-2, self.components.mode_index, weighted).to(out)
        return check_overflow("x", grads, self.n_modes * self.dim)


def cost_components(cost: object, name: str = "cost") -> QuadraticCostToGo:
    """The components of an ensemble, or a :class:`~torch_eioc.cost.QuadraticCostToGo` itself.

    Args:
        cost: A :class:`CostToGoEnsemble` or a :class:`~torch_eioc.cost.QuadraticCostToGo`.
        name: The argument's name in the error message.

    Returns:
        The ``K`` quadratic components.

    Raises:
        TypeError: If ``cost`` is neither.
    """
    if isinstance(cost, CostToGoEnsemble):
        return cost.components
    if isinstance(cost, QuadraticCostToGo):
        return cost
    raise TypeError(
        f"{name} must be a CostToGoEnsemble or QuadraticCostToGo, got {type(cost).__name__}"
    )
