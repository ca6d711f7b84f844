"""Run directories: the one lifecycle every stage's output folder follows, atomic writes, and provenance.

`open_run` decides what an existing output folder means (refuse, replace with `overwrite`, continue an
unfinished run with `resume` after checking that its settings are the same), keeps the run's state file, and
`Run.finish` marks it done; `write_json`, `write_text`, `write_csv` and `install` write files atomically.
"""

from __future__ import annotations

import csv
import dataclasses
import fcntl
import json
import logging
import math
import os
import platform
import shutil
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

logger = logging.getLogger(__name__)

_PACKAGES = ("drive", "highway-env", "gymnasium", "stable-baselines3", "torch", "lerobot", "numpy")


def finite(value: Any) -> Any:
    """JSON has no NaN or infinity: null instead, recursively."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    return value


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def identity(config: Any, leave_out: tuple[str, ...]) -> dict[str, Any]:
    """A dataclass config as plain JSON data, without the fields that do not change results (workers,
    progress bars...): what a resumed run must share with the run it continues."""
    data = dataclasses.asdict(config)
    for key in leave_out:
        data.pop(key)
    return json.loads(json.dumps(data, default=str))


def differences(saved: dict[str, Any], current: dict[str, Any], prefix: str = "") -> str:
    """The settings in which a saved run and the current config differ (nested ones dotted), for one line
    of an error message."""
    missing = object()
    parts = []
    for key in sorted(set(saved) | set(current)):
        old, new = saved.get(key, missing), current.get(key, missing)
        if old == new:
            continue
        if isinstance(old, dict) and isinstance(new, dict):
            parts.append(differences(old, new, f"{prefix}{key}."))
            continue
        old_text = "unset" if old is missing else json.dumps(old)
        new_text = "unset" if new is missing else json.dumps(new)
        parts.append(f"{prefix}{key} {old_text} there, {new_text} here")
    return "; ".join(parts)


def with_defaults(saved: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    """`saved` with the settings it lacks filled in from `defaults` (nested ones too): a run recorded before a
    setting existed ran as that setting's default does."""
    filled = dict(saved)
    for key, value in defaults.items():
        if key not in filled:
            filled[key] = value
        elif isinstance(filled[key], dict) and isinstance(value, dict):
            filled[key] = with_defaults(filled[key], value)
    return filled


