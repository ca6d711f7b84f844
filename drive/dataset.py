"""Demonstration datasets in LeRobot's v3 format; the only module that talks to LeRobot's API.

Image datasets are written through `LeRobotDataset.create` / `.resume` / `.finalize`, frame by frame;
image-free ones by `_append_arrays`, which writes the files LeRobot's writer would (the tests compare them
bit for bit) a commit at a time, with LeRobot's own functions for its metadata and statistics. LeRobot only
writes episode metadata at `finalize()`, so a writer killed mid-way leaves a dataset that does not load. drive commits
in batches instead: each batch is written into a staging copy of the dataset (immutable data files are
hard links, the small mutable metadata files are copied), finalized there, then swapped in by two
renames. A killed run therefore leaves the last committed dataset, which loads and can be resumed;
`recover()` (run by every open) finishes or discards an interrupted swap.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import io
import itertools
import json
import logging
import os
import shutil
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drive.envs import KINEMATICS_FEATURES
from drive.rollout import EGO_SIGNALS, Episode
from drive.runs import read_json

logger = logging.getLogger(__name__)

DRIVE_META = "meta/drive.json"
REPO_PREFIX = "drive/"
# Top-level metadata files that LeRobot rewrites in place; everything else it writes once.
_MUTABLE_META = {"info.json", "stats.json", "tasks.parquet", "drive.json"}
_COMPLETE_MARK = ".drive-complete"
# observation.state of image datasets: the ego's signals (the image is the observation proper).
_STATE_SIGNALS = [name for name in EGO_SIGNALS if name != "crashed"]


class DatasetError(ValueError):
    """A dataset that cannot be used as asked; the message says what to do."""


@contextlib.contextmanager
def _no_progress_bars():
    """Keep the datasets library's per-episode "Map" bars off: LeRobot's own suppressor turns them back on
    when it exits, in the middle of its calls, so its re-enable is held off while drive calls LeRobot."""
    import datasets.utils.logging as datasets_logging

    enable = datasets_logging.enable_progress_bar
    was_enabled = datasets_logging.is_progress_bar_enabled()
    datasets_logging.enable_progress_bar = lambda: None
    datasets_logging.disable_progress_bar()
    try:
        yield
    finally:
        datasets_logging.enable_progress_bar = enable
        if was_enabled:
            enable()


def _lerobot():
    """Import LeRobot's dataset class quietly (torchcodec prints a long warning without FFmpeg)."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    logging.getLogger("lerobot").setLevel(logging.WARNING)
    return LeRobotDataset


@dataclass(frozen=True)
class DatasetSpec:
    """What every frame of a dataset holds, and what made it."""

    fps: int
    observation_shape: tuple[int, ...]
    image_shape: tuple[int, ...] | None  # (H, W) of one grayscale frame, for image observations
    action_kind: str  # "discrete" or "continuous"
    action_dim: int  # 1 for meta-actions, 2 for [accel, steer]
    n_actions: int | None  # meta-actions count, discrete only
    metadata: dict[str, Any]  # scenario config, expert, drive version, ...

    def description(self) -> dict[str, Any]:
        """What made the dataset and what its frames hold: drive's metadata less what each commit adds (the
        seeds recorded, the files' sizes)."""
        return dict(
            {k: v for k, v in self.metadata.items() if k not in ("seeds", "files")},
            observation_shape=list(self.observation_shape),
            image_shape=list(self.image_shape) if self.image_shape else None,
            action_kind=self.action_kind,
            action_dim=self.action_dim,
            n_actions=self.n_actions,
            fps=self.fps,
        )

    @property
    def split_rows(self) -> bool:
        """Kinematics rows go in LeRobot's layout: the ego's row in observation.state, the other vehicles' in
        observation.environment_state (what LeRobot's policies, ACT and diffusion, take as the scene)."""
        return self.image_shape is None and len(self.observation_shape) == 2 and self.observation_shape[0] > 1

    def _row_names(self, rows: range) -> list[str]:
        """`ego.x`, `vehicle_3.vy`, ...: a name for every value of the kinematics rows `rows`."""
        columns = self.observation_shape[-1]
        names = (
            KINEMATICS_FEATURES if columns == len(KINEMATICS_FEATURES) else [f"f{j}" for j in range(columns)]
        )
        return [f"{'ego' if i == 0 else f'vehicle_{i}'}.{f}" for i in rows for f in names]

    def lerobot_features(self) -> dict[str, dict]:
        state: dict[str, Any]
        if self.image_shape is not None:  # the ego's signals beside the image
            names = [f"ego.{name}" for name in _STATE_SIGNALS]
            state = {"dtype": "float32", "shape": (len(names),), "names": names}
        elif self.split_rows:
            state = {
                "dtype": "float32",
                "shape": (self.observation_shape[1],),
                "names": self._row_names(range(1)),
            }
        else:
            state = {"dtype": "float32", "shape": (int(np.prod(self.observation_shape)),), "names": None}
        features: dict[str, dict] = {
            "observation.state": state,
            "action": {
                "dtype": "int64" if self.action_kind == "discrete" else "float32",
                "shape": (self.action_dim,),
                "names": ["meta_action"] if self.action_kind == "discrete" else ["acceleration", "steering"],
            },
            "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
            "next.done": {"dtype": "bool", "shape": (1,), "names": None},
            "next.crashed": {"dtype": "bool", "shape": (1,), "names": None},
            # A seed means something only with its scenario: drive's description of the dataset rides in this
            # feature's `info` (LeRobot's own place for a feature's details), which LeRobot's editing tools keep
            # when they drop meta/drive.json.
            "episode.seed": {
                "dtype": "int64",
                "shape": (1,),
                "names": None,
                "info": {"drive": json.loads(json.dumps(self.description()))},
            },
            # DAgger's provenance of each label; a plain demonstration is round 0, driven by the expert.
            "dagger.round": {"dtype": "int64", "shape": (1,), "names": None},
            "dagger.learner_acted": {"dtype": "bool", "shape": (1,), "names": None},
            "dagger.executed_action": {
                "dtype": "int64" if self.action_kind == "discrete" else "float32",
                "shape": (self.action_dim,),
                "names": None,
            },
        }
        if self.split_rows:
            rows, columns = self.observation_shape
            features["observation.environment_state"] = {
                "dtype": "float32",
                "shape": ((rows - 1) * columns,),
                "names": self._row_names(range(1, rows)),
            }
        for name in _STATE_SIGNALS:
            dtype = "bool" if name == "on_road" else "int64" if name == "lane" else "float32"
            features[f"ego.{name}"] = {"dtype": dtype, "shape": (1,), "names": [name]}
        if self.image_shape is not None:
            h, w = self.image_shape
            features["observation.image"] = {
                "dtype": "image",
                "shape": (h, w, 3),
                "names": ["height", "width", "channel"],
            }
        return features


