"""Inverted pendulum of section 6.1: dynamics, exact grid value iteration, demonstrations, metrics.

Conventions (checked against the shipped demonstrations of the original study, see
:func:`load_yin2016_demonstrations`):

* State ``x = [θ, θ̇]``; ``θ = 0`` is hanging down (stable), ``θ = π`` is upright (the target
  ``[π, 0]``). The angle is periodic with period ``2π``.
* Explicit Euler with step ``dt`` (``I = m l²``)::

      θ'  = θ + dt θ̇
      θ̇' = θ̇ + dt (-(g / l) sin θ - b θ̇ / I + u / I),     u clamped to [-u_max, u_max]

  which is the control-affine form of eq. (1), ``x' = f(x) + B u`` with ``B = [[0], [dt / I]]``.
  The original demonstrations satisfy these equations to machine precision with the nine torques
  ``linspace(-5, 5, 9)``.
* The step functions do **not** wrap ``θ`` by default (``wrap=False``): ``f`` stays smooth, so
  consecutive states of a demonstration are consistent with ``f`` (the original trajectories are
  unwrapped too, ``θ`` spans ``[-1.06, 7.34]``). Everything that compares or interpolates angles
  (costs, the value table, :func:`trajectory_error`) treats ``θ`` periodically, and
  :func:`wrap_angle` maps angles to ``[0, 2π)`` where a caller wants the paper's truncation.

Ground truth is computed by :func:`grid_value_iteration`, a generic solver for deterministic
dynamics on a tensor-product grid with multilinear interpolation of the value at the next state
(one sparse transition matrix with ``2^d`` entries per row for all controls; plain value
iteration by default, policy iteration on request); it stops only when the Bellman residual of
the returned table is below ``tol``. Its per-backup work is tiny (about 10⁵ sparse entries on the
default grid), so on a busy shared CPU intra-op threads contend rather than help: the default
grid solves in about 0.45 s with ``torch.set_num_threads(1)``, and was measured 10x slower with
two contended threads.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Literal, NamedTuple

import numpy as np
import torch

from torch_eioc._validation import (
    Spec,
    check_bool,
    check_choice,
    check_finite,
    check_float,
    check_int,
    check_last_dim,
    check_tensor,
    float_data,
    validate_fields,
)
from torch_eioc.data import Demonstrations

if TYPE_CHECKING:
    from torch_eioc.dynamics import PassiveDynamics

__all__ = [
    "ACTION_NAMES",
    "STATE_NAMES",
    "GridValueResult",
    "PendulumParams",
    "PendulumRollout",
    "ValueIterationConfig",
    "ValueIterationResult",
    "accumulated_cost",
    "affine_fit_error",
    "angle_difference",
    "generate_demonstrations",
    "greedy_control",
    "grid_interpolate",
    "grid_value_iteration",
    "interpolate_value",
    "load_yin2016_demonstrations",
    "pearson",
    "pendulum_cost",
    "pendulum_dynamics",
    "pendulum_passive",
    "pendulum_step",
    "reconstruction_error",
    "rollout",
    "spearman",
    "trajectory_error",
    "value_iteration",
    "wrap_angle",
]

_TWO_PI = 2.0 * math.pi
STATE_NAMES = ("theta", "theta_dot")
ACTION_NAMES = ("torque",)
CostName = Literal["quadratic", "paper"]
SolverName = Literal["policy_iteration", "value_iteration"]
_COSTS = ("quadratic", "paper")
_SOLVERS = ("policy_iteration", "value_iteration")


# ---------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class PendulumParams:
    """Physical parameters of the pendulum of section 6.1.

    Attributes:
        m: Mass in kg (positive).
        l: Length in m (positive); the mass sits at the tip, ``I = m l²``.
        b: Joint damping in N m s/rad (non-negative).
        g: Gravity in m/s² (non-negative).
        dt: Euler step in s (positive).
        u_max: Torque saturation in N m (positive): torques are clamped to ``[-u_max, u_max]``.
    """

    m: float = 1.0
    l: float = 0.5  # noqa: E741
    b: float = 0.1
    g: float = 9.81
    dt: float = 0.01
    u_max: float = 5.0

    def __post_init__(self) -> None:
        """Validate the fields against :data:`_PARAMS_SPECS`.

        Raises:
            TypeError: Naming the first field that is not a real number.
            ValueError: Naming the first field that is not finite or out of range.
        """
        validate_fields(self, _PARAMS_SPECS, owner="PendulumParams")

    @property
    def inertia(self) -> float:
        """Moment of inertia ``I = m l²`` in kg m²."""
        return self.m * self.l**2


# ---------------------------------------------------------------------------- dynamics
def wrap_angle(theta: torch.Tensor) -> torch.Tensor:
    """Map angles to ``[0, 2π)``.

    Args:
        theta: Angles of any shape ``(...)``.

    Returns:
        Angles of shape ``(...)`` in ``[0, 2π)`` (exactly; rounding up to ``2π`` is folded to 0).

    Raises:
        TypeError: If ``theta`` is not a real tensor.
        ValueError: If ``theta`` holds NaN or infinity.
    """
    theta = float_data("theta", theta)[0]
    out = torch.remainder(theta, _TWO_PI)
    return torch.where(out >= _TWO_PI, out - _TWO_PI, out)


def angle_difference(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Signed angle difference ``a - b`` wrapped to ``[-π, π)``.

    Args:
        a: Angles of shape ``(...)``.
        b: Angles broadcastable with ``a``.

    Returns:
        Differences of the broadcast shape, in ``[-π, π)``.

    Raises:
        TypeError: If an argument is not a real tensor.
        ValueError: If an argument holds NaN or infinity.
    """
    a = float_data("a", a)[0]
    b = float_data("b", b)[0]
    return wrap_angle(a - b + math.pi) - math.pi


def _check_state(x: torch.Tensor, name: str = "x") -> torch.Tensor:
    """Finite states ``(..., 2)``; integers are promoted to the default dtype (the dtype rule)."""
    value = float_data(name, x)[0]
    check_last_dim(name, value, 2)
    return value


