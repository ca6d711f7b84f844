"""Nothing lost, whatever the user does: each case runs the real console script and checks its exit code, its
one-line message and that no data was lost. With DRIVE_CASE_TABLE=FILE set, every command run here is
recorded in FILE (one JSON line: the command, its exit code, the first line it printed), which
`python tests/test_bad_input.py FILE` prints as a Markdown table.

Cases with two processes start real ones; read-only places are read-only bind mounts (root ignores file
modes), skipped where the machine allows no mounts.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

DRIVE = [sys.executable, "-m", "drive"]
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}
TINY = ["--scenario", "highway-fast", "--duration", "4", "--no-progress"]


def drive(*args: str | Path, timeout: float = 600) -> subprocess.CompletedProcess:
    result = subprocess.run(
        [*DRIVE, *map(str, args)], capture_output=True, text=True, env=ENV, timeout=timeout
    )
    table = os.environ.get("DRIVE_CASE_TABLE")
    if table:
        said = [
            line
            for line in (result.stderr + result.stdout).splitlines()
            if line.strip() and not line.startswith("INFO")
        ]
        with open(table, "a") as f:
            f.write(
                json.dumps(
                    {
                        "command": ["drive", *map(str, args)],
                        "rc": result.returncode,
                        "first_line": said[0] if said else "",
                    }
                )
                + "\n"
            )
    return result


def start(*args: str | Path) -> subprocess.Popen:
    return subprocess.Popen(
        [*DRIVE, *map(str, args)], env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )


def wait_for(condition: Callable[[], bool], timeout_s: float = 300) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.1)


def one_line(result: subprocess.CompletedProcess) -> str:
    """The error as the user sees it: exactly one line on stderr, no traceback."""
    lines = [line for line in result.stderr.splitlines() if line.strip() and not line.startswith("INFO")]
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    assert len(lines) == 1, result.stderr[-3000:]
    return lines[0]


def loads(dataset: Path) -> int:
    """Episodes of a dataset that must load: its every frame read through LeRobot."""
    from drive.dataset import load_demonstrations

    return load_demonstrations(dataset).n_episodes


@contextlib.contextmanager
def read_only(folder: Path) -> Iterator[None]:
    """`folder` on a read-only bind mount for the duration."""
    mounted = (
        subprocess.run(["mount", "--bind", str(folder), str(folder)], capture_output=True).returncode == 0
    )
    if not mounted:
        pytest.skip("no bind mounts here: read-only places cannot be made for root")
    try:
        subprocess.run(
            ["mount", "-o", "remount,ro,bind", str(folder), str(folder)], check=True, capture_output=True
        )
        yield
    finally:
        subprocess.run(["umount", str(folder)], capture_output=True)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict[str, Path]:
    """A small dataset, a BC policy trained on it, and a report; each test copies what it changes."""
    root = tmp_path_factory.mktemp("bad-input")
    dataset, policy, report = root / "rule", root / "bc", root / "report"
    assert drive("collect", "--episodes", "4", "--out", dataset, *TINY).returncode == 0
    assert (
        drive(
            "train", "bc", "--dataset", dataset, "--out", policy, "--epochs", "2", "--no-progress"
        ).returncode
        == 0
    )
    assert (
        drive(
            "eval",
            "--policy",
            "idle",
            "--episodes",
            "2",
            "--videos",
            "0",
            "--autonomy-mode",
            "counting",
            "--out",
            report,
            *TINY,
        ).returncode
        == 0
    )
    return {"dataset": dataset, "policy": policy, "report": report, "root": root}


def copy(source: Path, target: Path) -> Path:
    shutil.copytree(source, target)
    return target


# ------------------------------------------------------------------------------------------- two processes


def test_a_second_collect_on_a_dataset_being_written_is_refused_and_the_first_finishes(data, tmp_path):
    out = copy(data["dataset"], tmp_path / "ds")
    first = start("collect", "--episodes", "12", "--commit-every", "1", "--resume", "--out", out, *TINY)
    wait_for(lambda: (tmp_path / ".ds.lock").is_file() and (tmp_path / ".ds.lock").read_text().strip() != "")
    second = drive("collect", "--episodes", "14", "--resume", "--out", out, *TINY)
    assert second.returncode == 2 and f"PID {first.pid}" in one_line(second)
    assert first.wait(timeout=600) == 0, first.stderr.read()
    assert loads(out) == 12


def test_two_fresh_collects_into_one_folder_keep_the_first_ones_episodes(tmp_path):
    out = tmp_path / "ds"
    first = start("collect", "--episodes", "6", "--commit-every", "1", "--out", out, *TINY)
    wait_for(lambda: (tmp_path / ".ds.lock").is_file() and (tmp_path / ".ds.lock").read_text().strip() != "")
    second = drive("collect", "--episodes", "3", "--out", out, *TINY)
    assert second.returncode == 2 and "being written by another drive process" in one_line(second)
    assert first.wait(timeout=600) == 0, first.stderr.read()
    assert loads(out) == 6


def test_reading_a_dataset_while_it_is_written_breaks_nothing(data, tmp_path):
    out = copy(data["dataset"], tmp_path / "ds")
    writer = start("collect", "--episodes", "10", "--commit-every", "1", "--resume", "--out", out, *TINY)
    readings = []
    while writer.poll() is None:
        readings.append(drive("dataset", "info", out, "--json").returncode)
    assert writer.returncode == 0, writer.stderr.read()
    assert loads(out) == 10 and readings and 0 in readings


# ------------------------------------------------------------------------------------------ --overwrite


def test_overwrite_never_deletes_what_drive_did_not_write(tmp_path):
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("keep me")
    for command in (
        ["collect", "--episodes", "1", *TINY],
        ["train", "bc", "--dataset", notes],
        ["eval", "--policy", "idle", "--episodes", "1", *TINY],
    ):
        result = drive(*command, "--out", notes, "--overwrite")
        assert result.returncode == 2, result.stderr
        assert "todo.txt" in one_line(result) or "not a LeRobot dataset" in one_line(result)
    assert (notes / "todo.txt").read_text() == "keep me"


def test_overwrite_never_replaces_the_commands_own_input(data, tmp_path):
    dataset = copy(data["dataset"], tmp_path / "ds")
    report = copy(data["report"], tmp_path / "report")
    policy = copy(data["policy"], tmp_path / "bc")
    cases = [
        ["train", "bc", "--dataset", dataset, "--out", dataset, "--overwrite"],
        ["eval", "--policy", policy, "--out", policy, "--overwrite", "--episodes", "1", *TINY],
        ["report", "compare", report, data["report"], "--out", report, "--overwrite"],
    ]
    for command in cases:
        result = drive(*command)
        assert result.returncode == 2 and "own input" in one_line(result), result.stderr
    assert loads(dataset) == 4 and (policy / "model.zip").is_file() and (report / "summary.json").is_file()


# ------------------------------------------------------------------------------------------------ corrupt


def test_a_truncated_data_file_is_named_by_every_command_that_reads_it(data, tmp_path):
    dataset = copy(data["dataset"], tmp_path / "ds")
    part = next((dataset / "data").rglob("*.parquet"))
    part.write_bytes(part.read_bytes()[: part.stat().st_size // 2])
    commands = [
        ["collect", "--episodes", "5", "--resume", "--out", dataset, *TINY],
        ["dataset", "info", dataset],
        ["train", "bc", "--dataset", dataset, "--out", tmp_path / "bc"],
        [
            "train",
            "dagger",
            "--init",
            data["policy"],
            "--dataset",
            dataset,
            "--out",
            tmp_path / "dagger",
            *TINY,
        ],
        [
            "finetune",
            "sac",
            "--init",
            "none",
            "--action",
            "continuous",
            "--demo-dataset",
            dataset,
            "--critic-warmup",
            "0",
            "--out",
            tmp_path / "sac",
            *TINY,
        ],
    ]
    for command in commands:
        result = drive(*command)
        line = one_line(result)
        assert result.returncode == 2 and str(part.relative_to(dataset)) in line and "damaged" in line, line
    assert "--overwrite" in one_line(drive(*commands[0]))
    # What the message says to do works: the same command with --overwrite records the dataset again.
    again = drive("collect", "--episodes", "4", "--overwrite", "--out", dataset, *TINY)
    assert again.returncode == 0, again.stderr[-2000:]
    assert loads(dataset) == 4


def test_damaged_json_is_named(data, tmp_path):
    dataset = copy(data["dataset"], tmp_path / "ds")
    (dataset / "meta" / "drive.json").write_text('{"seeds": [0, 1')
    result = drive("dataset", "info", dataset)
    assert result.returncode == 2 and "drive.json is damaged" in one_line(result)
    policy = copy(data["policy"], tmp_path / "bc")
    (policy / "model_card.json").write_text("{not json")
    result = drive("eval", "--policy", policy, "--episodes", "1", "--out", tmp_path / "r", *TINY)
    assert result.returncode == 2 and "model_card.json is damaged" in one_line(result)


# ---------------------------------------------------------------------------------------------- read-only


def test_a_read_only_dataset_reads_and_refuses_writes_in_one_line(data, tmp_path):
    shelf = tmp_path / "shelf"
    dataset = copy(data["dataset"], shelf / "ds")
    before = sorted(p.relative_to(shelf) for p in shelf.rglob("*"))
    with read_only(shelf):
        assert drive("dataset", "info", dataset).returncode == 0
        trained = drive(
            "train", "bc", "--dataset", dataset, "--out", tmp_path / "bc", "--epochs", "1", "--no-progress"
        )
        assert trained.returncode == 0, trained.stderr[-2000:]
        result = drive("collect", "--episodes", "5", "--resume", "--out", dataset, *TINY)
        assert result.returncode == 2 and "Read-only file system" in one_line(result)
    assert sorted(p.relative_to(shelf) for p in shelf.rglob("*")) == before


def test_writing_into_a_read_only_place_is_one_line(data, tmp_path):
    shelf = tmp_path / "shelf"
    shelf.mkdir()
    config = tmp_path / "tiny.toml"
    config.write_text('name = "x"\n[scenario]\nname = "highway-fast"\n[collect]\nepisodes = 1\n')
    with read_only(shelf):
        for command in (
            ["eval", "--policy", "idle", "--episodes", "1", "--out", shelf / "r", *TINY],
            ["train", "bc", "--dataset", data["dataset"], "--out", shelf / "bc"],
            ["pipeline", "--config", config, "--run-dir", shelf / "run"],
            ["collect", "--episodes", "1", "--out", shelf / "ds", *TINY],
        ):
            result = drive(*command)
            assert result.returncode == 2 and "Read-only file system" in one_line(result), result.stderr


# ------------------------------------------------------------------------------------ paths of the wrong kind


def test_a_file_where_a_folder_belongs_and_a_folder_where_a_file_belongs(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    for command, expected in (
        (["collect", "--episodes", "1", "--out", afile, *TINY], "is a file, not a folder"),
        (["dataset", "info", afile], "is a file, not a dataset folder"),
        (["pipeline", "--config", tmp_path], "is a folder, not a pipeline config"),
        (["eval", "--policy", "idle", "--episodes", "1", "--out", afile / "r", *TINY], "afile"),
    ):
        result = drive(*command)
        assert result.returncode == 2 and expected in one_line(result), result.stderr
    assert afile.read_text() == "x"


# --------------------------------------------------------------------------------------- values and options


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ('[collect]\nepisodes = "abc"', "[collect] episodes = 'abc' is not a whole number"),
        ("[collect]\nepisodes = 2\n[bc]\nn_epochs = 2.5", "[bc] n_epochs = 2.5 is not a whole number"),
        ("[collect]\nepisodes = -3", "episodes is -3"),
        ("[collect]\nepisodes = 2\n[ppo]\ngamma = 1.5", "gamma is 1.5"),
        (
            '[collect]\nepisodes = 2\n[ppo]\nreward = "fast"',
            "[ppo] reward = 'fast' is not one of 'highway', 'score'",
        ),
        ("[collect]\nepisodes = 2\n[ppo]\ncollision_penalty = -1.0", "collision penalty is -1.0"),
        ("[collect]\nepisodes = 2\n[sac]\nttc_penalty = -1.0", "TTC penalty is -1.0"),
        ("[collect]\nepisodes = 2\n[scenario.x]\n", "unknown key x in [scenario]"),
    ],
)
def test_pipeline_values_are_checked_before_anything_is_written(tmp_path, line, message):
    config = tmp_path / "bad.toml"
    config.write_text(f'name = "bad"\n[scenario]\nname = "highway-fast"\n{line}\n')
    result = drive("pipeline", "--config", config, "--run-dir", tmp_path / "run")
    assert result.returncode == 2 and message in one_line(result), result.stderr
    assert not (tmp_path / "run").exists()


def test_options_that_would_be_accepted_though_wrong(data, tmp_path):
    cases = [
        (
            ["finetune", "ppo", "--init", data["policy"], "--gamma", "1.5", "--out", tmp_path / "ft", *TINY],
            "gamma is 1.5",
        ),
        (
            ["train", "bc", "--dataset", data["dataset"], "--out", tmp_path / "new", "--resume"],
            "nothing to resume",
        ),
        (["report", "compare", data["report"], data["report"], "--out", tmp_path / "merged"], "named twice"),
        (
            [
                "eval",
                "--policy",
                "a=rule",
                "--policy",
                "a=idle",
                "--episodes",
                "1",
                "--out",
                tmp_path / "r",
                *TINY,
            ],
            "two policies are labelled a",
        ),
        (["train", "dagger", "--init", tmp_path / "missing", "--out", tmp_path / "d", *TINY], "no policy at"),
        (["train", "dagger", "--init", data["dataset"], "--out", tmp_path / "d", *TINY], "no policy at"),
        (
            [
                "finetune",
                "ppo",
                "--init",
                data["policy"],
                "--out",
                tmp_path / "ft",
                "--reward",
                "score",
                "--scenario",
                "merge",
            ],
            "--reward score models the straight highway roads, not merge",
        ),
        (
            [
                "finetune",
                "ppo",
                "--init",
                data["policy"],
                "--collision-penalty",
                "-5",
                "--out",
                tmp_path / "ft",
                *TINY,
            ],
            "collision penalty is -5.0",
        ),
        (
            [
                "finetune",
                "ppo",
                "--init",
                data["policy"],
                "--collision-penalty",
                "nan",
                "--out",
                tmp_path / "ft",
                *TINY,
            ],
            "collision penalty is nan",
        ),
        (
            [
                "finetune",
                "ppo",
                "--init",
                data["policy"],
                "--ttc-penalty",
                "inf",
                "--out",
                tmp_path / "ft",
                *TINY,
            ],
            "TTC penalty is inf",
        ),
        (
            ["train", "bc", "--dataset", data["dataset"], "--lr-drops", "-1", "--out", tmp_path / "new"],
            "lr drops is -1",
        ),
        (
            ["train", "bc", "--dataset", data["dataset"], "--ensemble", "0", "--out", tmp_path / "new"],
            "ensemble is 0",
        ),
        (
            ["train", "dagger", "--init", data["policy"], "--start-weight", "0", "--out", tmp_path / "new"],
            "start weight is 0.0",
        ),
        (
            [
                "train",
                "dagger",
                "--init",
                data["policy"],
                "--critical-weight",
                "0.5",
                "--out",
                tmp_path / "new",
            ],
            "critical weight is 0.5",
        ),
        (
            [
                "train",
                "bc",
                "--dataset",
                data["dataset"],
                "--start-decisions",
                "0",
                "--out",
                tmp_path / "new",
            ],
            "start decisions is 0",
        ),
        (
            [
                "finetune",
                "ppo",
                "--init",
                data["policy"],
                "--eval-density",
                "0",
                "--out",
                tmp_path / "ft",
                *TINY,
            ],
            "eval density is 0.0",
        ),
        (
            [
                "finetune",
                "ppo",
                "--init",
                data["policy"],
                "--crash-rewind",
                "5",
                "--out",
                tmp_path / "ft",
                *TINY,
            ],
            "--crash-rewind says where crash replays start: add --crash-replay, e.g. 0.5",
        ),
        (
            [
                "finetune",
                "ppo",
                "--init",
                data["policy"],
                "--crash-rewind",
                "five",
                "--out",
                tmp_path / "ft",
                *TINY,
            ],
            "--crash-rewind: invalid int value: 'five'",
        ),
        (
            [
                "finetune",
                "ppo",
                "--init",
                data["policy"],
                "--train-densities",
                "1,dense",
                "--out",
                tmp_path / "ft",
                *TINY,
            ],
            "--train-densities '1,dense' is not a comma-separated list of numbers",
        ),
        (
            [
                "finetune",
                "ppo",
                "--init",
                data["policy"],
                "--train-densities",
                "1,1.75",
                "--density",
                "1.5",
                "--out",
                tmp_path / "ft",
                *TINY,
            ],
            "--train-densities replaces --density: pass one of them",
        ),
        (
            ["collect", "--noise-actions", "FASTER", "--episodes", "1", "--out", tmp_path / "new", *TINY],
            "--noise-actions picks the meta-actions of discrete noise: add --action-noise P, on discrete actions",
        ),
        (
            [
                "collect",
                "--action-noise",
                "0.1",
                "--noise-actions",
                "FASTER,BRAKE",
                "--episodes",
                "1",
                "--out",
                tmp_path / "new",
                *TINY,
            ],
            "noise actions 'FASTER,BRAKE': use distinct names of LANE_LEFT,IDLE,LANE_RIGHT,FASTER,SLOWER",
        ),
    ]
    for command, message in cases:
        result = drive(*command)
        assert result.returncode == 2 and message in one_line(result), (command, result.stderr)
    assert (
        not (tmp_path / "new").exists()
        and not (tmp_path / "merged").exists()
        and not (tmp_path / "ft").exists()
    )


def test_a_killed_bc_is_refused_without_resume_and_resumes_with_the_whole_log(data, tmp_path):
    out = tmp_path / "bc"
    args = [
        "train",
        "bc",
        "--dataset",
        data["dataset"],
        "--out",
        out,
        "--epochs",
        "300",
        "--patience",
        "300",
        "--ensemble",  # one fit's log; an ensemble's resume is test_bc's
        "1",
        "--no-progress",
    ]
    log = out / "logs" / "progress.csv"
    process = start(*args)
    # Kill as soon as a few epochs are logged and checkpointed: an epoch of this tiny dataset takes tens of
    # milliseconds, so a fixed sleep lets a fast machine finish all of them first.
    wait_for(
        lambda: (
            (out / "bc-checkpoint.pt").is_file() and log.is_file() and len(log.read_text().splitlines()) > 3
        )
    )
    process.send_signal(signal.SIGKILL)
    assert process.wait() == -signal.SIGKILL, "the run finished before it was killed"
    refused = drive(*args)
    assert refused.returncode == 2 and "--resume" in one_line(refused) and "--overwrite" in one_line(refused)
    assert drive(*args, "--resume").returncode == 0
    rows = log.read_text().splitlines()
    header = rows[0].split(",")
    epochs = [int(float(r.split(",")[header.index("bc/epoch")])) for r in rows[1:]]
    # Every epoch of the run, in order; the epoch the kill interrupted after its row was written (but before
    # its checkpoint) ran twice, and the log says so.
    assert sorted(set(epochs)) == list(range(1, 301)) and epochs == sorted(epochs) and len(epochs) <= 301, (
        epochs
    )


def test_a_killed_ensemble_resumes_without_refitting_a_finished_member(data, tmp_path):
    """kill -9 while the second member fits: the resumed run logs the first member's epochs once and saves the
    policy an unkilled run saves."""
    import torch
    from stable_baselines3 import PPO

    args = ["train", "bc", "--dataset", data["dataset"], "--epochs", "40", "--patience", "40",
            "--ensemble", "2", "--no-progress"]  # fmt: skip
    out = tmp_path / "killed"
    process = start(*args, "--out", out)
    wait_for(lambda: (out / "member-1-bc-checkpoint.pt").is_file())
    process.send_signal(signal.SIGKILL)
    assert process.wait() == -signal.SIGKILL, "the run finished before it was killed"
    refused = drive(*args, "--out", out)
    assert refused.returncode == 2 and "--resume" in one_line(refused)
    assert drive(*args, "--out", out, "--resume").returncode == 0
    assert drive(*args, "--out", tmp_path / "straight").returncode == 0
    rows = (out / "logs" / "progress.csv").read_text().splitlines()
    column = rows[0].split(",").index("bc-member-0/epoch")
    first_member = [int(float(r.split(",")[column])) for r in rows[1:] if r.split(",")[column]]
    assert first_member == list(range(1, 41)), first_member
    killed, straight = (
        PPO.load(path / "model.zip", device="cpu").policy.state_dict()
        for path in (out, tmp_path / "straight")
    )
    assert all(torch.equal(killed[k], straight[k]) for k in straight)


def test_a_zip_inside_a_policy_folder_reads_that_folders_card(data):
    from drive.policies import read_card

    assert read_card(data["policy"] / "model.zip") == read_card(data["policy"]) != {}


if __name__ == "__main__":
    import re

    temporary = re.compile(r"/tmp/pytest-of-[^/]+/pytest-\d+/[^/ ]+/?")  # each test's own folder
    print("| command | exit code | first line |\n|---|---|---|")
    for line in Path(sys.argv[1]).read_text().splitlines():
        case = json.loads(line)
        command = temporary.sub("", " ".join(case["command"]))
        print(f"| `{command}` | {case['rc']} | {temporary.sub('', case['first_line']).replace('|', '/')} |")


def test_what_the_batched_core_does_not_run_says_that_the_exact_core_does(tmp_path):
    cases = [
        (
            ["collect", "--scenario", "merge", "--sim", "batch", "--episodes", "1"],
            "not merge; --sim fast runs it",
        ),
        (["collect", "--scenario", "roundabout", "--sim", "batch", "--episodes", "1"], "--sim fast runs it"),
        (["collect", *TINY, "--sim", "batch", "--expert", "planner", "--episodes", "1"], "use --sim fast"),
    ]
    for command, message in cases:
        result = drive(*command, "--out", tmp_path / "d")
        assert result.returncode == 2 and message in one_line(result), (command, result.stderr)
        assert not (tmp_path / "d").exists()


def test_a_bucket_naming_no_policy_is_one_line(tmp_path):
    result = drive(
        "eval", *TINY, "--policy", "rule", "--bucket-by", "bc", "--episodes", "1", "--out", tmp_path / "r"
    )
    assert result.returncode == 2 and "--bucket-by bc names no policy" in one_line(result), result.stderr
    assert not (tmp_path / "r").exists()