def _columns(episode: Episode, spec: DatasetSpec) -> dict[str, np.ndarray]:
    """The episode's frames as one (N, *shape) array per feature, images aside."""
    n = len(episode)
    action_dtype = np.int64 if spec.action_kind == "discrete" else np.float32
    extras = episode.extras
    executed = extras.get("executed_action", episode.actions)
    columns: dict[str, np.ndarray] = {
        "action": np.asarray(episode.actions).astype(action_dtype).reshape(n, -1),
        "dagger.round": np.full((n, 1), extras.get("round", 0), dtype=np.int64),
        "dagger.learner_acted": np.asarray(extras.get("learner_acted", np.zeros(n)), dtype=bool).reshape(
            n, 1
        ),
        "dagger.executed_action": np.asarray(executed).astype(action_dtype).reshape(n, -1),
        "next.reward": np.asarray(episode.rewards, dtype=np.float32).reshape(n, 1),
        "next.done": (episode.terminated | episode.truncated).reshape(n, 1),
        "next.crashed": np.asarray(episode.ego["crashed"], dtype=bool).reshape(n, 1),
        "episode.seed": np.full((n, 1), episode.seed, dtype=np.int64),
    }
    for name in _STATE_SIGNALS:
        dtype = bool if name == "on_road" else np.int64 if name == "lane" else np.float32
        columns[f"ego.{name}"] = np.asarray(episode.ego[name]).astype(dtype).reshape(n, 1)
    if spec.split_rows:
        rows = np.asarray(episode.observations, dtype=np.float32).reshape(n, *spec.observation_shape)
        columns["observation.state"] = rows[:, 0]
        columns["observation.environment_state"] = rows[:, 1:].reshape(n, -1)
    elif spec.image_shape is None:
        columns["observation.state"] = np.asarray(episode.observations).reshape(n, -1).astype(np.float32)
    else:
        columns["observation.state"] = np.concatenate(
            [columns[f"ego.{name}"] for name in _STATE_SIGNALS], axis=1
        ).astype(np.float32)
    return columns


def _frames(episode: Episode, spec: DatasetSpec, task: str) -> Iterable[dict]:
    """The episode frame by frame, as LeRobot's `add_frame` takes it."""
    columns = _columns(episode, spec)
    for t in range(len(episode)):
        frame: dict[str, Any] = {key: values[t] for key, values in columns.items()}
        frame["task"] = task
        if spec.image_shape is not None:
            # The newest frame of highway-env's (stack, W, H) grayscale stack, stored as an RGB image.
            newest = episode.observations[t][-1].T  # (H, W)
            frame["observation.image"] = np.repeat(newest[:, :, None], 3, axis=2).astype(np.uint8)
        yield frame


def _staging(path: Path) -> Path:
    return path.parent / f".{path.name}.staging"


def _retired(path: Path) -> Path:
    return path.parent / f".{path.name}.old"