def _as_torque(u: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Torques ``(..., 1)`` from ``u`` given as ``(..., 1)`` or ``(...)`` matching ``x[..., 0]``."""
    u = float_data("u", u)[0]
    if u.dim() > 0 and u.shape[-1] == 1:
        out = u
    elif u.shape == x.shape[:-1]:
        out = u.unsqueeze(-1)
    else:
        raise ValueError(
            f"u must have shape (..., 1) or (...) = {tuple(x.shape[:-1])} matching x "
            f"{tuple(x.shape)}, got {tuple(u.shape)}"
        )
    batch_u, batch_x = tuple(out.shape[:-1]), tuple(x.shape[:-1])
    if any(a != b and 1 not in (a, b) for a, b in zip(batch_u[::-1], batch_x[::-1], strict=False)):
        raise ValueError(f"u batch shape {batch_u} does not broadcast with x batch shape {batch_x}")
    return out.to(dtype=x.dtype)


def pendulum_passive(
    x: torch.Tensor, params: PendulumParams, *, wrap: bool = False
) -> torch.Tensor:
    """Passive dynamics ``f(x)`` of eq. (1) for the pendulum (zero torque, explicit Euler).

    ``f(x) = [θ + dt θ̇, θ̇ + dt (-(g / l) sin θ - b θ̇ / (m l²))]``. It is smooth (and
    differentiable) unless ``wrap=True``.

    Args:
        x: States ``[θ, θ̇]`` of shape ``(..., 2)``.
        params: Pendulum parameters.
        wrap: Map the next angle to ``[0, 2π)`` (discontinuous at the seam).

    Returns:
        Next states of shape ``(..., 2)``.

    Raises:
        ValueError: If ``x`` is not ``(..., 2)``.
    """
    x = _check_state(x)
    theta, omega = x[..., 0], x[..., 1]
    acc = -(params.g / params.l) * torch.sin(theta) - (params.b / params.inertia) * omega
    theta_next = theta + params.dt * omega
    if wrap:
        theta_next = wrap_angle(theta_next)
    return torch.stack([theta_next, omega + params.dt * acc], dim=-1)


def pendulum_step(
    x: torch.Tensor, u: torch.Tensor, params: PendulumParams, *, wrap: bool = False
) -> torch.Tensor:
    """One controlled Euler step ``f(x) + B clamp(u)`` (eq. 1) with torque saturation.

    Args:
        x: States ``[θ, θ̇]`` of shape ``(..., 2)``.
        u: Torques of shape ``(..., 1)`` or ``(...)``; clamped to ``[-u_max, u_max]``. Batch
            dimensions broadcast with those of ``x``.
        params: Pendulum parameters.
        wrap: Map the next angle to ``[0, 2π)``.

    Returns:
        Next states of shape ``(..., 2)`` (the broadcast batch shape).

    Raises:
        ValueError: On bad shapes of ``x`` or ``u``.
    """
    x = _check_state(x)
    torque = _as_torque(u, x).clamp(-params.u_max, params.u_max)[..., 0]  # (...)
    nxt = pendulum_passive(x, params, wrap=wrap)
    gain = params.dt / params.inertia
    omega_next = nxt[..., 1] + gain * torque  # (...) broadcast batch shape
    return torch.stack([nxt[..., 0].expand(omega_next.shape), omega_next], dim=-1)


def pendulum_dynamics(
    params: PendulumParams,
    *,
    sigma2: float = 1.0,
    floor: float = 1e-6,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> PassiveDynamics:
    """The pendulum as a :class:`~torch_eioc.dynamics.PassiveDynamics` (eq. 1).

    ``B = [[0], [dt / (m l²)]]``, ``R = I₁`` and ``Σ0 = σ² B R⁻¹ Bᵀ + floor·I₂``. The angle is a
    deterministic function of the state (``B`` has no angle row), so ``σ² B Bᵀ`` is rank one; the
    ridge ``floor`` (variance, rad²) makes ``Σ0`` full rank. With the defaults the angle noise is
    ``√1e-6 = 1e-3`` rad and the velocity noise ``√(0.04² + 1e-6) ≈ 0.04`` rad/s. Data corrupted
    by state noise of standard deviation ``s`` (0.02 in the paper) makes the observed
    ``θ' - θ - dt θ̇`` noisy with variance about ``2 s²``; pass ``floor`` of that order when the
    likelihood must explain such pairs. ``f`` is :func:`pendulum_passive` without wrapping and
    without torque saturation (``step`` equals :func:`pendulum_step` for ``|u| <= u_max``).

    Args:
        params: Pendulum parameters.
        sigma2: Noise scale ``σ²`` (positive).
        floor: Ridge added to ``Σ0`` (positive).
        dtype: Floating dtype of the buffers.
        device: Device of the buffers.

    Returns:
        The passive dynamics with ``state_dim = 2`` and ``control_dim = 1``.

    Raises:
        ValueError: If ``sigma2`` or ``floor`` is not positive.
    """
    from torch_eioc.dynamics import PassiveDynamics

    if not isinstance(params, PendulumParams):
        raise TypeError(f"params must be PendulumParams, got {type(params).__name__}")
    sigma2 = check_float("sigma2", sigma2, low=0, low_open=True)
    floor = check_float("floor", floor, low=0, low_open=True)
    gain = params.dt / params.inertia
    b_mat = torch.tensor([[0.0], [gain]], dtype=dtype, device=device)  # (2, 1)
    r_mat = torch.eye(1, dtype=dtype, device=device)  # (1, 1)
    return PassiveDynamics(
        partial(pendulum_passive, params=params), b_mat, r_mat, sigma2=sigma2, floor=floor
    )


def pendulum_cost(
    x: torch.Tensor, u: torch.Tensor, params: PendulumParams, *, cost: CostName = "quadratic"
) -> torch.Tensor:
    """Per-step running cost of the pendulum task (already multiplied by ``dt``).

    With ``Δθ = angle_difference(θ, π)`` (so the cost is ``2π``-periodic):

    * ``"quadratic"``: ``dt (Δθ² + θ̇² + u²)``, i.e. ``dt (‖x - [π, 0]‖² + u²)``, the cost the
      original study used to produce its ground truth and demonstrations.
    * ``"paper"``: ``dt (½ Δθ² + ½ u²)``, eq. (14) ``C_pend = ½ (θ - π)²`` plus the control term
      ``½ uᵀ R u`` of eq. (2) with ``R = 1``.

    The torque is clamped to ``[-u_max, u_max]`` first (the cost of the torque actually applied).

    Args:
        x: States of shape ``(..., 2)``.
        u: Torques of shape ``(..., 1)`` or ``(...)``.
        params: Pendulum parameters (``dt``, ``u_max``).
        cost: ``"quadratic"`` or ``"paper"``.

    Returns:
        Costs of shape ``(...)`` (broadcast batch shape).

    Raises:
        ValueError: On bad shapes or an unknown ``cost``.
    """
    x = _check_state(x)
    check_choice("cost", cost, _COSTS)
    torque = _as_torque(u, x).clamp(-params.u_max, params.u_max)[..., 0]
    dtheta = angle_difference(x[..., 0], torch.full_like(x[..., 0], math.pi))
    if cost == "quadratic":
        out = dtheta.square() + x[..., 1].square() + torque.square()
    elif cost == "paper":
        out = 0.5 * dtheta.square() + 0.5 * torque.square()
    else:
        raise ValueError(f"cost must be one of {_COSTS}, got {cost!r}")
    return params.dt * out


# ---------------------------------------------------------------------------- grid solver
class GridValueResult(NamedTuple):
    """Result of :func:`grid_value_iteration`.

    Attributes:
        grids: The ``d`` grids, each ``(n_k,)``.
        periodic: Which dimensions are periodic (their last node is the first one again).
        controls: Candidate controls ``(A, Du)``.
        value: Value table ``(n_1, ..., n_d)`` on the full grid (periodic seams duplicated).
        policy_index: Greedy control index ``(n_1, ..., n_d)`` (long) w.r.t. ``value``.
        iterations: Number of Bellman backups (greedy improvements) performed.
        residual: ``max |T V - V|`` of the returned table (max-norm Bellman residual).
        converged: Whether ``residual < tol``.
    """

    grids: tuple[torch.Tensor, ...]
    periodic: tuple[bool, ...]
    controls: torch.Tensor
    value: torch.Tensor
    policy_index: torch.Tensor
    iterations: int
    residual: float
    converged: bool


def _check_grids(
    grids: Sequence[torch.Tensor], periodic: Sequence[bool] | None
) -> tuple[tuple[torch.Tensor, ...], tuple[bool, ...]]:
    if len(grids) == 0:
        raise ValueError("grids must hold at least one 1-D grid, got none")
    out = []
    for k, grid in enumerate(grids):
        check_tensor(f"grids[{k}]", grid)
        if grid.dim() != 1 or grid.shape[0] < 2:
            raise ValueError(
                f"grids[{k}] must have shape (n,) with n >= 2, got {tuple(grid.shape)}"
            )
        if not grid.is_floating_point():
            raise TypeError(f"grids[{k}] must have a floating dtype, got {grid.dtype}")
        check_finite(f"grids[{k}]", grid)
        if not bool((grid[1:] > grid[:-1]).all()):
            raise ValueError(f"grids[{k}] must be strictly increasing")
        out.append(grid.contiguous())
    flags = tuple(False for _ in out) if periodic is None else tuple(bool(p) for p in periodic)
    if len(flags) != len(out):
        raise ValueError(f"periodic must have {len(out)} entries (one per grid), got {len(flags)}")
    for k, (grid, flag) in enumerate(zip(out, flags, strict=True)):
        if flag and grid.shape[0] < 3:
            raise ValueError(f"periodic grids[{k}] needs n >= 3 nodes, got {grid.shape[0]}")
    return tuple(out), flags


def _interp_weights(
    grids: tuple[torch.Tensor, ...], periodic: tuple[bool, ...], x: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Multilinear interpolation stencil into the flattened *unique* grid nodes.

    Non-periodic coordinates are clamped to the grid; periodic ones are reduced modulo the period
    ``grid[-1] - grid[0]`` and the last node is identified with the first.

    Returns:
        ``(index, weight)``, both of shape ``(..., 2^d)``; ``index`` (long) into the row-major
        flattening of the unique nodes, ``weight`` non-negative and summing to one.
    """
    lows, highs, fracs, sizes = [], [], [], []
    for k, (grid, flag) in enumerate(zip(grids, periodic, strict=True)):
        n = grid.shape[0]
        xk = x[..., k]
        if flag:
            period = grid[-1] - grid[0]
            xk = grid[0] + torch.remainder(xk - grid[0], period)
            xk = torch.where(xk >= grid[-1], grid[0], xk)
        else:
            xk = torch.minimum(torch.maximum(xk, grid[0]), grid[-1])
        lo = (torch.searchsorted(grid, xk.contiguous(), right=True) - 1).clamp(0, n - 2)
        g_lo, g_hi = grid[lo], grid[lo + 1]
        frac = ((xk - g_lo) / (g_hi - g_lo)).clamp(0.0, 1.0)
        n_unique = n - 1 if flag else n
        hi = torch.remainder(lo + 1, n_unique) if flag else lo + 1
        lows.append(lo)
        highs.append(hi)
        fracs.append(frac)
        sizes.append(n_unique)
    strides = [math.prod(sizes[k + 1 :]) for k in range(len(sizes))]
    index_list, weight_list = [], []
    for corner in range(2 ** len(grids)):
        idx = torch.zeros_like(lows[0])
        w = torch.ones_like(fracs[0])
        for k in range(len(grids)):
            if (corner >> (len(grids) - 1 - k)) & 1:
                idx = idx + highs[k] * strides[k]
                w = w * fracs[k]
            else:
                idx = idx + lows[k] * strides[k]
                w = w * (1.0 - fracs[k])
        index_list.append(idx)
        weight_list.append(w)
    return torch.stack(index_list, dim=-1), torch.stack(weight_list, dim=-1)


def _unique_values(value: torch.Tensor, periodic: tuple[bool, ...]) -> torch.Tensor:
    """Drop the duplicated seam of periodic dimensions and flatten ``(n_1, ..., n_d)``."""
    index = tuple(slice(0, -1) if flag else slice(None) for flag in periodic)
    return value[index].reshape(-1)


def _full_values(
    flat: torch.Tensor, sizes: Sequence[int], periodic: tuple[bool, ...]
) -> torch.Tensor:
    """Inverse of :func:`_unique_values`: reshape and append the periodic seams."""
    out = flat.reshape(*sizes)
    for k, flag in enumerate(periodic):
        if flag:
            out = torch.cat([out, out.narrow(k, 0, 1)], dim=k)
    return out


def grid_interpolate(
    value: torch.Tensor,
    grids: Sequence[torch.Tensor],
    x: torch.Tensor,
    *,
    periodic: Sequence[bool] | None = None,
) -> torch.Tensor:
    """Multilinear interpolation of a grid table (clamped, or periodic per dimension).

    Args:
        value: Table of shape ``(n_1, ..., n_d)`` on the tensor-product grid; along periodic
            dimensions its last slice must equal its first.
        grids: ``d`` strictly increasing grids, each ``(n_k,)``.
        x: Query points of shape ``(..., d)``.
        periodic: Per-dimension periodicity (default: none).

    Returns:
        Interpolated values of shape ``(...)``.

    Raises:
        ValueError: On mismatched shapes.
    """
    grid_t, flags = _check_grids(grids, periodic)
    value = float_data("value", value)[0]
    x = float_data("x", x)[0]
    sizes = tuple(int(g.shape[0]) for g in grid_t)
    if tuple(value.shape) != sizes:
        raise ValueError(
            f"value must have shape {sizes} (the grid sizes), got {tuple(value.shape)}"
        )
    check_last_dim("x", x, len(grid_t))
    index, weight = _interp_weights(grid_t, flags, x.to(grid_t[0].dtype))
    flat = _unique_values(value, flags)
    return (flat[index] * weight).sum(-1)


def _csr(index: torch.Tensor, weight: torch.Tensor, n_cols: int) -> torch.Tensor:
    """Row-stochastic sparse matrix ``(R, n_cols)`` with ``index``/``weight`` ``(R, K)`` rows."""
    n_rows, k = index.shape
    crow = torch.arange(0, n_rows * k + 1, k, device=index.device, dtype=torch.int64)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*Sparse CSR tensor support.*")
        warnings.filterwarnings("ignore", message=".*Sparse invariant checks.*")
        return torch.sparse_csr_tensor(
            crow,
            index.reshape(-1),
            weight.reshape(-1),
            size=(n_rows, n_cols),
            check_invariants=False,
        )


def grid_value_iteration(
    step_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    cost_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    grids: Sequence[torch.Tensor],
    controls: torch.Tensor,
    *,
    discount: float,
    periodic: Sequence[bool] | None = None,
    tol: float = 1e-6,
    max_iters: int = 100_000,
    method: SolverName = "value_iteration",
    max_dense_states: int = 4096,
    eval_sweeps: int = 200,
    progress: bool = True,
) -> GridValueResult:
    """Discounted optimal cost-to-go of a deterministic system on a grid (Bellman optimality).

    Solves ``V(x_i) = min_a c(x_i, u_a) + γ Ṽ(step(x_i, u_a))`` at every unique grid node, where
    ``Ṽ`` is the multilinear interpolation of the node values (next states clamped to the grid,
    periodic dimensions wrapped). This is an MDP whose transition rows have ``2^d`` entries; all
    ``A`` controls share one sparse ``(A S, S)`` matrix, so each backup is a single sparse
    mat-vec. ``method="value_iteration"`` (default) iterates the backup from ``V = 0``;
    ``"policy_iteration"`` evaluates every greedy policy, exactly by a dense solve of
    ``(I - γ P_π) V = c_π`` when ``S <= max_dense_states`` and otherwise by ``eval_sweeps``
    sweeps (modified policy iteration), and reaches the fixed point to round-off. Plain value
    iteration is the faster of the two when the running cost vanishes at an attracting target
    (the pendulum: 906 backups, well under a second, on the default 51 x 51 grid, because
    ``γⁿ Pⁿ c`` decays with the closed-loop dynamics, not just with ``γⁿ``); policy iteration
    needs few improvements but one ``O(S³)`` solve each. Either way the loop stops only when the
    max-norm Bellman residual of the current table is below ``tol``; that table and its greedy
    policy are returned (the table is then within ``tol / (1 - γ)`` of the fixed point).

    Args:
        step_fn: Dynamics, mapping states ``(..., d)`` and controls ``(..., Du)`` (same batch
            shape) to next states ``(..., d)``.
        cost_fn: Running cost, mapping states ``(..., d)`` and controls ``(..., Du)`` to ``(...)``.
        grids: ``d`` strictly increasing grids, each ``(n_k,)``; a periodic grid spans exactly one
            period (its last node is its first node shifted by the period).
        controls: Candidate controls of shape ``(A, Du)``.
        discount: Discount ``γ`` in ``(0, 1)``.
        periodic: Per-dimension periodicity (default: none).
        tol: Bellman-residual tolerance (positive); float32 tables cannot reach much below
            ``1e-7 max |V|``.
        max_iters: Maximum number of backups (positive).
        method: ``"policy_iteration"`` or ``"value_iteration"``.
        max_dense_states: Largest number of unique nodes evaluated by a dense solve.
        eval_sweeps: Evaluation sweeps per improvement when the dense solve is not used.
        progress: Show a ``tqdm`` bar (if ``tqdm`` is installed).

    Returns:
        The solution; ``converged`` is ``False`` if ``max_iters`` ran out first.

    Raises:
        ValueError: On bad grids, controls or options, or a non-finite dynamics/cost output.
    """
    grid_t, flags = _check_grids(grids, periodic)
    check_tensor("controls", controls)
    if controls.dim() != 2 or controls.shape[0] < 1:
        raise ValueError(
            f"controls must have shape (A, Du) with A >= 1, got {tuple(controls.shape)}"
        )
    if not 0.0 < discount < 1.0:
        raise ValueError(f"discount must be in (0, 1), got {discount}")
    if not tol > 0:
        raise ValueError(f"tol must be positive, got {tol}")
    if max_iters < 1 or eval_sweeps < 1:
        raise ValueError(f"max_iters and eval_sweeps must be >= 1, got {max_iters}, {eval_sweeps}")
    if method not in _SOLVERS:
        raise ValueError(f"method must be one of {_SOLVERS}, got {method!r}")
    dtype, device = grid_t[0].dtype, grid_t[0].device
    controls = controls.to(dtype=dtype, device=device)
    sizes = [int(g.shape[0]) - int(f) for g, f in zip(grid_t, flags, strict=True)]
    n_states, n_actions, dim = math.prod(sizes), int(controls.shape[0]), len(grid_t)

    mesh = torch.meshgrid(
        *[g[:n] for g, n in zip(grid_t, sizes, strict=True)], indexing="ij"
    )  # d x (n_1, ..., n_d)
    nodes = torch.stack([m.reshape(-1) for m in mesh], dim=-1)  # (S, d)
    x_sa = nodes.unsqueeze(0).expand(n_actions, n_states, dim)  # (A, S, d)
    u_sa = controls.unsqueeze(1).expand(n_actions, n_states, controls.shape[1])  # (A, S, Du)
    nxt = step_fn(x_sa, u_sa)  # (A, S, d)
    cost = cost_fn(x_sa, u_sa)  # (A, S)
    if nxt.shape != x_sa.shape or cost.shape != x_sa.shape[:-1]:
        raise ValueError(
            f"step_fn must return {tuple(x_sa.shape)} and cost_fn {tuple(x_sa.shape[:-1])}, got "
            f"{tuple(nxt.shape)} and {tuple(cost.shape)}"
        )
    check_finite("step_fn output", nxt)
    check_finite("cost_fn output", cost)
    index, weight = _interp_weights(grid_t, flags, nxt.to(dtype))  # (A, S, K)
    cost_flat = cost.to(dtype).reshape(-1)  # (A S,)
    trans = _csr(
        index.reshape(n_actions * n_states, -1), weight.reshape(n_actions * n_states, -1), n_states
    )
    states = torch.arange(n_states, device=device)

    bar = None
    if progress:
        try:
            from tqdm.auto import tqdm
        except ImportError:  # pragma: no cover - tqdm is optional
            tqdm = None
        if tqdm is not None:
            bar = tqdm(total=max_iters, desc=f"grid {method}", leave=False)

    value = torch.zeros(n_states, dtype=dtype, device=device)
    residual, iterations, converged = math.inf, 0, False
    policy = torch.zeros(n_states, dtype=torch.long, device=device)
    try:
        while iterations < max_iters:
            q = torch.addmv(cost_flat, trans, value, alpha=discount).view(n_actions, n_states)
            policy = q.argmin(0)  # (S,)
            backup = q.gather(0, policy.unsqueeze(0)).squeeze(0)  # (S,)
            residual = float((backup - value).abs().max())
            iterations += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(residual=f"{residual:.2e}", refresh=False)
            if not math.isfinite(residual):
                raise ValueError("value iteration diverged (non-finite Bellman residual)")
            if residual < tol:
                converged = True
                break
            if iterations >= max_iters:
                break
            if method == "value_iteration":
                value = backup
                continue
            idx_pi = index[policy, states]  # (S, K)
            w_pi = weight[policy, states]  # (S, K)
            c_pi = cost[policy, states].to(dtype)  # (S,)
            if n_states <= max_dense_states:
                system = torch.zeros(n_states, n_states, dtype=dtype, device=device)
                rows = states.unsqueeze(-1).expand_as(idx_pi)
                system.index_put_((rows, idx_pi), -discount * w_pi, accumulate=True)
                system.diagonal().add_(1.0)
                value = torch.linalg.solve(system, c_pi)
            else:
                p_pi = _csr(idx_pi, w_pi, n_states)
                value = backup
                for _ in range(eval_sweeps):
                    value = torch.addmv(c_pi, p_pi, value, alpha=discount)
    finally:
        if bar is not None:
            bar.close()
    # ``value`` is the table whose backup gave ``residual`` and ``policy``.
    return GridValueResult(
        grids=grid_t,
        periodic=flags,
        controls=controls,
        value=_full_values(value, sizes, flags),
        policy_index=_full_values(policy, sizes, flags),
        iterations=iterations,
        residual=residual,
        converged=converged,
    )


# ---------------------------------------------------------------------------- pendulum VI
@dataclass(frozen=True)
class ValueIterationConfig:
    """Grid, cost and solver settings of the pendulum ground truth (section 6.1).

    The defaults reproduce the original study: a 51 x 51 grid over ``[0, 2π] x [-10, 10]``, nine
    torques ``linspace(-u_max, u_max, 9)`` and discount 0.999.

    Attributes:
        n_theta: Angle nodes over ``[0, 2π]`` including both ends (``0`` and ``2π`` are one node,
            so ``n_theta - 1`` are unique); at least 3.
        n_omega: Velocity nodes over ``[-omega_max, omega_max]``; at least 2.
        omega_max: Velocity bound in rad/s (positive); next velocities are clamped to it.
        n_torques: Number of torque levels ``linspace(-u_max, u_max, n_torques)``; at least 2.
        discount: Discount ``γ`` in ``(0, 1)``.
        cost: ``"quadratic"`` or ``"paper"``, see :func:`pendulum_cost`.
        tol: Bellman-residual tolerance (max norm, positive).
        max_iters: Maximum number of backups (positive).
        method: ``"value_iteration"`` (fastest here) or ``"policy_iteration"``.
        progress: Show a ``tqdm`` bar.
    """

    n_theta: int = 51
    n_omega: int = 51
    omega_max: float = 10.0
    n_torques: int = 9
    discount: float = 0.999
    cost: CostName = "quadratic"
    tol: float = 1e-6
    max_iters: int = 100_000
    method: SolverName = "value_iteration"
    progress: bool = True

    def __post_init__(self) -> None:
        """Validate the fields against :data:`_VI_SPECS`.

        Raises:
            TypeError: Naming the first field of the wrong type.
            ValueError: Naming the first field out of range.
        """
        validate_fields(self, _VI_SPECS, owner="ValueIterationConfig")


_POSITIVE = Spec("float", low=0, low_open=True)
_PARAMS_SPECS = {
    "m": _POSITIVE,
    "l": _POSITIVE,
    "b": Spec("float", low=0),
    "g": Spec("float", low=0),
    "dt": _POSITIVE,
    "u_max": _POSITIVE,
}
_VI_SPECS = {
    "n_theta": Spec("int", low=3),
    "n_omega": Spec("int", low=2),
    "omega_max": _POSITIVE,
    "n_torques": Spec("int", low=2),
    "discount": Spec("float", low=0, high=1, low_open=True, high_open=True),
    "cost": Spec("choice", choices=_COSTS),
    "tol": _POSITIVE,
    "max_iters": Spec("int", low=1),
    "method": Spec("choice", choices=_SOLVERS),
    "progress": Spec("bool"),
}


class ValueIterationResult(NamedTuple):
    """Ground-truth cost-to-go of the pendulum on its grid.

    Attributes:
        theta_grid: Angles ``(n_theta,)`` over ``[0, 2π]`` (the last equals the first mod ``2π``).
        omega_grid: Velocities ``(n_omega,)`` over ``[-omega_max, omega_max]``.
        value: Optimal cost-to-go ``(n_theta, n_omega)``; ``value[-1] == value[0]``.
        policy: Greedy torque ``(n_theta, n_omega)`` w.r.t. ``value``.
        iterations: Number of Bellman backups.
        residual: Max-norm Bellman residual of ``value``.
        converged: Whether ``residual < tol``.
        torques: The torque levels ``(n_torques,)``.
        discount: The discount ``γ``.
        cost: The running cost name (see :func:`pendulum_cost`).
    """

    theta_grid: torch.Tensor
    omega_grid: torch.Tensor
    value: torch.Tensor
    policy: torch.Tensor
    iterations: int
    residual: float
    converged: bool
    torques: torch.Tensor
    discount: float
    cost: CostName


def value_iteration(
    params: PendulumParams,
    cfg: ValueIterationConfig | None = None,
    *,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> ValueIterationResult:
    """Optimal discounted cost-to-go of the discretised pendulum (section 6.1, Fig. 7b).

    Bellman optimality ``V(x) = min_u c(x, u) + γ Ṽ(x')`` on the grid with bilinear ``Ṽ``,
    ``θ`` periodic and ``θ̇`` clamped; see :func:`grid_value_iteration`.

    Args:
        params: Pendulum parameters.
        cfg: Grid, cost and solver settings (defaults if ``None``).
        dtype: Floating dtype of the computation.
        device: Device of the computation.

    Returns:
        The value table, greedy policy and convergence report.

    Raises:
        ValueError: If the dynamics or cost produce non-finite values.
    """
    cfg = ValueIterationConfig() if cfg is None else cfg
    theta = torch.linspace(0.0, _TWO_PI, cfg.n_theta, dtype=dtype, device=device)
    omega = torch.linspace(-cfg.omega_max, cfg.omega_max, cfg.n_omega, dtype=dtype, device=device)
    torques = torch.linspace(-params.u_max, params.u_max, cfg.n_torques, dtype=dtype, device=device)
    res = grid_value_iteration(
        partial(pendulum_step, params=params),
        partial(pendulum_cost, params=params, cost=cfg.cost),
        (theta, omega),
        torques.unsqueeze(-1),
        discount=cfg.discount,
        periodic=(True, False),
        tol=cfg.tol,
        max_iters=cfg.max_iters,
        method=cfg.method,
        progress=cfg.progress,
    )
    return ValueIterationResult(
        theta_grid=theta,
        omega_grid=omega,
        value=res.value,
        policy=torques[res.policy_index],
        iterations=res.iterations,
        residual=res.residual,
        converged=res.converged,
        torques=torques,
        discount=cfg.discount,
        cost=cfg.cost,
    )


def interpolate_value(result: ValueIterationResult, x: torch.Tensor) -> torch.Tensor:
    """Bilinear interpolation of the value table (``θ`` periodic, ``θ̇`` clamped to the grid).

    Args:
        result: A :func:`value_iteration` result.
        x: States of shape ``(..., 2)``.

    Returns:
        Values of shape ``(...)``.

    Raises:
        ValueError: If ``x`` is not ``(..., 2)``.
    """
    x = _check_state(x)
    return grid_interpolate(
        result.value, (result.theta_grid, result.omega_grid), x, periodic=(True, False)
    )


def greedy_control(
    result: ValueIterationResult, x: torch.Tensor, params: PendulumParams
) -> torch.Tensor:
    """Greedy torque by one-step lookahead: ``argmin_u c(x, u) + γ Ṽ(step(x, u))``.

    The minimum is over the result's torque levels (the action set of the value iteration); at
    grid nodes this reproduces ``result.policy`` (up to ties).

    Args:
        result: A :func:`value_iteration` result.
        x: States of shape ``(..., 2)`` (any angle; it is treated periodically).
        params: Pendulum parameters (the same as for the value iteration).

    Returns:
        Torques of shape ``(..., 1)``.

    Raises:
        ValueError: If ``x`` is not ``(..., 2)``.
    """
    x = _check_state(x)
    torques = result.torques.to(dtype=x.dtype, device=x.device)  # (A,)
    xs = x.unsqueeze(-2)  # (..., 1, 2)
    us = torques.unsqueeze(-1)  # (A, 1)
    nxt = pendulum_step(xs, us, params)  # (..., A, 2)
    q = pendulum_cost(xs, us, params, cost=result.cost) + result.discount * interpolate_value(
        result, nxt
    )  # (..., A)
    return torques[q.argmin(-1)].unsqueeze(-1)


# ---------------------------------------------------------------------------- demonstrations
class PendulumRollout(NamedTuple):
    """Pendulum trajectories from :func:`rollout`.

    Attributes:
        states: States ``(..., T+1, 2)``.
        actions: Torques ``(..., T, 1)``.
    """

    states: torch.Tensor
    actions: torch.Tensor


def rollout(
    result: ValueIterationResult, x0: torch.Tensor, horizon: int, params: PendulumParams
) -> PendulumRollout:
    """Roll out the greedy policy of :func:`greedy_control` (batched; a loop over time only).

    Args:
        result: A :func:`value_iteration` result.
        x0: Initial states of shape ``(..., 2)``.
        horizon: Number of steps ``T`` (non-negative).
        params: Pendulum parameters.

    Returns:
        States ``(..., T+1, 2)`` (angles unwrapped) and torques ``(..., T, 1)``.

    Raises:
        ValueError: On a bad ``x0`` or ``horizon``.
    """
    x0 = _check_state(x0, "x0")
    check_int("horizon", horizon, 0)
    states, actions = [x0], []
    x = x0
    for _ in range(horizon):
        u = greedy_control(result, x, params)  # (..., 1)
        x = pendulum_step(x, u, params)
        states.append(x)
        actions.append(u)
    acts = torch.stack(actions, dim=-2) if actions else x0.new_zeros(*x0.shape[:-1], 0, 1)
    return PendulumRollout(states=torch.stack(states, dim=-2), actions=acts)


def generate_demonstrations(
    params: PendulumParams,
    vi_result: ValueIterationResult,
    *,
    n_trajectories: int = 200,
    horizon: int = 100,
    noise_std: float = 0.02,
    n_train: int = 150,
    omega0_max: float | None = None,
    wrap: bool = False,
    generator: torch.Generator | None = None,
) -> tuple[Demonstrations, Demonstrations]:
    """Demonstrations of section 6.1: greedy rollouts of the value-iteration policy.

    Initial states are ``θ₀ ~ U[0, 2π)`` and ``θ̇₀ ~ U[-omega0_max, omega0_max]`` (default: the
    whole velocity grid, as in the original study, whose shipped trajectories start with
    velocities spanning ``[-10, 10]``). Trajectories are rolled out noise-free; the first
    ``n_train`` form the training set, whose states are then corrupted by i.i.d. Gaussian noise
    of standard deviation ``noise_std`` ("the training dataset is corrupted by an additive noise
    with a standard deviation of 0.02"); the actions and the test set are left clean.

    Args:
        params: Pendulum parameters.
        vi_result: Ground truth from :func:`value_iteration`.
        n_trajectories: Number ``N`` of trajectories (positive).
        horizon: Steps ``T`` per trajectory (positive; the paper uses 100).
        noise_std: Standard deviation of the training-state noise (non-negative).
        n_train: Number of training trajectories, in ``[1, N - 1]``.
        omega0_max: Bound of the initial velocities (default: ``vi_result.omega_grid[-1]``).
        wrap: Map all angles to ``[0, 2π)`` (after the noise), like the paper's truncation.
        generator: Random generator for the initial states and the noise.

    Returns:
        ``(train, test)`` :class:`~torch_eioc.data.Demonstrations`: states
        ``(n_train, T+1, 2)`` / ``(N - n_train, T+1, 2)``, torques ``(n_train, T, 1)`` /
        ``(N - n_train, T, 1)``, ``state_names = ("theta", "theta_dot")``,
        ``action_names = ("torque",)`` and ``fps = 1 / dt``.

    Raises:
        ValueError: On out-of-range arguments.
    """
    check_int("n_trajectories", n_trajectories, 2)
    check_int("horizon", horizon, 1)
    if isinstance(n_train, int) and not isinstance(n_train, bool):
        if not 1 <= n_train <= n_trajectories - 1:
            raise ValueError(f"n_train must be in [1, {n_trajectories - 1}], got {n_train}")
    check_int("n_train", n_train, 1, n_trajectories - 1)
    noise_std = check_float("noise_std", noise_std, low=0)
    check_bool("wrap", wrap)
    if omega0_max is not None:
        check_float("omega0_max", omega0_max, low=0)
    grid = vi_result.omega_grid
    bound = float(grid[-1]) if omega0_max is None else omega0_max
    if not bound >= 0:
        raise ValueError(f"omega0_max must be non-negative, got {omega0_max}")
    dtype, device = grid.dtype, grid.device
    rand = torch.rand(n_trajectories, 2, dtype=dtype, device=device, generator=generator)
    x0 = torch.stack([wrap_angle(_TWO_PI * rand[:, 0]), bound * (2.0 * rand[:, 1] - 1.0)], dim=-1)
    demos = rollout(vi_result, x0, horizon, params)
    train_states = demos.states[:n_train]
    if noise_std > 0:
        noise = torch.randn(train_states.shape, dtype=dtype, device=device, generator=generator)
        train_states = train_states + noise_std * noise
    test_states = demos.states[n_train:]
    if wrap:
        train_states = torch.cat([wrap_angle(train_states[..., :1]), train_states[..., 1:]], -1)
        test_states = torch.cat([wrap_angle(test_states[..., :1]), test_states[..., 1:]], -1)
    return (
        Demonstrations(
            states=train_states,
            actions=demos.actions[:n_train],
            state_names=STATE_NAMES,
            action_names=ACTION_NAMES,
            fps=1.0 / params.dt,
        ),
        Demonstrations(
            states=test_states,
            actions=demos.actions[n_train:],
            state_names=STATE_NAMES,
            action_names=ACTION_NAMES,
            fps=1.0 / params.dt,
        ),
    )


def load_yin2016_demonstrations(
    path: str | Path,
    *,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Load the original study's pendulum demonstrations (``trajectories.npz``).

    The file holds a single float64 array ``trajectories`` of shape ``(200, 201, 2)``: 200
    noise-free greedy rollouts of 200 Euler steps from the original value iteration (states
    ``[θ, θ̇]``, angles unwrapped, ``θ ∈ [-1.06, 7.34]``, ``θ̇ ∈ [-10, 9.98]``); no controls are
    stored (they are recoverable from consecutive states and lie on ``linspace(-5, 5, 9)``).
    Data: Hang Yin, EPFL LASA, ``epfl-lasa/ensemble_ioc`` (BSD 2-Clause, licence kept beside
    the file).

    Args:
        path: The ``.npz`` file, or a directory holding ``trajectories.npz``.
        dtype: Floating dtype of the result.
        device: Device of the result.

    Returns:
        States of shape ``(200, 201, 2)``.

    Raises:
        FileNotFoundError: If the file does not exist.
        ValueError: If it lacks a ``trajectories`` array of shape ``(N, T+1, 2)``.
    """
    file = Path(path)
    if file.is_dir():
        file = file / "trajectories.npz"
    if not file.is_file():
        raise FileNotFoundError(f"path must name trajectories.npz or its directory, got {file}")
    with np.load(file, allow_pickle=False) as data:
        if "trajectories" not in data.files:
            raise ValueError(f"{file} must hold an array 'trajectories', found {data.files}")
        array = np.asarray(data["trajectories"])
    if array.ndim != 3 or array.shape[-1] != 2:
        raise ValueError(f"'trajectories' must have shape (N, T+1, 2), got {array.shape}")
    return torch.from_numpy(array).to(dtype=dtype, device=device)


# ---------------------------------------------------------------------------- metrics
def _check_pair(
    name_a: str, a: torch.Tensor, name_b: str, b: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    a, out_a = float_data(name_a, a)
    b, out_b = float_data(name_b, b)
    dtype = torch.promote_types(out_a, out_b)
    a, b = a.to(dtype), b.to(dtype)
    if a.shape != b.shape or a.dim() == 0:
        raise ValueError(
            f"{name_a} and {name_b} must have the same shape (..., G), got {tuple(a.shape)} "
            f"and {tuple(b.shape)}"
        )
    return a, b


def reconstruction_error(learned: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Cost-to-go reconstruction error of section 6.1 (Fig. 10).

    "The sum of errors between the estimated value and the ground truth, both of which deduct
    lowest values": ``Σ_g |(l_g - min l) - (t_g - min t)|``.

    Args:
        learned: Estimated values of shape ``(..., G)``.
        truth: Ground-truth values of shape ``(..., G)``.

    Returns:
        Errors of shape ``(...)``.

    Raises:
        ValueError: If the two inputs do not have the same shape ``(..., G)``.
    """
    learned, truth = _check_pair("learned", learned, "truth", truth)
    lo = learned - learned.amin(-1, keepdim=True)
    tr = truth - truth.amin(-1, keepdim=True)
    return (lo - tr).abs().sum(-1)


def pearson(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pearson correlation along the last axis.

    Args:
        a: Samples of shape ``(..., G)``, ``G >= 2``.
        b: Samples of shape ``(..., G)``.

    Returns:
        Correlations of shape ``(...)``; ``NaN`` is never returned: a constant input gives 0.

    Raises:
        ValueError: If the two inputs do not have the same shape ``(..., G)``.
    """
    a, b = _check_pair("a", a, "b", b)
    ac = a - a.mean(-1, keepdim=True)
    bc = b - b.mean(-1, keepdim=True)
    num = (ac * bc).sum(-1)
    den = (ac.square().sum(-1) * bc.square().sum(-1)).sqrt()
    safe = torch.where(den > 0, den, torch.ones_like(den))
    return torch.where(den > 0, num / safe, torch.zeros_like(num)).clamp(-1.0, 1.0)


def _average_ranks(a: torch.Tensor) -> torch.Tensor:
    """Ranks ``1..G`` along the last axis, ties receiving the mean of their ranks."""
    sorted_a = a.sort(-1).values.contiguous()
    query = a.contiguous()
    left = torch.searchsorted(sorted_a, query, right=False)
    right = torch.searchsorted(sorted_a, query, right=True)
    return (left + right + 1).to(a.dtype) / 2.0


def spearman(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Spearman rank correlation along the last axis (ties get average ranks).

    Args:
        a: Samples of shape ``(..., G)``.
        b: Samples of shape ``(..., G)``.

    Returns:
        Correlations of shape ``(...)`` (0 for a constant input).

    Raises:
        ValueError: If the two inputs do not have the same shape ``(..., G)``.
    """
    a, b = _check_pair("a", a, "b", b)
    return pearson(_average_ranks(a), _average_ranks(b))


def affine_fit_error(learned: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Mean absolute error after the least-squares affine fit ``truth ≈ α learned + β``.

    A cost-to-go is identifiable only up to scale and offset under some models; this error
    ignores both.

    Args:
        learned: Estimated values of shape ``(..., G)``.
        truth: Ground-truth values of shape ``(..., G)``.

    Returns:
        Errors of shape ``(...)`` (a constant ``learned`` is fitted by its mean).

    Raises:
        ValueError: If the two inputs do not have the same shape ``(..., G)``.
    """
    learned, truth = _check_pair("learned", learned, "truth", truth)
    lc = learned - learned.mean(-1, keepdim=True)
    tc = truth - truth.mean(-1, keepdim=True)
    var = lc.square().sum(-1, keepdim=True)
    safe = torch.where(var > 0, var, torch.ones_like(var))
    slope = torch.where(var > 0, (lc * tc).sum(-1, keepdim=True) / safe, torch.zeros_like(var))
    return (slope * lc - tc).abs().mean(-1)


def trajectory_error(trajectory: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Mean state distance between trajectories (section 6.1, Fig. 12 and Table 1).

    The paper reports "the difference between the optimal trajectory and the realized one"
    without a formula; we use the time-averaged Euclidean distance
    ``1/(T+1) Σ_t ‖[Δθ_t, θ̇_t - θ̇ʳ_t]‖₂`` with ``Δθ_t`` wrapped to ``[-π, π)``.

    Args:
        trajectory: States of shape ``(..., T+1, 2)``.
        reference: States of shape ``(..., T+1, 2)``.

    Returns:
        Errors of shape ``(...)`` (average over trajectories for the paper's mean ± std).

    Raises:
        ValueError: If the two inputs do not have the same shape ``(..., G)``.
    """
    trajectory, reference = _check_pair("trajectory", trajectory, "reference", reference)
    trajectory = _check_state(trajectory, "trajectory")
    if trajectory.dim() < 2:
        raise ValueError(f"trajectory must have shape (..., T+1, 2), got {tuple(trajectory.shape)}")
    dtheta = angle_difference(trajectory[..., 0], reference[..., 0])
    domega = trajectory[..., 1] - reference[..., 1]
    return torch.sqrt(dtheta.square() + domega.square()).mean(-1)


def accumulated_cost(
    trajectory: torch.Tensor,
    controls: torch.Tensor,
    params: PendulumParams,
    cfg: ValueIterationConfig | None = None,
) -> torch.Tensor:
    """True (undiscounted) accumulated cost of realised trajectories (section 6.1, Fig. 13).

    ``Σ_{t<T} c(x_t, u_t)`` with the per-step cost of :func:`pendulum_cost` named by
    ``cfg.cost`` (default ``"quadratic"``).

    Args:
        trajectory: States of shape ``(..., T+1, 2)``.
        controls: Torques of shape ``(..., T, 1)``.
        params: Pendulum parameters.
        cfg: Supplies the cost name (defaults if ``None``).

    Returns:
        Costs of shape ``(...)``.

    Raises:
        ValueError: On mismatched shapes.
    """
    cfg = ValueIterationConfig() if cfg is None else cfg
    trajectory = _check_state(trajectory, "trajectory")
    controls = float_data("controls", controls)[0]
    if trajectory.dim() < 2 or controls.shape != (
        *trajectory.shape[:-2],
        trajectory.shape[-2] - 1,
        1,
    ):
        raise ValueError(
            f"controls must have shape (..., T, 1) = "
            f"{(*trajectory.shape[:-2], trajectory.shape[-2] - 1, 1)} for trajectory "
            f"{tuple(trajectory.shape)}, got {tuple(controls.shape)}"
        )
    return pendulum_cost(trajectory[..., :-1, :], controls, params, cost=cfg.cost).sum(-1)
