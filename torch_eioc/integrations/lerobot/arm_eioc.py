"""Arm-space maps of the ``eioc`` LeRobot policy (``--policy.feature_map=arm_task``).

On an arm dataset ``observation.state`` holds the joints ``q`` ``(n,)``,
``observation.environment_state`` the tool tip and task extras (e.g. a reach goal) and
``action`` the joint targets. The policy's ensemble lives in task space:

* :class:`ArmObservationFeatures` (the feature map): ``x = [y, φ]`` with the tool-tip
  coordinates ``y = (Rᵀ (fk(q) − o))_dims − s`` in the task frame (origin ``o``, axes the columns
  of ``R``), shifted by ``s = (Rᵀ (g − o))_dims`` for a per-episode goal ``g`` read from the
  environment state (``goal_indices``; ``s = 0`` without one), and the phase ``φ``: from the
  step clock (appended to the observation by the policy) or from task progress
  (:class:`~torch_eioc.features.PhaseEstimator` on the mean demonstration of every mode).
* :class:`ArmJointTargets` (the action map): the task-space control ``u`` of eq. (6) → the
  joint target through :class:`~torch_eioc.features.TaskToJointAction` (``y' = y + dt·u`` in the
  unshifted frame, damped-least-squares IK from the observed joints).

Both are differentiable (FK and the DLS step are torch operations) and batched.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import nn

from torch_eioc.features import ArmTaskFeatures, PhaseEstimator, TaskToJointAction

if TYPE_CHECKING:
    from torch_eioc.integrations.lerobot.configuration_eioc import LeRobotEIOCConfig

__all__ = ["ArmJointTargets", "ArmObservationFeatures", "build_arm_task"]


class ArmObservationFeatures(nn.Module):
    """Observations ``[q, env_state, (clock φ)]`` → task features ``[y − s, φ]``.

    Args:
        task: The joints → task-frame map (without its own phase).
        env_dim: Size ``E`` of the environment state that follows the joints.
        goal_indices: Entries of the environment state holding a goal ``(3,)`` in the base
            frame, or ``None``.
        phase: ``"clock"`` (the last observation entry is the phase), ``"progress"`` (the
            estimator's phase) or ``None`` (no phase feature).
        estimator: The :class:`PhaseEstimator` of ``"progress"``.

    Raises:
        ValueError: On inconsistent options.
    """

    def __init__(
        self,
        task: ArmTaskFeatures,
        *,
        env_dim: int,
        goal_indices: list[int] | None,
        phase: str | None,
        estimator: PhaseEstimator | None = None,
    ) -> None:
        super().__init__()
        if task.phase is not None:
            raise ValueError("task must not carry its own phase estimator")
        if phase not in (None, "clock", "progress"):
            raise ValueError(f"phase must be 'clock', 'progress' or None, got {phase!r}")
        if (phase == "progress") != (estimator is not None):
            raise ValueError("an estimator is needed with, and only with, phase='progress'")
        if goal_indices is not None and (
            len(goal_indices) != 3 or any(not 0 <= i < env_dim for i in goal_indices)
        ):
            raise ValueError(
                f"goal_indices must be 3 indices into the environment state of size {env_dim}, "
                f"got {goal_indices}"
            )
        self.task = task
        self.env_dim = int(env_dim)
        self.goal_indices = None if goal_indices is None else [int(i) for i in goal_indices]
        self.phase_source = phase
        self.estimator = estimator

    @property
    def n_joints(self) -> int:
        """Number of joints ``n``."""
        return int(self.task.arm.n_joints)

    @property
    def obs_dim(self) -> int:
        """Size of the observations this map reads: ``n + E`` (``+ 1`` with a clock phase)."""
        return self.n_joints + self.env_dim + int(self.phase_source == "clock")

    @property
    def task_dim(self) -> int:
        """Number ``k`` of kept task coordinates."""
        return len(self.task.dims)

    @property
    def dim(self) -> int:
        """Feature dimension ``k`` (``+ 1`` with a phase)."""
        return self.task_dim + int(self.phase_source is not None)

    def reset(self) -> None:
        """Start a new episode (resets the progress estimator)."""
        if self.estimator is not None:
            self.estimator.reset()

    def shift(self, obs: torch.Tensor) -> torch.Tensor:
        """The goal shift ``s`` ``(..., k)`` of observations ``(..., ≥ n + E)``."""
        n = self.n_joints
        if self.goal_indices is None:
            return obs.new_zeros(*obs.shape[:-1], self.task_dim)
        goal = obs[..., [n + i for i in self.goal_indices]]  # (..., 3)
        return self.task.to_task(goal)[..., list(self.task.dims)]

    def features(
        self,
        obs: torch.Tensor,
        phase: torch.Tensor | None = None,
        *,
        stateful: bool = True,
    ) -> torch.Tensor:
        """Task features of ``[q, env_state]`` observations.

        Args:
            obs: ``(..., n + E)`` or ``(..., n + E + 1)`` ending with the phase.
            phase: Known phases ``(...,)``; else the entry ``obs[..., n + E]`` if present
                (the clock, or a known phase of training frames), else the progress estimator.
            stateful: Let the progress estimator keep the episode's progress.

        Returns:
            Features ``(..., dim)``.

        Raises:
            ValueError: If ``obs`` is too short.
        """
        n, e = self.n_joints, self.env_dim
        if obs.dim() == 0 or obs.shape[-1] < n + e:
            raise ValueError(
                f"obs must have shape (..., >= {n + e}) (joints, environment state), got "
                f"{tuple(obs.shape)}"
            )
        y: torch.Tensor = self.task(obs[..., :n]) - self.shift(obs)  # (..., k)
        if self.phase_source is None:
            return y
        if phase is None:
            if obs.shape[-1] > n + e:  # the clock's or a known (training) phase
                phase = obs[..., n + e]
            elif self.phase_source == "clock":
                raise ValueError(
                    f"obs must end with the clock phase: shape (..., {n + e + 1}), got "
                    f"{tuple(obs.shape)}"
                )
            else:
                assert self.estimator is not None
                phase = self.estimator(y, stateful=stateful)
        return torch.cat([y, phase.to(y).unsqueeze(-1)], dim=-1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """:meth:`features` with the clock entry or the (stateful) estimator's phase."""
        return self.features(obs)


class ArmJointTargets(nn.Module):
    """Task-space control ``u`` ``(..., k)`` → joint targets ``(..., n)`` (velocity form + IK).

    Args:
        features: The feature map whose shift is undone before the IK target is formed.
        to_joints: The :class:`TaskToJointAction` over ``features.task`` (no dynamics).
    """

    def __init__(self, features: ArmObservationFeatures, to_joints: TaskToJointAction) -> None:
        super().__init__()
        if to_joints.features is not features.task or to_joints.dynamics is not None:
            raise ValueError("to_joints must act on features.task in the velocity form")
        self.to_joints = to_joints
        self._features = [features]  # not a submodule (no duplicate parameters)

    def forward(self, obs: torch.Tensor, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Joint targets for the control ``u`` at features ``x`` of ``obs``.

        Args:
            obs: Observations ``(..., ≥ n + E)``.
            x: Their features ``(..., dim)``.
            u: Task-space controls ``(..., k)``.

        Returns:
            Joint targets ``(..., n)`` within the joint limits.
        """
        feat = self._features[0]
        k = feat.task_dim
        y = x[..., :k] + feat.shift(obs).to(x)  # unshifted task coordinates
        targets: torch.Tensor = self.to_joints(obs, y, u)
        return targets


def build_arm_task(
    config: LeRobotEIOCConfig,
    *,
    env_dim: int,
    dtype: torch.dtype,
    device: torch.device | None,
    phase_paths: torch.Tensor | None = None,
    phase_feature: bool | None = None,
) -> tuple[ArmObservationFeatures, ArmJointTargets]:
    """The feature and action maps of ``config`` (``feature_map="arm_task"``).

    Args:
        config: The policy configuration (``arm``, ``tool_offset``, ``task_origin``,
            ``task_rotation``, ``task_dims``, ``goal_indices``, ``phase``, ``dt`` and the IK
            fields).
        env_dim: Size of ``observation.environment_state`` (``0`` if absent).
        dtype: Dtype of the maps.
        device: Device of the maps.
        phase_paths: Reference paths ``(M, T+1, k)`` of ``phase="progress"`` in the shifted
            task coordinates.
        phase_feature: Overrides ``config.phase_feature`` (``False``: FK and shift only).

    Returns:
        ``(feature_map, action_map)``.

    Raises:
        ValueError: If ``config.dt`` is unknown or the progress paths are missing.
    """
    from torch_eioc.sim.arm import KinematicArm

    if config.dt is None:
        raise ValueError("config.dt is unknown: fit the policy on a dataset or set --policy.dt")
    arm = KinematicArm.from_asset(
        config.arm,
        dtype=dtype,
        device=device,
        dt=config.dt,
        tool_offset=tuple(float(v) for v in config.tool_offset),
    )
    task = ArmTaskFeatures(
        arm, origin=config.task_origin, rotation=config.task_rotation, dims=config.task_dims
    )
    with_phase = config.phase_feature if phase_feature is None else phase_feature
    phase = config.phase if with_phase else None
    estimator = None
    if phase == "progress":
        if phase_paths is None or phase_paths.numel() == 0:
            raise ValueError("phase='progress' needs the reference paths of the fit")
        estimator = PhaseEstimator(phase_paths.to(dtype=dtype, device=device))
    features = ArmObservationFeatures(
        task, env_dim=env_dim, goal_indices=config.goal_indices, phase=phase, estimator=estimator
    )
    to_joints = TaskToJointAction(
        task,
        dt=config.dt,
        hold=None,
        ik_iters=config.ik_iters,
        damping=config.ik_damping,
        posture_gain=config.ik_posture_gain,
        max_step=config.ik_max_step,
    )
    return features, ArmJointTargets(features, to_joints)