def recover(path: Path) -> None:
    """Finish or discard a commit that a killed run interrupted; a no-op on a clean dataset."""
    path, stage, old = Path(path), _staging(Path(path)), _retired(Path(path))
    if not path.exists() and (stage / _COMPLETE_MARK).exists():
        stage.rename(path)  # killed between the two renames of a finished commit
    elif not path.exists() and old.exists():
        old.rename(path)
    for leftover in (stage, old):
        if leftover.exists():
            shutil.rmtree(leftover)
    (path / _COMPLETE_MARK).unlink(missing_ok=True)


def _copy_for_update(src: Path, dst: Path) -> None:
    """Copy a dataset for appending: hard links for write-once files, real copies for mutable metadata."""
    for root, _, files in os.walk(src):
        rel = Path(root).relative_to(src)
        (dst / rel).mkdir(parents=True, exist_ok=True)
        for name in files:
            source, target = Path(root) / name, dst / rel / name
            if rel == Path("meta") and name in _MUTABLE_META:
                shutil.copy2(source, target)
            else:
                try:
                    os.link(source, target)
                except OSError:
                    shutil.copy2(source, target)


def read_metadata(path: Path) -> dict[str, Any]:
    """drive's metadata of a dataset (scenario, expert, seeds, spec), after checking that the dataset is whole
    (see `check_files`); DatasetError if it is not a dataset or is damaged. Reading writes nothing."""
    path = Path(path)
    if not path.exists() and (_staging(path).exists() or _retired(path).exists()):
        raise DatasetError(
            f"{path} is in the middle of a commit (its writer is running, or was killed): wait for "
            "it, or finish the commit with drive collect --resume"
        )
    if path.exists() and not path.is_dir():
        raise DatasetError(f"{path} is a file, not a dataset folder: check the path")
    meta_file = path / DRIVE_META
    if not (path / "meta" / "info.json").exists():
        raise DatasetError(f"{path} is not a LeRobot dataset (no meta/info.json): check the path")
    if meta_file.exists():
        meta = read_json(meta_file, DatasetError)
    else:
        meta = _described_by_lerobot(path)
    check_files(path, meta)
    return meta


def _described_by_lerobot(path: Path) -> dict[str, Any]:
    """drive's metadata of a dataset that LeRobot's tools rewrote (they keep features, not meta/drive.json):
    the description in the episode.seed feature, and each episode's seed from the frames."""
    import pyarrow.parquet as pq

    info = read_json(path / "meta" / "info.json", DatasetError)
    described = info.get("features", {}).get("episode.seed", {}).get("info", {}).get("drive")
    if described is None:
        raise DatasetError(
            f"{path} is a LeRobot dataset without drive's metadata ({DRIVE_META}): collect it with `drive collect`"
        )
    seeds: dict[int, int] = {}
    for name in sorted((path / "data").rglob("*.parquet")):
        table = pq.read_table(name, columns=["episode_index", "episode.seed"])
        for episode, seed in zip(table["episode_index"].to_pylist(), table["episode.seed"].to_pylist()):
            seeds.setdefault(int(episode), int(seed[0] if isinstance(seed, list) else seed))
    return dict(described, seeds=[seeds[e] for e in sorted(seeds)])


def _data_files(path: Path) -> list[Path]:
    """The files a commit writes once: frame data and the per-episode index."""
    return sorted((path / "data").rglob("*.parquet")) + sorted(
        (path / "meta" / "episodes").rglob("*.parquet")
    )


def _file_sizes(path: Path) -> dict[str, int]:
    return {f.relative_to(path).as_posix(): f.stat().st_size for f in _data_files(path)}


def _damaged(path: Path, name: str, why: str) -> DatasetError:
    """The error for a damaged file, naming the episodes that lie in undamaged files."""
    import pyarrow.parquet as pq

    intact = ""
    try:
        index = pq.read_table(
            [f for f in _data_files(path) if f.parts[-3] == "episodes"][0],
            columns=["episode_index", "data/chunk_index", "data/file_index"],
        ).to_pydict()
        episodes = [
            e
            for e, chunk, file in zip(
                index["episode_index"], index["data/chunk_index"], index["data/file_index"]
            )
            if f"data/chunk-{chunk:03d}/file-{file:03d}.parquet" != name
        ]
        intact = (
            f"; episodes {_ranges(episodes)} lie in undamaged files" if episodes else "; no episode is intact"
        )
    except Exception:  # noqa: BLE001  (the episode index itself may be what is damaged)
        pass
    return DatasetError(
        f"{path / name} is damaged ({why}){intact}. Every episode is reproducible from its seed: record the dataset "
        "again with the same command and --overwrite (or into another --out)"
    )


