"""The LQR layer in the action path: receding-horizon LQR on the phase-conditioned quadratics.

For an ensemble over ``[x, φ]`` (phase last, as built with
:func:`~torch_eioc.features.phase_augmented_dynamics`), conditioning the components of the
believed mode on the phases still ahead gives a time-varying quadratic cost
(:func:`~torch_eioc.control.phase_lqr_costs`, the most responsible component at every phase).
:class:`PhaseLQRController` feeds it, with the linearised dynamics of the state part and the
control weight ``R``, to :func:`~torch_eioc.lqr.solve_lqr` over the remaining horizon (footnote 1:
the Riccati recursion gives the optimal control together with its feedback gain) and applies the
first control.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from torch_eioc._validation import check_int
from torch_eioc.control.phase import phase_lqr_costs
from torch_eioc.cost import QuadraticCostToGo
from torch_eioc.dynamics import PassiveDynamics
from torch_eioc.ensemble import CostToGoEnsemble, cost_components
from torch_eioc.ilqr import linearize
from torch_eioc.lqr import LQRSolution, solve_lqr

__all__ = ["PhaseLQRController"]


class _Plan(NamedTuple):
    key: tuple[object, ...]
    mode: torch.Tensor  # (N,) long
    K: torch.Tensor  # (N, T, m, n)
    k: torch.Tensor  # (N, T, m)
    steps: torch.Tensor  # (N,) long, the planned horizon of every row
    offset: torch.Tensor  # (N,) long, the steps taken since the row was planned


class PhaseLQRController:
    """Receding-horizon LQR towards the believed mode's phase-conditioned cost-to-go.

    At a state ``[x, φ]`` with mode ``s`` the controller solves, for the remaining
    ``T_i = max(1, round((1 - φ) H))`` steps of a task of ``H`` transitions (phases
    ``min(φ + t/H, 1)``),

    .. code-block:: text

        min_u Σ_{t<T_i} [½ (x_t - r_t)ᵀ Q_t (x_t - r_t) + ½ u_tᵀ R u_t]
              + ½ (x_T - r_T)ᵀ Q_T (x_T - r_T)

    with ``(Q_t, r_t)`` the conditional precision and mean of mode ``s``'s most responsible
    component at phase ``φ_t`` (its terminal pair at the last phase), the dynamics linearised at
    the current state (exact for linear passive dynamics) and optional control bounds. The
    states of a batch are solved together (each with its own mode and horizon: stages past a
    state's horizon carry no cost).

    :meth:`__call__` returns the first control. Without autograd the solution is kept and later
    steps apply its time-varying feedback law ``u = K_j x + k_j`` (clamped to the bounds), which
    for linear dynamics without bounds *is* the solution of the re-solved remaining-horizon
    problem (the principle of optimality); a state is re-solved only when its mode changes, its
    plan is used up, the batch changes or a parameter of the ensemble or the dynamics changes.
    Under autograd every call solves afresh, so the action is differentiable in the ensemble
    parameters (and ``x``) through the analytic gradient of :func:`~torch_eioc.lqr.solve_lqr`.

    Args:
        cost: Ensemble (or components) over ``[x, φ]`` (``D >= 2``, the phase last).
        dynamics: Passive dynamics over the same ``D`` features (no control on the phase).
        horizon: The number of transitions ``H`` from phase 0 to 1.
        u_lower: Lower control bounds ``(Du,)``.
        u_upper: Upper control bounds ``(Du,)``.

    Raises:
        TypeError: If an argument has the wrong type.
        ValueError: If ``D < 2``, the dimensions disagree, ``horizon < 1`` or the bounds have the
            wrong shape or ``u_lower > u_upper``.
    """

    def __init__(
        self,
        cost: CostToGoEnsemble | QuadraticCostToGo,
        dynamics: PassiveDynamics,
        *,
        horizon: int,
        u_lower: torch.Tensor | None = None,
        u_upper: torch.Tensor | None = None,
    ) -> None:
        comps = cost_components(cost)
        if not isinstance(dynamics, PassiveDynamics):
            raise TypeError(f"dynamics must be a PassiveDynamics, got {type(dynamics).__name__}")
        if comps.dim < 2 or dynamics.state_dim != comps.dim:
            raise ValueError(
                f"the cost must be over [x, φ] (D >= 2) with dynamics of the same dimension, got "
                f"D={comps.dim} and dynamics.state_dim={dynamics.state_dim}"
            )
        check_int("horizon", horizon, 1)
        du = dynamics.control_dim
        for name, bound in (("u_lower", u_lower), ("u_upper", u_upper)):
            if bound is not None and (not isinstance(bound, torch.Tensor) or bound.shape != (du,)):
                got = tuple(bound.shape) if isinstance(bound, torch.Tensor) else bound
                raise ValueError(f"{name} must be a tensor of shape (Du,) = ({du},), got {got}")
        if u_lower is not None and u_upper is not None and bool((u_lower > u_upper).any()):
            raise ValueError("u_lower must not exceed u_upper")
        self.cost = cost
        self.components = comps
        self.dynamics = dynamics
        self.horizon = horizon
        self.u_lower = u_lower
        self.u_upper = u_upper
        self._plan: _Plan | None = None

    def reset(self) -> None:
        """Forget the kept solution (a new episode)."""
        self._plan = None

    def _tensors(self) -> list[torch.Tensor]:
        comps, dyn = self.components, self.dynamics
        return [
            comps.mean,
            comps.raw_scale_tril,
            comps.weight_logits,
            comps.mode_index,
            *dyn.parameters(),
            *dyn.buffers(),
        ]

    def _bounds(self, ref: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        lo = None if self.u_lower is None else self.u_lower.to(ref)
        hi = None if self.u_upper is None else self.u_upper.to(ref)
        return lo, hi

    def plan(self, x: torch.Tensor, mode: torch.Tensor) -> LQRSolution:
        """Solve the remaining-horizon LQR of every state.

        Args:
            x: Features ``[x, φ]`` ``(N, D)``.
            mode: The mode of every state, long ``(N,)``.

        Returns:
            The :class:`~torch_eioc.lqr.LQRSolution` over ``T = max_i T_i`` steps with gains
            ``(N, T, Du, D-1)``, the rollout ``x (N, T+1, D-1)``, ``u (N, T, Du)`` and the cost.

        Raises:
            ValueError: If ``x`` or ``mode`` has the wrong shape or a mode is out of range.
        """
        dim = self.components.dim
        if not isinstance(x, torch.Tensor) or x.dim() != 2 or x.shape[-1] != dim:
            got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"x must have shape (N, D) = (N, {dim}), got {got}")
        n_batch = x.shape[0]
        if not isinstance(mode, torch.Tensor) or mode.shape != (n_batch,):
            raise ValueError(f"mode must be a long tensor of shape ({n_batch},)")
        n_modes = self.components.n_modes
        if n_batch and (int(mode.min()) < 0 or int(mode.max()) >= n_modes):
            raise ValueError(f"mode entries must lie in [0, {n_modes}), got {mode.tolist()}")
        state, phase = x[:, :-1], x[:, -1]
        n, H = dim - 1, self.horizon
        steps = torch.round((1.0 - phase.detach().clamp(0.0, 1.0)) * H).long().clamp_min(1)
        T = int(steps.max())
        t = torch.arange(T + 1, device=x.device, dtype=x.dtype)
        phases = (phase.unsqueeze(-1) + t / H).clamp(0.0, 1.0)  # (N, T+1)
        Q = x.new_zeros(n_batch, T, n, n)
        r = x.new_zeros(n_batch, T, n)
        Q_T, r_T = x.new_zeros(n_batch, n, n), x.new_zeros(n_batch, n)
        for s in torch.unique(mode).tolist():  # a loop over the modes present
            rows = (mode == s).nonzero().squeeze(-1)
            costs = phase_lqr_costs(self.cost, phases[rows], mode=int(s))
            Q, r = Q.index_put((rows,), costs.Q), r.index_put((rows,), costs.r)
            Q_T, r_T = Q_T.index_put((rows,), costs.Q_T), r_T.index_put((rows,), costs.r_T)
        live = (t[:T].unsqueeze(0) <= steps.unsqueeze(-1)).to(x.dtype)  # (N, T): t <= T_i
        Q = Q * live[..., None, None]
        Q_T = Q_T * (steps == T).to(x.dtype)[:, None, None]
        dyn = self.dynamics
        du = dyn.control_dim
        needs = torch.is_grad_enabled()
        A_full, _, c_full = linearize(
            lambda z, u: dyn.passive(z), x, x.new_zeros(n_batch, du), create_graph=needs
        )
        A = A_full[:, :n, :n]  # (N, n, n)
        c = c_full[:, :n] + A_full[:, :n, n] * phase.unsqueeze(-1)  # the phase at its value now
        lo, hi = self._bounds(x)
        sol = solve_lqr(
            A.unsqueeze(1).expand(n_batch, T, n, n),
            dyn.B[:n],
            Q,
            dyn.R,
            r=r,
            c=c.unsqueeze(1).expand(n_batch, T, n),
            Q_T=Q_T,
            r_T=r_T,
            x0=state,
            u_lower=None if lo is None else lo.expand(n_batch, T, du),
            u_upper=None if hi is None else hi.expand(n_batch, T, du),
        )
        return sol

    def __call__(self, x: torch.Tensor, mode: torch.Tensor) -> torch.Tensor:
        """The control of every state (see the class docs).

        Args:
            x: Features ``[x, φ]`` ``(N, D)``.
            mode: The mode of every state, long ``(N,)``.

        Returns:
            Controls ``(N, Du)``.
        """
        if torch.is_grad_enabled():
            sol = self.plan(x, mode)
            assert sol.u is not None
            return sol.u[:, 0]
        tensors = self._tensors()
        key = tuple((t.data_ptr(), t._version, t.dtype, t.device) for t in tensors)
        state = x[:, :-1]
        p = self._plan
        if p is None or p.key != key or p.mode.shape != mode.shape:
            stale = torch.ones_like(mode, dtype=torch.bool)
        else:
            stale = (p.mode != mode) | (p.offset >= p.steps)
        if bool(stale.any()):
            rows = stale.nonzero().squeeze(-1)
            sol = self.plan(x[rows], mode[rows])
            T_new = sol.K.shape[-3]
            remaining = torch.round((1.0 - x[rows, -1].clamp(0.0, 1.0)) * self.horizon)
            steps_new = remaining.long().clamp_min(1)
            if p is None or rows.numel() == mode.numel() or T_new > p.K.shape[-3]:
                if rows.numel() != mode.numel():  # a longer plan: re-solve every state
                    self._plan = None
                    return self(x, mode)
                p = _Plan(key, mode.clone(), sol.K, sol.k, steps_new, torch.zeros_like(mode))
            else:
                K = p.K.clone()
                k = p.k.clone()
                K[rows, :T_new], k[rows, :T_new] = sol.K, sol.k
                p = _Plan(
                    key,
                    p.mode.index_put((rows,), mode[rows]),
                    K,
                    k,
                    p.steps.index_put((rows,), steps_new),
                    p.offset.index_put((rows,), torch.zeros_like(rows)),
                )
        assert p is not None
        idx = torch.arange(mode.shape[0], device=mode.device)
        K_j, k_j = p.K[idx, p.offset], p.k[idx, p.offset]  # (N, m, n), (N, m)
        u = (K_j @ state.unsqueeze(-1)).squeeze(-1) + k_j
        lo, hi = self._bounds(x)
        if lo is not None:
            u = torch.maximum(u, lo)
        if hi is not None:
            u = torch.minimum(u, hi)
        self._plan = p._replace(offset=p.offset + 1)
        return u