def read_json(path: Path, error: type[Exception] | None = None) -> Any:
    """Read a JSON file that drive wrote, with a one-line error naming it when it is damaged."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as failure:
        raise (error or RunError)(
            f"{path} is damaged (not valid JSON at line {failure.lineno}): restore it from a "
            "copy, or delete the folder that holds it and run the command again"
        ) from None
    except UnicodeDecodeError:
        raise (error or RunError)(
            f"{path} is damaged (not text): restore it from a copy, or delete the folder "
            "that holds it and run the command again"
        ) from None


def partial_path(path: Path) -> Path:
    """Where `path` is written before it is renamed into place (same folder, same suffix)."""
    path = Path(path)
    return path.with_name(f"{path.stem}.partial{path.suffix}")


def write_atomically(path: Path, write: Callable[[Path], object]) -> None:
    """Call `write(partial)` and rename the result to `path`, so a reader sees the old file or the new one,
    never half of one."""
    partial = partial_path(path)
    write(partial)
    partial.replace(path)


def write_json(path: Path, data: Any, *, sort_keys: bool = False) -> None:
    """Write JSON atomically; NaN and infinity become null."""
    text = (
        json.dumps(finite(data), indent=2, default=_json_default, allow_nan=False, sort_keys=sort_keys) + "\n"
    )
    write_text(path, text)


def write_text(path: Path, text: str) -> None:
    """Write a text file atomically."""
    write_atomically(Path(path), lambda partial: partial.write_text(text))


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """Write rows (dicts with the same keys) as CSV, atomically."""

    def write(partial: Path) -> None:
        with partial.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)

    write_atomically(Path(path), write)


def install(source: Path, target: Path) -> None:
    """Copy the file `source` to `target` atomically."""
    write_atomically(Path(target), lambda partial: shutil.copy2(source, partial))


def copy_tree(source: Path, target: Path) -> None:
    """Copy the folder `source` to `target`, replacing what is there, so that `target` is the old folder or
    the complete new one, never part of it (but for the instant between the old one's removal and the rename)."""
    partial = Path(target).with_name(f".{Path(target).name}.partial")
    if partial.exists():
        shutil.rmtree(partial)
    shutil.copytree(source, partial)
    if Path(target).exists():
        shutil.rmtree(target)
    partial.replace(target)


class RunError(ValueError):
    """An output folder that cannot be used as asked; the message says what to do."""


_HELD: dict[Path, FolderLock] = {}  # the folder locks this process holds, by lock file


class FolderLock:
    """An exclusive OS lock on an output folder (`flock` on a hidden file beside it), held until `release` or
    until the process ends: the kernel drops it when a process dies, so kill -9 leaves no stale lock."""

    def __init__(self, folder: Path, error: type[Exception] = RunError) -> None:
        folder = Path(folder)
        self.path = folder.parent / f".{folder.name}.lock"
        self._fd: int | None = None
        # Locks keep processes apart. In one process a stage runs to its end or fails before the next one
        # opens the folder, so a lock this process still holds (a failed run's, not yet collected) is handed over.
        self.path = _resolved(self.path)
        held = _HELD.pop(self.path, None)
        if held is not None:
            held.release()
        existing = next(p for p in folder.parents if p.exists())
        if not existing.is_dir():
            raise error(f"{existing} is a file, not a folder: choose another --out")
        try:
            folder.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as failure:
            raise error(
                f"cannot write to {folder.parent} ({failure.strerror}): choose another --out"
            ) from None
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(self._fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(self._fd)
            self._fd = None
            raise error(
                f"{folder} is being written by another drive process (PID {holder}): wait for it to "
                "finish, or choose another --out"
            ) from None
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, f"{os.getpid()}\n".encode(), 0)
        _HELD[self.path] = self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the lock
            self._fd = None
            if _HELD and _HELD.get(self.path) is self:  # _HELD is None while the interpreter shuts down
                del _HELD[self.path]

    def __del__(self) -> None:
        self.release()


def _resolved(path: Path) -> Path:
    return Path(path).expanduser().resolve()


def check_not_an_input(out: Path, inputs: list[Path], error: type[Exception] = RunError) -> None:
    """Refuse an output folder that is or holds one of the command's own inputs, which replacing it would
    delete. (An output inside an input is fine: a checkpoint's evaluation lives in its folder.)"""
    target = _resolved(out)
    for given in inputs:
        source = _resolved(given)
        if source == target or source.is_relative_to(target):
            raise error(f"--out {out} would overwrite the command's own input {given}: choose another --out")


@dataclass
class Run:
    """One stage's output folder while the stage writes it.

    Attributes:
        out: the folder the finished output lives in.
        work: the folder the stage writes into: `out` itself, or for a staged run a hidden sibling that
            `finish` renames to `out`, so the output appears only when complete.
        state: the stage's own record (its progress), saved with `save`; `state["config"]` is the identity.
        resumed: whether an unfinished run was found and continues.
    """

    out: Path
    work: Path
    kind: str
    state: dict[str, Any]
    resumed: bool
    state_file: Path
    lock: FolderLock | None = None

    def save(self) -> None:
        """Write the state file atomically."""
        write_json(self.state_file, self.state)

    def finish(self) -> None:
        """Mark the run finished (a staged run's work folder replaces `out` in one rename) and unlock it."""
        self.state["finished"] = True
        self.save()
        if self.work != self.out:
            if self.out.exists():
                shutil.rmtree(self.out)
            self.work.replace(self.out)
            self.state_file = self.out / self.state_file.name
        self.release()

    def abandon(self) -> None:
        """Undo the opening of a run that had not started, when an input it reads only then turns out wrong: the
        state file goes, and the folder too if that empties it, so the refused command leaves nothing behind."""
        self.state_file.unlink(missing_ok=True)
        if self.work.is_dir() and not any(self.work.iterdir()):
            self.work.rmdir()
        self.release()

    def release(self) -> None:
        """Let another process write the folder (also done when the process ends)."""
        if self.lock is not None:
            self.lock.release()


def _state_name(kind: str) -> str:
    return f"{kind}-state.json"


def _holds_something(folder: Path) -> bool:
    return folder.is_dir() and any(folder.iterdir())


def _listing(folder: Path) -> str:
    names = sorted(p.name + ("/" if p.is_dir() else "") for p in folder.iterdir())
    return ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")


def open_run(
    out: Path,
    kind: str,
    identity: dict[str, Any],
    *,
    defaults: dict[str, Any] | None = None,
    overwrite: bool = False,
    resume: bool = True,
    staged: bool = False,
    marker: str | None = None,
    saved_identity: Callable[[Path], dict[str, Any] | None] | None = None,
    before: Callable[[Path], None] | None = None,
    inputs: tuple[Path, ...] = (),
    must_resume: bool = False,
    what: str | None = None,
    error: type[Exception] = RunError,
) -> Run:
    """Open the output folder `out` of a `kind` run (bc, dagger, finetune, eval, dataset) with these settings.

    - `overwrite`: an earlier run at `out` is deleted and the run starts again (a staged run keeps unfinished
      work with the same settings, which gives the same result, and replaces `out` when it finishes).
    - An unfinished run with the same settings continues when `resume` is set; with other settings, or when
      `resume` is not set, the error names the differing settings and the options that would proceed.
    - A finished run, or a folder holding anything else, is refused; `overwrite` replaces only a folder that
      holds this kind's output, never anything else, and never one of the command's `inputs`.
    - The folder is locked for this process (see `FolderLock`): a second writer is refused, naming the first.

    Args:
        identity: the settings a continued run must share with the run it continues (plain JSON data).
        defaults: the identity of the config's defaults; a saved run that lacks a setting (one drive gained
            since) is taken to have run with its default, so that it still resumes.
        staged: write into a hidden sibling folder and rename it to `out` on `finish` (reports).
        marker: a file whose presence means `out` holds a finished output of this kind even without a
            state file (outputs written before drive kept one).
        saved_identity: for outputs that record their settings themselves (a dataset's metadata): returns
            them for a folder that holds such an output, else None. Such runs never finish.
        before: called with `out` once the folder is locked, before it is inspected (a dataset finishes a
            commit that a killed writer left).
        inputs: the command's own inputs, which `out` must not be, hold or lie inside.
        must_resume: `resume` was asked for explicitly, so finding nothing to continue is an error.
        what: how messages name the output, e.g. "a DAgger run" (default "a {kind} run").
        error: the exception class of refusals.
    """
    out = Path(out)
    what = what or f"a {kind} run"
    identity = json.loads(json.dumps(identity, default=str))
    defaults = json.loads(json.dumps(defaults or {}, default=str))
    work = out.parent / f".{out.name}.partial" if staged else out
    state_file = work / _state_name(kind)
    if out.exists() and not out.is_dir():
        raise error(f"{out} is a file, not a folder: choose another --out")
    check_not_an_input(out, list(inputs), error)
    lock = FolderLock(out, error)
    if before is not None:
        before(out)

    def holds_output(folder: Path) -> bool:
        if marker and (folder / marker).is_file():  # even a damaged one, which --overwrite must replace
            return True
        if saved_identity is not None:
            try:
                return saved_identity(folder) is not None
            except ValueError:
                return False
        return (folder / _state_name(kind)).is_file() or bool(marker and (folder / marker).is_file())

    if overwrite and _holds_something(out) and not holds_output(out):
        raise error(
            f"{out} holds files that are not {what} ({_listing(out)}): --overwrite replaces only drive's "
            "own output; move them away or choose another --out"
        )
    if overwrite and out.exists() and not staged:
        shutil.rmtree(out)
    if staged and _holds_something(out) and not overwrite:
        held = f"already holds {what}" if holds_output(out) else f"exists and is not {what}"
        raise error(f"{out} {held}: pass --overwrite to replace it, or choose another --out")
    state: dict[str, Any] | None
    if saved_identity is not None:
        saved = saved_identity(out) if _holds_something(out) else None
        state = {"config": saved} if saved is not None else None
    else:
        state = read_json(state_file, error) if state_file.is_file() else None
        if state is None and not staged and holds_output(out):
            state = {"config": identity, "finished": True}
    saved_config = with_defaults(state.get("config") or {}, defaults) if state is not None else None
    if state is not None and saved_config != identity:
        if not staged:
            raise error(
                f"{out} holds {what} with other settings ({differences(saved_config or {}, identity)}): "
                "pass --overwrite to start again, or choose another --out"
            )
        state = None  # a staged run's unfinished work for other settings: nothing a user asked to keep
    if state is not None:
        if state.get("finished"):
            raise error(
                f"{out} already holds {what}, finished: pass --overwrite to redo it, or choose another --out"
            )
        if not resume:
            raise error(
                f"{out} already holds {what}: pass --resume to continue it, or --overwrite to replace it"
            )
        return Run(out=out, work=work, kind=kind, state=state, resumed=True, state_file=state_file, lock=lock)
    if must_resume:
        raise error(f"nothing to resume at {out}: drop --resume to start a new {what.removeprefix('a ')}")
    if staged and work.exists():
        shutil.rmtree(work)
    elif _holds_something(work):
        raise error(
            f"{out} holds files that are not {what} ({_listing(out)}): choose another --out, or move them away"
        )
    run = Run(
        out=out,
        work=work,
        kind=kind,
        state={"config": identity},
        resumed=False,
        state_file=state_file,
        lock=lock,
    )
    try:
        if saved_identity is None:
            work.mkdir(parents=True, exist_ok=True)
            run.save()
        else:  # its writer creates the output: only check that it can
            out.parent.mkdir(parents=True, exist_ok=True)
            probe = out.parent / f".{out.name}.probe"
            probe.touch()
            probe.unlink()
            if out.exists():
                out.rmdir()
    except OSError as failure:
        raise error(f"cannot write to {out.parent} ({failure.strerror}): choose another --out") from None
    return run


def provenance() -> dict[str, Any]:
    """Package versions, Python, platform and the git commit of the working tree (None outside git)."""
    versions: dict[str, str | None] = {}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    try:
        commit = (
            subprocess.run(
                ["git", "rev-parse", "HEAD"],
                capture_output=True,
                text=True,
                timeout=10,
                cwd=Path(__file__).parent,
            ).stdout.strip()
            or None
        )
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {
        "versions": versions,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "git_commit": commit,
    }


def _duration(seconds: float) -> str:
    minutes, secs = divmod(round(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes} min" if hours else f"{minutes} min {secs} s" if minutes else f"{secs} s"


# Where bars of lockstep episodes tell their projection: past the first batch (see Progress).
EPISODES_TELL_AT = 0.25


class Progress(tqdm):
    """tqdm that says once, early, how long the whole job will take: as soon as `tell_at` of it is done and
    5 s have passed, a log line (which the bar keeps above itself) projects the rest at the rate so far. It
    says so with the bar hidden too (`--no-progress`), for logs and terminals without one.

    Steps and epochs come at an even rate, so 2% tells. Episodes run in lockstep batches end crashes first
    and the rest together: bars of episodes pass EPISODES_TELL_AT, past the first batch (at 2% a 35 s collection was
    projected at 20 minutes)."""

    def __init__(self, *args: Any, tell_at: float = 0.02, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._tell_at = tell_at
        # A hidden bar keeps neither its description nor its unit.
        self._what, self._unit = kwargs.get("desc") or "", kwargs.get("unit") or "it"
        self._counted: float = 0
        self._started, self._told = time.monotonic(), False

    def update(self, n: float | None = 1) -> None:
        super().update(n)
        if (
            self.disable
        ):  # a hidden tqdm counts nothing, and callers that update by `done - bar.n` would overcount
            self.n += n or 0
        self._counted += n or 0
        elapsed = time.monotonic() - self._started
        total = self.total or 0
        if (
            not self._told
            and total
            and 0 < self._counted < total
            and self._counted >= total * self._tell_at
            and elapsed >= 5
        ):
            self._told = True
            logger.info(
                "%s: about %s to go (%s so far for %d of %d %s)",
                self._what,
                _duration(elapsed * (total - self._counted) / self._counted),
                _duration(elapsed),
                self._counted,
                total,
                self._unit,
            )