def _ranges(values: list[int]) -> str:
    """0, 1, 2, 5 -> "0-2, 5"."""
    parts, start = [], None
    for i, v in enumerate(values):
        if start is None:
            start = v
        if i + 1 == len(values) or values[i + 1] != v + 1:
            parts.append(f"{start}" if start == v else f"{start}-{v}")
            start = None
    return ", ".join(parts) if parts else "none"


def check_files(path: Path, meta: dict[str, Any]) -> None:
    """Raise DatasetError naming the file when a dataset is not whole: a data or episode file missing, not
    the size it had when committed, or unreadable, LeRobot's metadata files missing, or frame and episode
    counts other than the metadata's."""
    import pyarrow.parquet as pq

    path = Path(path)
    for name in ("meta/info.json", "meta/tasks.parquet", "meta/stats.json"):
        if not (path / name).is_file():
            raise _damaged(path, name, "missing")
    recorded: dict[str, int] = meta.get("files", {})  # datasets committed before sizes were kept have none
    present = _file_sizes(path)
    for name, size in recorded.items():
        if name not in present:
            raise _damaged(path, name, "missing")
        if present[name] != size:
            raise _damaged(path, name, f"{present[name]} bytes, {size} when committed")
    frames = 0
    for name in present:
        try:
            rows = pq.read_metadata(path / name).num_rows
        except Exception as error:  # noqa: BLE001  (pyarrow raises several kinds for a broken file)
            raise _damaged(path, name, f"unreadable: {error}") from None
        frames += rows if name.startswith("data/") else 0
    info = read_json(path / "meta" / "info.json", DatasetError)
    if frames != info.get("total_frames") or len(meta.get("seeds", [])) != info.get("total_episodes"):
        raise DatasetError(
            f"{path} holds {frames} frames of {len(meta.get('seeds', []))} recorded episodes, but its metadata claims "
            f"{info.get('total_frames')} frames of {info.get('total_episodes')}: record the dataset again with the "
            "same command and --overwrite (every episode is reproducible from its seed)"
        )


def write_episodes(path: Path, spec: DatasetSpec, episodes: list[Episode], task: str) -> None:
    """Append `episodes` to the dataset at `path` (created if missing) as one crash-safe commit."""
    if not episodes:
        return
    with _no_progress_bars(), _lean_writes(spec):
        _write_episodes(path, spec, episodes, task)


@contextlib.contextmanager
def _lean_writes(spec: DatasetSpec):
    """Two steps LeRobot's writer takes for every episode that change nothing in the files written, skipped:
    it embeds image bytes row by row whether or not the episode has images (two fifths of a kinematics
    dataset's writing time), and `datasets` hashes each episode's whole table with dill for a fingerprint,
    which names cache files that writing never reuses (a random fingerprint names them as well)."""
    import importlib

    from lerobot.datasets import dataset_writer

    # By module name: a type checker run from the project's root takes its datasets/ folder for the library.
    arrow_dataset: Any = importlib.import_module("datasets.arrow_dataset")
    generate_random_fingerprint = importlib.import_module("datasets.fingerprint").generate_random_fingerprint

    embed, fingerprint = dataset_writer.embed_images, arrow_dataset.generate_fingerprint
    if spec.image_shape is None:
        dataset_writer.embed_images = lambda dataset: dataset
    arrow_dataset.generate_fingerprint = lambda dataset: generate_random_fingerprint()
    try:
        yield
    finally:
        dataset_writer.embed_images, arrow_dataset.generate_fingerprint = embed, fingerprint


def _write_episodes(path: Path, spec: DatasetSpec, episodes: list[Episode], task: str) -> None:
    path = Path(path)
    recover(path)
    stage = _staging(path)
    repo_id = REPO_PREFIX + path.name
    new = not path.exists()
    if new:
        meta: dict[str, Any] = dict(spec.description(), seeds=[])
        stage.parent.mkdir(parents=True, exist_ok=True)
    else:
        meta = read_metadata(path)
        _copy_for_update(path, stage)
    append = _append_with_lerobot if spec.image_shape is not None or not _ARRAY_WRITER else _append_arrays
    append(stage, repo_id, spec, episodes, task, new)
    meta["seeds"] = list(meta["seeds"]) + [int(e.seed) for e in episodes]
    meta["files"] = _file_sizes(stage)  # what every later open checks the files against
    (stage / DRIVE_META).write_text(json.dumps(meta, indent=2))
    (stage / _COMPLETE_MARK).touch()
    if path.exists():
        path.rename(_retired(path))
    stage.rename(path)
    recover(path)


def _append_with_lerobot(
    stage: Path, repo_id: str, spec: DatasetSpec, episodes: list[Episode], task: str, new: bool
) -> None:
    """Append through LeRobot's own writer, frame by frame (image datasets: it encodes the images)."""
    LeRobotDataset = _lerobot()
    if new:
        dataset = LeRobotDataset.create(
            repo_id,
            fps=spec.fps,
            features=spec.lerobot_features(),
            root=stage,
            robot_type="highway-env",
            use_videos=False,
        )
    else:
        dataset = LeRobotDataset.resume(repo_id, root=stage)
    for episode in episodes:
        for frame in _frames(episode, spec, task):
            dataset.add_frame(frame)
        dataset.save_episode()
    dataset.finalize()


