"""Read and write :class:`~torch_eioc.data.Demonstrations` as LeRobot datasets (format v3.0).

Both functions go through LeRobot's own ``LeRobotDataset`` API (``create`` / ``add_frame`` /
``save_episode`` / ``finalize`` to write; ``meta.episodes`` and the underlying Hugging Face
dataset to read), so a dataset written here is an ordinary LeRobot dataset that
``lerobot-train`` and the dataset visualiser accept, and any LeRobot dataset with a numeric
state vector can be read back as demonstrations. LeRobot is imported inside the functions, so
``import torch_eioc`` never imports it. Both functions work on a local ``root`` only and never
contact the Hugging Face Hub.

Frames, states and actions. A LeRobot episode of ``L`` frames stores one state and one action
per frame; a demonstration has ``T + 1`` states and ``T`` controls. :func:`save_demonstrations`
writes ``T + 1`` frames whose action at frame ``t < T`` is ``u_t`` and whose action at the last
frame is a padding action (``last_action="zeros"`` or ``"repeat"`` of ``u_{T-1}``);
:func:`load_demonstrations` drops the action of the last frame, so a round trip returns exactly
the original ``T`` controls.

Per-episode extras (e.g. the task layout of an episode) are stored as additional features
repeated on every frame, under the same key as in :attr:`Demonstrations.extras`, and read back
from the first frame of every episode. An extra of per-episode shape ``()`` is stored with the
LeRobot shape ``(1,)`` (a scalar column) and read back with shape ``(N,)``.

Per-frame features besides the state (e.g. ``observation.environment_state`` of an arm dataset,
whose ``observation.state`` holds the joints) are written from ``frame_features`` ``(N, T+1,
...)`` and read back with ``frame_keys`` into :attr:`Demonstrations.extras` as ``(N, T+1, ...)``
(resampled at the same phases as the states when episodes are aligned).
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import torch

from torch_eioc._validation import check_bool, check_choice, check_float, check_int, check_tensor
from torch_eioc.data.demonstrations import Demonstrations, align_to_phase

if TYPE_CHECKING:
    from lerobot.datasets import LeRobotDataset

__all__ = ["load_demonstrations", "save_demonstrations"]

#: Columns LeRobot fills in itself; user features may not use these names.
_RESERVED = ("timestamp", "frame_index", "episode_index", "index", "task_index", "task")
_FLOAT_DTYPES = ("float16", "float32", "float64")
_INT_DTYPES = ("int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64")
_LAST_ACTIONS = ("zeros", "repeat")


@contextmanager
def _quiet_datasets() -> Iterator[None]:
    """Silence the ``datasets`` progress bars while LeRobot writes episodes (restored after)."""
    from datasets.utils import logging as ds_logging

    enabled = ds_logging.is_progress_bar_enabled()
    ds_logging.disable_progress_bar()
    try:
        yield
    finally:
        if enabled:
            ds_logging.enable_progress_bar()


def _resolve_root(repo_id: str, root: str | os.PathLike[str] | None) -> Path:
    """The local dataset folder; raises if it does not hold a (non-empty) LeRobot dataset."""
    if root is None:
        from lerobot.utils.constants import HF_LEROBOT_HOME

        path = Path(HF_LEROBOT_HOME) / repo_id
    else:
        path = Path(root)
    info = path / "meta" / "info.json"
    if not info.is_file():
        raise FileNotFoundError(
            f"root={str(path)!r} does not hold a local LeRobot dataset for repo_id={repo_id!r} "
            "(no meta/info.json); load_demonstrations reads local datasets only and never "
            "downloads from the Hugging Face Hub"
        )
    if int(json.loads(info.read_text()).get("total_episodes", 0)) == 0:
        raise ValueError(f"the dataset {repo_id!r} at {str(path)!r} holds no episodes")
    if not (path / "data").is_dir():
        raise FileNotFoundError(
            f"root={str(path)!r} has LeRobot metadata but no data/ folder; load_demonstrations "
            "never downloads the data from the Hugging Face Hub"
        )
    return path


def _open_dataset(
    dataset_or_repo_id: str | LeRobotDataset, root: str | os.PathLike[str] | None
) -> Any:
    """A readable ``LeRobotDataset`` for a repo id + local root, or the dataset itself."""
    if isinstance(dataset_or_repo_id, str):
        path = _resolve_root(dataset_or_repo_id, root)
        from lerobot.datasets import LeRobotDataset

        return LeRobotDataset(
            dataset_or_repo_id, root=path, download_videos=False, video_backend="pyav"
        )
    if root is not None:
        raise ValueError("root must be None when a LeRobotDataset is passed (it has its own root)")
    if not (hasattr(dataset_or_repo_id, "meta") and hasattr(dataset_or_repo_id, "hf_dataset")):
        raise TypeError(
            "dataset_or_repo_id must be a repo id (str) or a lerobot LeRobotDataset, "
            f"got {type(dataset_or_repo_id).__name__}"
        )
    return dataset_or_repo_id


def _feature_names(feature: Mapping[str, Any], dim: int) -> tuple[str, ...] | None:
    """The ``dim`` names of a vector feature (LeRobot stores a list, a dict of lists or None)."""
    names = feature.get("names")
    if isinstance(names, Mapping) and len(names) == 1:
        names = next(iter(names.values()))
    if isinstance(names, Sequence) and not isinstance(names, str) and len(names) == dim:
        return tuple(str(n) for n in names)
    return None


def _check_feature(
    arg: str, key: str, features: Mapping[str, Mapping[str, Any]], *, vector: bool
) -> tuple[int, ...]:
    """Validate that ``key`` is a numeric feature (a ``(D,)`` vector if ``vector``); its shape."""
    if key not in features:
        raise ValueError(
            f"{arg}={key!r} is not a feature of the dataset; its features are {sorted(features)}"
        )
    feature = features[key]
    dtype, shape = str(feature.get("dtype")), tuple(int(s) for s in feature.get("shape", ()))
    allowed = _FLOAT_DTYPES + _INT_DTYPES + (() if vector else ("bool",))
    if dtype not in allowed:
        raise ValueError(
            f"{arg}={key!r} must name a numeric feature (one of {list(allowed)}), "
            f"got dtype {dtype!r}"
        )
    if vector and len(shape) != 1:
        raise ValueError(
            f"{arg}={key!r} must name a vector feature of shape (D,), got shape {shape}"
        )
    return shape


def _column(table: Any, key: str, shape: tuple[int, ...]) -> npt.NDArray[Any]:
    """A column of an Arrow table as a numpy array of shape ``(rows, *shape)`` (dtype kept)."""
    import pyarrow as pa  # type: ignore[import-untyped]

    array = table.column(key).combine_chunks()
    if array.null_count:
        raise ValueError(f"feature {key!r} has {array.null_count} missing (null) values")
    if isinstance(array, pa.ExtensionArray):
        array = array.storage
    while pa.types.is_list(array.type) or pa.types.is_fixed_size_list(array.type):
        array = array.flatten()
    values = np.asarray(array)
    rows = table.num_rows
    if values.size != rows * math.prod(shape):
        raise ValueError(
            f"feature {key!r} must hold {rows} frames of shape {shape}, "
            f"got {values.size} values in all"
        )
    return values.reshape(rows, *shape)


def _check_finite_episode(key: str, episode: int, values: npt.NDArray[Any]) -> None:
    """Raise naming the episode and frame of the first non-finite entry."""
    if values.dtype.kind != "f":
        return
    bad = ~np.isfinite(values.reshape(values.shape[0], -1)).all(axis=1)  # (L,)
    if bool(bad.any()):
        frame = int(bad.argmax())
        raise ValueError(
            f"{key!r} of episode {episode} is not finite (NaN or inf) at frame {frame}"
        )


def _check_dtype(dtype: object) -> None:
    if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise TypeError(f"dtype must be a floating torch.dtype or None, got {dtype!r}")


def _to_torch(values: npt.NDArray[Any], dtype: torch.dtype | None) -> torch.Tensor:
    tensor = torch.from_numpy(np.ascontiguousarray(values))
    if dtype is not None:
        return tensor.to(dtype)
    if not tensor.is_floating_point():
        return tensor.to(torch.get_default_dtype())
    return tensor


def load_demonstrations(
    dataset_or_repo_id: str | LeRobotDataset,
    *,
    root: str | os.PathLike[str] | None = None,
    state_key: str = "observation.state",
    action_key: str | None = "action",
    extra_keys: Sequence[str] = (),
    frame_keys: Sequence[str] = (),
    episodes: Sequence[int] | None = None,
    horizon: int | None = None,
    phase_align: bool = True,
    dtype: torch.dtype | None = None,
) -> Demonstrations:
    """Read a local LeRobot dataset as phase-aligned demonstrations (section 3.1).

    Episodes come from the dataset's episode table (``meta.episodes``: ``dataset_from_index``
    to ``dataset_to_index``); the needed columns are read at once from the underlying Hugging
    Face dataset in Arrow form (no per-frame ``__getitem__``, no video decoding), keeping their
    stored dtype. An episode of ``L`` frames gives ``L`` states and its first ``L - 1`` actions
    (see the module docs). Equal-length episodes are stacked unchanged; ragged ones (or any
    ``horizon`` other than ``L - 1``) are resampled at ``horizon + 1`` common phases by
    :meth:`Demonstrations.from_episodes` (its default horizon is the longest episode's).

    Args:
        dataset_or_repo_id: A ``LeRobotDataset`` or the repo id of a dataset stored under
            ``root``.
        root: Local folder of the dataset (a repo id only); ``None`` means LeRobot's default
            local folder ``$HF_LEROBOT_HOME/<repo_id>``. Nothing is ever downloaded.
        state_key: Feature holding the state vector ``(D,)``.
        action_key: Feature holding the action vector ``(Du,)``, or ``None`` for no actions.
        extra_keys: Numeric features of any shape read from the first frame of every episode
            into :attr:`Demonstrations.extras` (``(N, *shape)``; shape ``(1,)`` gives ``(N,)``).
        frame_keys: Floating-point vector features ``(d,)`` read at every frame into
            :attr:`Demonstrations.extras` as ``(N, T+1, d)`` (e.g.
            ``observation.environment_state``); resampled like the states when aligned, in
            ``dtype`` if given.
        episodes: Episode indices to read, in that order; default: the dataset's selection
            (all episodes, ascending).
        horizon: Number of transitions ``T`` after alignment; default: longest episode.
        phase_align: Allow resampling; if ``False``, ragged episodes raise instead.
        dtype: Floating dtype of states and actions; default: the stored dtype (integer
            features become ``torch.get_default_dtype()``). Extras keep their stored dtype.

    Returns:
        Demonstrations with ``states (N, T+1, D)``, ``actions (N, T, Du)`` or ``None``, the
        feature names of the dataset's metadata, ``fps`` and the original episode ``lengths``.

    Raises:
        FileNotFoundError: If ``root`` does not hold a LeRobot dataset (no ``meta/info.json``,
            or episodes but no ``data/``).
        TypeError: If ``dataset_or_repo_id`` is neither a string nor a ``LeRobotDataset``, or
            ``extra_keys`` is a single string.
        ValueError: On a missing key (the message lists the dataset's features), a
            non-numeric or wrongly shaped feature, an empty dataset or selection, an unknown or
            repeated episode index, an episode shorter than 2 frames, a non-finite state or
            action (the message names the episode and frame), ragged episodes with
            ``phase_align=False``, or ``horizon < 1``.
    """
    if horizon is not None:
        check_int("horizon", horizon, 1)
    check_bool("phase_align", phase_align)
    _check_dtype(dtype)
    for name, key in (("state_key", state_key), ("action_key", action_key)):
        if key is not None and not isinstance(key, str):
            raise TypeError(f"{name} must be a str, got {type(key).__name__}")
    if episodes is not None:
        if isinstance(episodes, str | torch.Tensor) or not isinstance(episodes, Sequence):
            raise TypeError(f"episodes must be a sequence of ints, got {type(episodes).__name__}")
        for i, episode in enumerate(episodes):
            check_int(f"episodes[{i}]", episode, 0)
    if isinstance(extra_keys, str):
        raise TypeError(f"extra_keys must be a sequence of keys, got the string {extra_keys!r}")
    if isinstance(frame_keys, str):
        raise TypeError(f"frame_keys must be a sequence of keys, got the string {frame_keys!r}")
    overlap = sorted(set(extra_keys) & set(frame_keys))
    if overlap:
        raise ValueError(f"extra_keys and frame_keys must not share keys, got {overlap}")
    dataset = _open_dataset(dataset_or_repo_id, root)
    meta = dataset.meta
    features: Mapping[str, Mapping[str, Any]] = meta.features
    state_shape = _check_feature("state_key", state_key, features, vector=True)
    action_shape = (
        None
        if action_key is None
        else _check_feature("action_key", action_key, features, vector=True)
    )
    extra_shapes = {
        key: _check_feature("extra_keys", key, features, vector=False) for key in extra_keys
    }
    frame_shapes = {
        key: _check_feature("frame_keys", key, features, vector=True) for key in frame_keys
    }
    for key in frame_keys:
        if str(features[key].get("dtype")) not in _FLOAT_DTYPES:
            raise ValueError(
                f"frame_keys={key!r} must name a floating-point feature, "
                f"got dtype {features[key].get('dtype')!r}"
            )

    total = int(meta.total_episodes)
    if total == 0 or meta.episodes is None:
        raise ValueError(f"the dataset {meta.repo_id!r} at {str(meta.root)!r} holds no episodes")
    table_eps = meta.episodes.select_columns(
        ["episode_index", "dataset_from_index", "dataset_to_index"]
    ).with_format("numpy")[:]
    order = np.argsort(table_eps["episode_index"])
    starts = table_eps["dataset_from_index"][order]  # (E,)
    stops = table_eps["dataset_to_index"][order]
    if episodes is None:
        selected = list(range(total)) if dataset.episodes is None else list(dataset.episodes)
    else:
        selected = [int(e) for e in episodes]
    if len(selected) == 0:
        raise ValueError("episodes must select at least one episode, got none")
    if len(set(selected)) != len(selected):
        raise ValueError(f"episodes must not repeat an index, got {selected}")
    bad = [e for e in selected if not 0 <= e < total]
    if bad:
        raise ValueError(f"episodes must lie in [0, {total}) for this dataset, got {bad}")

    columns = [
        state_key,
        *([] if action_key is None else [action_key]),
        *extra_keys,
        *frame_keys,
        "index",
    ]
    table = dataset.hf_dataset.with_format("arrow", columns=list(dict.fromkeys(columns)))[:]
    index = _column(table, "index", ())  # (F,) absolute frame index of every row
    row_order = np.argsort(index, kind="stable")
    sorted_index = index[row_order]
    state_all = _column(table, state_key, state_shape)
    action_all = None if action_key is None else _column(table, action_key, action_shape or ())
    extra_all = {key: _column(table, key, shape) for key, shape in extra_shapes.items()}
    frame_all = {key: _column(table, key, shape) for key, shape in frame_shapes.items()}
    frames: dict[str, list[torch.Tensor]] = {key: [] for key in frame_keys}

    states: list[torch.Tensor] = []
    actions: list[torch.Tensor] = []
    first_rows: list[int] = []
    for ep in selected:
        length = int(stops[ep] - starts[ep])
        if length < 2:
            raise ValueError(
                f"episode {ep} has {length} frame(s); every episode needs at least 2 frames "
                "(one transition)"
            )
        wanted = np.arange(starts[ep], stops[ep])  # (L,)
        pos = np.searchsorted(sorted_index, wanted).clip(max=len(sorted_index) - 1)
        rows = row_order[pos]
        if not np.array_equal(index[rows], wanted):
            raise ValueError(
                f"episode {ep} is not (fully) loaded in this LeRobotDataset; open it without an "
                "episode selection or pass episodes within its selection"
            )
        _check_finite_episode(state_key, ep, state_all[rows])
        states.append(_to_torch(state_all[rows], dtype))
        if action_all is not None:
            _check_finite_episode(str(action_key), ep, action_all[rows])
            actions.append(_to_torch(action_all[rows], dtype))
        for key, values in extra_all.items():
            _check_finite_episode(key, ep, values[rows[:1]])
        for key, values in frame_all.items():
            _check_finite_episode(key, ep, values[rows])
            frames[key].append(_to_torch(values[rows], dtype))
        first_rows.append(int(rows[0]))

    take = np.asarray(first_rows)
    extras = {  # (N, *shape); a LeRobot scalar feature of shape (1,) gives (N,)
        key: torch.from_numpy(
            np.ascontiguousarray(
                values[take].reshape(-1) if values.shape[1:] == (1,) else values[take]
            )
        )
        for key, values in extra_all.items()
    }
    state_names = _feature_names(features[state_key], state_shape[0])
    action_names = (
        None
        if action_key is None or action_shape is None
        else _feature_names(features[action_key], action_shape[0])
    )
    fps = float(meta.fps)
    lengths = torch.tensor([s.shape[0] for s in states])
    if bool((lengths == lengths[0]).all()) and horizon in (None, int(lengths[0]) - 1):
        stacked = torch.stack(states)  # (N, L, D), exactly as stored
        extras.update({key: torch.stack(values) for key, values in frames.items()})
        return Demonstrations(
            states=stacked,
            actions=None if action_all is None else torch.stack(actions)[:, :-1],
            state_names=state_names,
            action_names=action_names,
            fps=fps,
            extras=extras,
            lengths=lengths.to(stacked.device),
        )
    if not phase_align:
        raise ValueError(
            f"episodes have different lengths ({sorted(set(lengths.tolist()))} frames) or "
            f"horizon={horizon} differs from them; pass phase_align=True to resample them at "
            "common phases"
        )
    aligned = Demonstrations.from_episodes(
        states,
        None if action_all is None else actions,
        horizon=horizon,
        state_names=state_names,
        action_names=action_names,
        fps=fps,
        extras=extras,
    )
    if frames:
        points = aligned.horizon + 1
        resampled = {key: align_to_phase(values, points)[0] for key, values in frames.items()}
        aligned = replace(aligned, extras={**aligned.extras, **resampled})
    return aligned


def _numpy_dtype_name(tensor: torch.Tensor, name: str) -> str:
    dtype = str(tensor.dtype).removeprefix("torch.")
    if dtype not in _FLOAT_DTYPES + _INT_DTYPES + ("bool",):
        raise ValueError(f"{name} must be a real numeric or bool tensor, got dtype {tensor.dtype}")
    return dtype


def save_demonstrations(
    demos: Demonstrations,
    repo_id: str,
    *,
    root: str | os.PathLike[str],
    fps: int | float | None = None,
    robot_type: str | None = "sim",
    task: str | Sequence[str] = "demonstration",
    state_key: str = "observation.state",
    action_key: str = "action",
    extras_as_features: bool = True,
    last_action: str = "zeros",
    dtype: torch.dtype | None = None,
    frame_features: Mapping[str, torch.Tensor] | None = None,
    frame_names: Mapping[str, Sequence[str]] | None = None,
    overwrite: bool = False,
) -> LeRobotDataset:
    """Write demonstrations as a local, state-only LeRobot v3.0 dataset (no videos).

    Every demonstration becomes one episode of ``T + 1`` frames written with
    ``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` / ``finalize``; LeRobot computes
    the per-episode and dataset statistics itself. The last frame's action is padding (see
    ``last_action`` and the module docs); :func:`load_demonstrations` drops it. Aligned
    demonstrations are written as aligned (``T + 1`` frames each); their original lengths are
    not stored.

    LeRobot's ACT and Diffusion policies refuse a dataset whose only observation is
    ``observation.state``; pass ``frame_features={"observation.environment_state": ...}``
    (for the point mass, :func:`torch_eioc.sim.point_mass.point_mass_environment_state` of
    ``demos.states``, what its environment emits) to store both keys.

    Args:
        demos: ``N`` demonstrations with states ``(N, T+1, D)`` and optional actions
            ``(N, T, Du)``.
        repo_id: Dataset identifier stored in the metadata (e.g. ``"local/point_mass"``).
        root: Local folder of the dataset; must not exist yet unless ``overwrite``.
        fps: Frames per second (LeRobot stores an integer); default ``demos.fps``.
        robot_type: Robot type stored in the metadata.
        task: Task description of every episode, or one per episode (``N`` strings).
        state_key: Feature name of the states.
        action_key: Feature name of the actions (written only if ``demos.actions`` exists).
        extras_as_features: Write every entry of ``demos.extras`` (``(N, ...)``) as a feature
            of the same name repeated on every frame of its episode.
        last_action: Action of the last frame: ``"zeros"`` or ``"repeat"`` (of ``u_{T-1}``).
        dtype: Dtype of the stored states and actions; default: that of ``demos``.
        frame_features: Further per-frame vector features ``(N, T+1, d)`` by feature name
            (e.g. ``{"observation.environment_state": ...}``), stored in their own dtype;
            read back with ``load_demonstrations(..., frame_keys=...)``.
        frame_names: Optional names of the ``d`` entries of a frame feature, by feature name.
        overwrite: Replace an existing dataset at ``root`` (a folder holding
            ``meta/info.json``, or an empty folder); other existing folders are never deleted.

    Returns:
        The written dataset, opened read-only from ``root``.

    Raises:
        TypeError: If ``demos`` is not a :class:`Demonstrations`.
        FileExistsError: If ``root`` already exists and ``overwrite`` is ``False``, or it is
            a non-empty folder that is not a LeRobot dataset (never deleted).
        ValueError: If no integer ``fps`` is known, ``task`` has the wrong length,
            ``last_action`` is unknown, a frame feature does not have shape ``(N, T+1, d)``
            (or its names are not ``d``), or a feature name is reserved by LeRobot, contains
            ``'/'`` or repeats another one.
    """
    if not isinstance(demos, Demonstrations):
        raise TypeError(f"demos must be Demonstrations, got {type(demos).__name__}")
    check_choice("last_action", last_action, _LAST_ACTIONS)
    check_bool("extras_as_features", extras_as_features)
    _check_dtype(dtype)
    if not isinstance(repo_id, str):
        raise TypeError(f"repo_id must be a str, got {type(repo_id).__name__}")
    if not isinstance(root, str | os.PathLike):
        raise TypeError(f"root must be a path (str or os.PathLike), got {type(root).__name__}")
    if fps is not None:
        check_float("fps", fps, low=0, low_open=True)
    path = Path(root)
    if path.exists() and not overwrite:
        raise FileExistsError(
            f"root={str(path)!r} already exists; pass overwrite=True to replace the dataset "
            "there, or choose a new folder"
        )
    if path.exists() and not (
        (path / "meta" / "info.json").is_file() or (path.is_dir() and not any(path.iterdir()))
    ):
        raise FileExistsError(
            f"root={str(path)!r} exists and is not a LeRobot dataset (no meta/info.json) nor an "
            "empty folder; overwrite=True only replaces datasets, so choose a new folder"
        )
    rate = demos.fps if fps is None else fps
    if rate is None:
        raise ValueError("fps must be given when demos.fps is None (LeRobot stores the fps)")
    if not (rate > 0 and abs(rate - round(rate)) <= 1e-9 * max(1.0, abs(rate))):
        raise ValueError(f"fps must be a positive integer (LeRobot stores an int), got {rate}")
    n, t1, dim = demos.states.shape
    tasks = [task] * n if isinstance(task, str) else [str(t) for t in task]
    if len(tasks) != n:
        raise ValueError(f"task must be a string or hold N = {n} strings, got {len(tasks)}")

    states = demos.states.detach().cpu()
    states = states if dtype is None else states.to(dtype)
    features: dict[str, dict[str, Any]] = {
        state_key: {
            "dtype": _numpy_dtype_name(states, "demos.states"),
            "shape": (dim,),
            "names": None if demos.state_names is None else list(demos.state_names),
        }
    }
    arrays: dict[str, npt.NDArray[Any]] = {state_key: states.numpy()}  # (N, T+1, D)
    if demos.actions is not None:
        act = demos.actions.detach().cpu()
        act = act if dtype is None else act.to(dtype)
        pad = torch.zeros_like(act[:, -1:]) if last_action == "zeros" else act[:, -1:]
        features[action_key] = {
            "dtype": _numpy_dtype_name(act, "demos.actions"),
            "shape": (int(act.shape[-1]),),
            "names": None if demos.action_names is None else list(demos.action_names),
        }
        arrays[action_key] = torch.cat([act, pad], dim=1).numpy()  # (N, T+1, Du)
    per_episode: dict[str, npt.NDArray[Any]] = {}
    if extras_as_features:
        for key, value in demos.extras.items():
            if key in features:
                raise ValueError(f"extras[{key!r}] has the same name as another feature")
            tensor = value.detach().cpu()
            shape = tuple(int(s) for s in tensor.shape[1:]) or (1,)
            features[key] = {
                "dtype": _numpy_dtype_name(tensor, f"extras[{key!r}]"),
                "shape": shape,
                "names": None,
            }
            per_episode[key] = tensor.reshape(n, *shape).numpy()  # (N, *shape)
    names_of = dict(frame_names or {})
    unknown_names = sorted(set(names_of) - set(frame_features or {}))
    if unknown_names:
        raise ValueError(f"frame_names has keys {unknown_names} that are not frame_features")
    for key, value in (frame_features or {}).items():
        if key in features:
            raise ValueError(f"frame_features[{key!r}] has the same name as another feature")
        check_tensor(f"frame_features[{key!r}]", value)
        if value.dim() != 3 or value.shape[:2] != (n, t1):
            raise ValueError(
                f"frame_features[{key!r}] must have shape (N, T+1, d) = ({n}, {t1}, d), "
                f"got {tuple(value.shape)}"
            )
        names = names_of.get(key)
        if names is not None and len(names) != value.shape[-1]:
            raise ValueError(
                f"frame_names[{key!r}] must hold d = {value.shape[-1]} names, got {len(names)}"
            )
        tensor = value.detach().cpu()
        features[key] = {
            "dtype": _numpy_dtype_name(tensor, f"frame_features[{key!r}]"),
            "shape": (int(tensor.shape[-1]),),
            "names": None if names is None else [str(x) for x in names],
        }
        arrays[key] = tensor.numpy()  # (N, T+1, d)
    for key in features:
        if key in _RESERVED or "/" in key:
            raise ValueError(
                f"feature name {key!r} is reserved by LeRobot or contains '/'; "
                f"reserved names are {list(_RESERVED)}"
            )

    from lerobot.datasets import LeRobotDataset

    if path.exists():  # overwrite=True, checked above to be a dataset or an empty folder
        shutil.rmtree(path)
    with _quiet_datasets():
        dataset = LeRobotDataset.create(
            repo_id,
            round(rate),
            features,
            root=path,
            robot_type=robot_type,
            use_videos=False,
            video_backend="pyav",
        )
        try:
            for i in range(n):
                for t in range(t1):
                    frame: dict[str, Any] = {key: arr[i, t] for key, arr in arrays.items()}
                    frame.update({key: arr[i] for key, arr in per_episode.items()})
                    frame["task"] = tasks[i]
                    dataset.add_frame(frame)
                dataset.save_episode()
        finally:
            dataset.finalize()
        return LeRobotDataset(repo_id, root=path, download_videos=False, video_backend="pyav")