# ----------------------------------------------------------------------- image-free commits

# Image-free datasets are written by `_append_arrays`; False writes them through LeRobot's writer too (the
# tests compare the two).
_ARRAY_WRITER = True


def _append_arrays(
    stage: Path, repo_id: str, spec: DatasetSpec, episodes: list[Episode], task: str, new: bool
) -> None:
    """Append episodes as LeRobot's writer does, with the same files, values and statistics, but a commit
    at a time instead of a frame and an episode at a time: one table for all frames, one for all episode
    records, and LeRobot's metadata files written once (its writer spends about 0.25 s per episode, most
    of it rewriting info.json and stats.json and on per-dimension loops of its statistics)."""
    import pandas as pd
    import pyarrow as pa
    from lerobot.datasets import compute_stats, io_utils
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.feature_utils import get_hf_features_from_features
    from lerobot.datasets.utils import DEFAULT_EPISODES_PATH, update_chunk_file_indices
    from lerobot.utils.utils import flatten_dict

    hf_datasets: Any = importlib.import_module("datasets")  # by name: the project has a datasets/ folder
    if new:
        info = LeRobotDatasetMetadata.create(
            repo_id,
            fps=spec.fps,
            features=spec.lerobot_features(),
            robot_type="highway-env",
            root=stage,
            use_videos=False,
        ).info
        stats, tasks = None, None
        data_file = episodes_file = (0, 0)
    else:
        info, stats, tasks = io_utils.load_info(stage), io_utils.load_stats(stage), io_utils.load_tasks(stage)
        last = _last_episode_files(stage)
        data_file = update_chunk_file_indices(*last[:2], info.chunks_size)
        episodes_file = update_chunk_file_indices(*last[2:], info.chunks_size)
    if tasks is None:
        tasks = pd.DataFrame({"task_index": range(1)}, index=pd.Index([task], name="task"))
        io_utils.write_tasks(tasks, stage)
    elif task not in tasks.index:
        tasks.loc[task] = len(tasks)
        io_utils.write_tasks(tasks, stage)
    buffers = _episode_buffers(
        episodes,
        spec,
        info.features,
        info.total_episodes,
        info.total_frames,
        int(tasks.loc[task, "task_index"]),
    )
    lerobot_stats_class = compute_stats.RunningQuantileStats
    compute_stats.RunningQuantileStats = _fast_quantile_stats_class()
    try:
        episode_stats = [compute_stats.compute_episode_stats(b, info.features) for b in buffers]
    finally:
        compute_stats.RunningQuantileStats = lerobot_stats_class

    hf_features = get_hf_features_from_features(info.features)
    frames = hf_datasets.Dataset.from_dict(
        {key: np.concatenate([b[key] for b in buffers]) for key in hf_features},
        features=hf_features,
        split="train",
    ).with_format("arrow")[:]
    lengths = [len(b["index"]) for b in buffers]
    data_files = _place(_group_bytes(frames, lengths), data_file, info)
    _write_groups(
        frames, lengths, data_files, lambda c, f: stage / info.data_path.format(chunk_index=c, file_index=f)
    )
    records = []
    start = info.total_frames
    for k, (length, ep_stats, (chunk, file)) in enumerate(
        zip(lengths, episode_stats, data_files, strict=True)
    ):
        record = {
            "episode_index": info.total_episodes + k,
            "tasks": [task],
            "length": length,
            "data/chunk_index": chunk,
            "data/file_index": file,
            "dataset_from_index": start,
            "dataset_to_index": start + length,
            **flatten_dict({"stats": ep_stats}),
        }
        records.append({name: v.tolist() if isinstance(v, np.ndarray) else v for name, v in record.items()})
        start += length
    # LeRobot writes episode records in row groups of 10, each record naming the file that holds it.
    groups = [min(10, len(records) - i) for i in range(0, len(records), 10)]
    record_files = _place(_group_bytes(pa.Table.from_pylist(records), groups), episodes_file, info)
    for (chunk, file), first in zip(record_files, range(0, len(records), 10), strict=True):
        for record in records[first : first + 10]:
            record["meta/episodes/chunk_index"], record["meta/episodes/file_index"] = chunk, file
    _write_groups(
        pa.Table.from_pylist(records),
        groups,
        record_files,
        lambda c, f: stage / DEFAULT_EPISODES_PATH.format(chunk_index=c, file_index=f),
    )
    info.total_episodes += len(episodes)
    info.total_frames += sum(lengths)
    info.total_tasks = len(tasks)
    info.splits = {"train": f"0:{info.total_episodes}"}
    io_utils.write_info(info, stage)
    for ep_stats in episode_stats:  # folded one episode at a time, as LeRobot's writer folds them
        stats = compute_stats.aggregate_stats([stats, ep_stats]) if stats is not None else ep_stats
    io_utils.write_stats(stats, stage)


def _last_episode_files(path: Path) -> tuple[int, int, int, int]:
    """(data chunk, data file, record chunk, record file) of a dataset's last episode."""
    import pyarrow.parquet as pq

    columns = ["data/chunk_index", "data/file_index", "meta/episodes/chunk_index", "meta/episodes/file_index"]
    last = pq.read_table(sorted((path / "meta" / "episodes").rglob("*.parquet"))[-1], columns=columns)
    return tuple(int(last[name][-1].as_py()) for name in columns)  # type: ignore[return-value]


def _group_bytes(table: Any, lengths: list[int]) -> list[int]:
    starts = np.cumsum([0, *lengths[:-1]])
    return [table.slice(int(s), n).nbytes for s, n in zip(starts, lengths, strict=True)]


def _place(sizes: list[int], first: tuple[int, int], info: Any) -> list[tuple[int, int]]:
    """The (chunk, file) of each group of rows: the next file once a group would take the current one to
    LeRobot's file size limit (measured on the uncompressed rows, so files stay below it)."""
    from lerobot.datasets.utils import update_chunk_file_indices

    limit = info.data_files_size_in_mb * 1024**2
    placed, current, used = [], first, 0
    for size in sizes:
        if used and used + size >= limit:
            current, used = update_chunk_file_indices(*current, info.chunks_size), 0
        placed.append(current)
        used += size
    return placed


def _write_groups(table: Any, lengths: list[int], placed: list[tuple[int, int]], path_of: Any) -> None:
    """Write consecutive groups of `table`'s rows, one row group each, into the files `placed` names."""
    import pyarrow.parquet as pq

    offset = 0
    groups = list(zip(placed, lengths, strict=True))
    for target, in_file in itertools.groupby(groups, key=lambda group: group[0]):
        path = Path(path_of(*target))
        path.parent.mkdir(parents=True, exist_ok=True)
        with pq.ParquetWriter(path, schema=table.schema, compression="snappy", use_dictionary=True) as writer:
            for _, length in in_file:
                writer.write_table(table.slice(offset, length))
                offset += length


def _first_above(edges: np.ndarray, values: np.ndarray) -> np.ndarray:
    """`np.searchsorted(edges[d], values[d, j], side="right")` for (D, K) sorted rows of edges and (D, J)
    values at once: a guess from each row's uniform spacing, corrected by comparisons; values it cannot
    settle (a row not sorted, or the guess too far off) get numpy's own search."""
    rows, width = np.arange(len(edges))[:, None], edges.shape[1]
    low, high = edges[:, :1], edges[:, -1:]
    with np.errstate(divide="ignore", invalid="ignore"):
        guess = np.floor((values - low) / (high - low) * (width - 1)) + 1
    k = np.clip(np.nan_to_num(guess, nan=0.0, posinf=width, neginf=0.0), 0, width).astype(np.int64)
    for _ in range(3):
        down = (k > 0) & (edges[rows, np.maximum(k - 1, 0)] > values)
        up = (k < width) & (edges[rows, np.minimum(k, width - 1)] <= values)
        k = k - down + up
    settled = ((k == 0) | (edges[rows, np.maximum(k - 1, 0)] <= values)) & (
        (k == width) | (edges[rows, np.minimum(k, width - 1)] > values)
    )
    settled &= np.all(edges[:, 1:] >= edges[:, :-1], axis=1)[:, None]
    for d, j in zip(*np.nonzero(~settled), strict=True):
        k[d, j] = np.searchsorted(edges[d], values[d, j], side="right")
    return k


@functools.cache
def _fast_quantile_stats_class() -> type:
    """LeRobot's `RunningQuantileStats` for statistics of one batch (an episode), with its quantiles read
    off the sorted values instead of 5,000-bin histograms built and summed per dimension and quantile. The
    same numbers: the histogram's cumulative count at a bin edge is the number of values below it, so its
    search for a quantile's bin is a search of the sorted values (the tests compare them bit for bit). A
    second batch, or values outside the bins, go back to LeRobot's own histograms."""
    from lerobot.datasets.compute_stats import RunningQuantileStats

    class FastQuantileStats(RunningQuantileStats):
        _sorted: np.ndarray | None = None

        def _update_histograms(self, batch: np.ndarray) -> None:
            edges = np.stack(self._bin_edges)  # (D, bins + 1)
            ordered = np.sort(batch, axis=0)
            inside = bool(np.all((edges[:, 0] <= ordered[0]) & (ordered[-1] <= edges[:, -1])))
            if self._sorted is not None or self._count != len(batch) or not inside:
                if self._sorted is not None:  # a second batch: the first one's histograms after all
                    super()._update_histograms(self._sorted)
                    self._sorted = None
                return super()._update_histograms(batch)
            self._sorted, self._edges = ordered, edges

        def _compute_quantiles(self) -> list[np.ndarray]:
            if self._sorted is None:
                return super()._compute_quantiles()
            values, edges, n, bins = self._sorted, self._edges, self._count, self._num_quantile_bins
            rows = np.arange(len(edges))[:, None]
            targets = np.array([q * n for q in self._quantile_list])  # (Q,)
            # The first bin whose cumulative count reaches a target: the bin below the first edge above the
            # target-th smallest value (what LeRobot's search of the histogram's cumulative sum finds).
            kth = values[np.maximum(np.ceil(targets).astype(np.int64), 1) - 1].T  # (D, Q)
            index = np.minimum(_first_above(edges, kth) - 1, bins - 1)
            index[:, targets <= 0] = 0
            low, upper = edges[rows, index], edges[rows, np.minimum(index + 1, bins)]
            # Cumulative counts below the bin and through it: values below its lower and upper edges.
            before = (values.T[:, None, :] < low[:, :, None]).sum(axis=2)
            through = np.where(index < bins - 1, (values.T[:, None, :] < upper[:, :, None]).sum(axis=2), n)
            in_bin = through - before
            interpolate = (index > 0) & (in_bin > 0)
            with np.errstate(divide="ignore", invalid="ignore"):
                between = low + (targets - before) / in_bin * (upper - low)
            value = np.where(index == 0, edges[:, :1], np.where(interpolate, between, low))
            # LeRobot gathers numpy scalars: float32 edges stay float32 unless one is interpolated.
            return [
                value[:, j] if interpolate[:, j].any() else value[:, j].astype(edges.dtype)
                for j in range(len(targets))
            ]

    return FastQuantileStats


def _episode_buffers(
    episodes: list[Episode],
    spec: DatasetSpec,
    features: dict,
    first_episode: int,
    first_frame: int,
    task_index: int,
) -> list[dict[str, np.ndarray]]:
    """Each episode's columns as LeRobot's writer holds them when it saves an episode: every feature in
    `features`' order, (N,) for shape (1,), and LeRobot's index, time and task columns as it builds them."""
    buffers = []
    frame = first_frame
    for k, episode in enumerate(episodes):
        n = len(episode)
        columns = _columns(episode, spec)
        own = {
            "timestamp": np.stack([i / spec.fps for i in range(n)]),  # add_frame's Python floats
            "frame_index": np.arange(n),
            "episode_index": np.full((n,), first_episode + k),
            "index": np.arange(frame, frame + n),
            "task_index": np.full((n,), task_index),
        }
        buffers.append(
            {
                key: own[key]
                if key in own
                else columns[key].reshape(n)
                if tuple(feature["shape"]) == (1,)
                else columns[key]
                for key, feature in features.items()
            }
        )
        frame += n
    return buffers


@dataclass(frozen=True)
class Demonstrations:
    """A dataset's frames as numpy arrays, in frame order.

    Attributes:
        observations: (N, *observation_shape) float32 kinematics, or (N, stack, W, H) uint8 image stacks.
        actions: (N,) int64 meta-actions or (N, 2) float32.
        episode_index: (N,) int64 LeRobot episode index of each frame.
        rounds: (N,) int64 DAgger round of each frame (0: plain demonstrations).
        learner_acted: (N,) bool, True where the learner, not the expert, drove (DAgger rounds).
        executed_actions: what was executed at each frame, shaped like `actions` (DAgger: the learner's or
            the expert's action, while `actions` holds the expert's label).
        seeds: (N,) int64 scenario seed of each frame's episode.
        rewards, dones, crashed: (N,) per-frame results of the action.
        ego: name -> (N,) array of ego signals.
        metadata: drive's dataset metadata.
    """

    observations: np.ndarray
    actions: np.ndarray
    episode_index: np.ndarray
    rounds: np.ndarray
    learner_acted: np.ndarray
    executed_actions: np.ndarray
    seeds: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    crashed: np.ndarray
    ego: dict[str, np.ndarray]
    metadata: dict[str, Any]

    @property
    def n_episodes(self) -> int:
        return len(np.unique(self.episode_index))


def provenance_of(demos: Demonstrations, path: Path) -> dict[str, Any]:
    """What a model card records of the demonstrations a policy learned from."""
    return {
        "path": str(path),
        "expert": demos.metadata.get("expert"),
        "episodes": demos.n_episodes,
        "frames": len(demos.actions),
        "seeds": [int(demos.seeds.min()), int(demos.seeds.max())],
    }


def open_lerobot(path: Path, **options: Any):
    """The dataset as LeRobot's own `LeRobotDataset` (for LeRobot tooling); `options` go to it, e.g.
    `delta_timestamps` for the action chunks LeRobot's policies train on."""
    path = Path(path)
    read_metadata(path)
    return _lerobot()(REPO_PREFIX + path.name, root=path, **options)


def load_demonstrations(path: Path) -> Demonstrations:
    """Read every frame of a drive dataset through LeRobot into numpy arrays."""
    meta = read_metadata(Path(path))
    with _no_progress_bars():
        table = open_lerobot(path).hf_dataset.with_format("numpy")[:]
    obs_shape = tuple(meta["observation_shape"])
    if meta.get("image_shape"):
        observations = _stack_images(table["observation.image"], table["episode_index"], obs_shape)
    elif "observation.environment_state" in table:  # the ego's row, then the others'
        ego = np.asarray(table["observation.state"], dtype=np.float32)
        others = np.asarray(table["observation.environment_state"], dtype=np.float32)
        observations = np.concatenate([ego, others], axis=1).reshape((-1, *obs_shape))
    else:  # datasets written before the split: every row in observation.state
        observations = np.asarray(table["observation.state"], dtype=np.float32).reshape((-1, *obs_shape))
    actions = np.asarray(table["action"])
    executed = np.asarray(table["dagger.executed_action"])
    if meta["action_kind"] == "discrete":
        actions, executed = actions.reshape(-1).astype(np.int64), executed.reshape(-1).astype(np.int64)
    else:
        actions, executed = actions.astype(np.float32), executed.astype(np.float32)
    flat = lambda key: np.asarray(table[key]).reshape(-1)
    return Demonstrations(
        observations=observations,
        actions=actions,
        episode_index=flat("episode_index").astype(np.int64),
        rounds=flat("dagger.round").astype(np.int64),
        learner_acted=flat("dagger.learner_acted").astype(bool),
        executed_actions=executed,
        seeds=flat("episode.seed").astype(np.int64),
        rewards=flat("next.reward").astype(np.float32),
        dones=flat("next.done").astype(bool),
        crashed=flat("next.crashed").astype(bool),
        ego={name: flat(f"ego.{name}") for name in _STATE_SIGNALS},
        metadata=meta,
    )


def _stack_images(images: Any, episode_index: np.ndarray, obs_shape: tuple[int, ...]) -> np.ndarray:
    """Rebuild highway-env's frame stacks from the newest frames: stack_t = frames t-k+1..t, zeros before reset."""
    stack = obs_shape[0]
    frames = np.stack([np.asarray(img)[..., 0].T for img in images]).astype(np.uint8)  # (N, W, H)
    episode_index = np.asarray(episode_index).reshape(-1)
    out = np.zeros((len(frames), *obs_shape), dtype=np.uint8)
    start = 0
    for t in range(len(frames)):
        if t == 0 or episode_index[t] != episode_index[t - 1]:
            start = t
        for k in range(stack):
            src = t - (stack - 1 - k)
            if src >= start:
                out[t, k] = frames[src]
    return out


def summarize(path: Path) -> dict[str, Any]:
    """Episodes, frames, action histogram (discrete) or ranges (continuous), returns and collisions of the
    dataset at `path`. Reads only those columns, straight from its parquet files: `drive dataset info` takes
    a second, not the many LeRobot needs to import and open the whole dataset."""
    import pyarrow.parquet as pq

    meta = read_metadata(Path(path))
    columns = ["episode_index", "action", "next.reward", "next.crashed", "ego.speed_mps"]
    tables = [pq.read_table(f, columns=columns) for f in sorted((Path(path) / "data").rglob("*.parquet"))]
    column = lambda key: np.concatenate([np.asarray(t[key].to_pylist()) for t in tables])
    episode_index = column("episode_index").reshape(-1)
    actions = column("action")
    episodes, first = np.unique(episode_index, return_inverse=True)
    returns = np.bincount(first, weights=column("next.reward").reshape(-1), minlength=len(episodes))
    crashed = np.bincount(first, weights=column("next.crashed").reshape(-1), minlength=len(episodes)) > 0
    summary: dict[str, Any] = {
        "expert": meta.get("expert"),
        "scenario": meta.get("scenario", {}).get("name"),
        "action_noise": float(meta.get("action_noise", 0.0)),
        "noise_actions": meta.get("noise_actions"),
        "episodes": len(episodes),
        "frames": len(actions),
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "return_min": float(returns.min()),
        "return_max": float(returns.max()),
        "collisions": int(crashed.sum()),
        "collision_rate": float(crashed.mean()),
        "mean_speed_mps": float(column("ego.speed_mps").mean()),
    }
    if meta["action_kind"] == "discrete":
        actions = actions.reshape(-1).astype(np.int64)
        n = int(meta.get("n_actions") or actions.max() + 1)
        summary["action_histogram"] = np.bincount(actions, minlength=n).tolist()
    else:
        summary["action_min"] = actions.min(axis=0).tolist()
        summary["action_max"] = actions.max(axis=0).tolist()
        summary["action_mean"] = actions.mean(axis=0).tolist()
    return summary
